"""`make run`: a local fowm-server, and a few xarm/reach episodes driven from Python by a scripted policy."""

from __future__ import annotations

import argparse
import time

import numpy as np

import fowm


def scripted_reach(obs: np.ndarray, gain: float = 20.0) -> np.ndarray:
    """Moves the end effector straight at the goal (state: eef 0:3, goal 6:9, both table-relative)."""
    return np.clip((obs[6:9] - obs[0:3]) * gain, -1.0, 1.0).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--connect", help="use the server at this endpoint instead of starting one")
    args = parser.parse_args()
    server = None if args.connect else fowm.LocalServer(namespace="fowm")
    endpoint = args.connect or server.endpoint
    if server:
        print(f"started fowm-server {server.name} at {endpoint}")
    with fowm.make("xarm/reach", connect=endpoint) as env:
        for episode in range(args.episodes):
            obs, info = env.reset(seed=episode)
            total, steps, started, done = 0.0, 0, time.perf_counter(), False
            while not done:
                obs, reward, terminated, truncated, info = env.step(scripted_reach(obs))
                total += reward
                steps += 1
                done = terminated or truncated
            rate = steps / (time.perf_counter() - started)
            print(
                f"episode {episode}: return {total:8.3f}  success {bool(info['is_success'])}  "
                f"final distance {obs[12]:.3f} m  ({steps} steps, {rate:.0f} steps/s)"
            )
    if server:
        server.stop()


if __name__ == "__main__":
    main()
