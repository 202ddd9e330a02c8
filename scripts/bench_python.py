"""Env steps/s of xarm/reach from Python over zenoh on loopback, against a local fowm-server."""

from __future__ import annotations

import time

import numpy as np

import fowm

STEPS = 1000


def main() -> None:
    server = fowm.LocalServer()
    with fowm.make("xarm/reach", connect=server.endpoint, namespace=server.namespace) as env:
        actions = [np.array([np.sin(0.21 * i), np.cos(0.21 * i), 0.3], np.float32) for i in range(STEPS)]
        for rounds in ("warm-up", "measured"):
            env.reset(seed=0)
            started = time.perf_counter()
            for a in actions:
                if env.step(a)[3]:
                    env.reset()
            elapsed = time.perf_counter() - started
        print(f"xarm/reach from Python (gymnasium env over zenoh), {STEPS} steps:")
        print(f"  {STEPS / elapsed:8.0f} steps/s  {elapsed / STEPS * 1e6:7.1f} us/step")
    server.stop()


if __name__ == "__main__":
    main()
