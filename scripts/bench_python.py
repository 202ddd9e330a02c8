"""Python env steps/s of xarm/lift (state observations) through fowm, against the PyPI gym-xarm lift
env on this machine, in the same run.

- fowm: one gymnasium env, and vector envs of 8 and 32 (`fowm.make_vec`, one batch query per
  step), against a local fowm-server over zenoh on loopback;
- gym-xarm 0.1.1 (`gym_xarm/XarmLift-v0`, in-process MuJoCo 2.3.7), installed on first use into
  `.venv-gymxarm`: it needs mujoco < 3, which the project's `.venv` cannot hold.

The two simulate different amounts per env step (fowm: 40 physics steps of 2 ms; gym-xarm: its
`n_substeps`, read from the env), so physics steps/s are printed too.

`.venv/bin/python scripts/bench_python.py` (make bench runs it).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import fowm

ROOT = Path(__file__).resolve().parents[1]
GYM_XARM_VENV = ROOT / ".venv-gymxarm"
GYM_XARM = "gym-xarm==0.1.1"
FOWM_PHYSICS_STEPS = 40
STEPS = 2000

GYM_XARM_SCRIPT = """
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import gymnasium as gym, gym_xarm, numpy as np
env = gym.make("gym_xarm/XarmLift-v0", obs_type="state")
env.reset(seed=0)
steps = int(sys.argv[1])
actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0])).astype(np.float32)
for rounds in range(2):
    env.reset(seed=0)
    started = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - started
print(json.dumps({"steps_per_s": steps / elapsed, "substeps": env.unwrapped.n_substeps}))
"""


def gym_xarm_python() -> Path:
    """The interpreter of the gym-xarm virtualenv, created on first use."""
    python = GYM_XARM_VENV / "bin" / "python"
    if not python.exists():
        print(f"installing {GYM_XARM} into {GYM_XARM_VENV} (once) ...", flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(GYM_XARM_VENV)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", GYM_XARM], check=True)
    return python


def gym_xarm_rate() -> dict:
    out = subprocess.run([str(gym_xarm_python()), "-c", GYM_XARM_SCRIPT, str(STEPS)], capture_output=True, text=True,
                         env={"MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin"})
    if out.returncode != 0:
        raise RuntimeError(f"gym-xarm benchmark failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def single_rate(server) -> float:
    with fowm.make("xarm/lift", connect=server.endpoint, namespace=server.namespace) as env:
        actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, 4)).astype(np.float32)
        for _ in range(2):  # warm-up, then measured
            env.reset(seed=0)
            started = time.perf_counter()
            for a in actions:
                if env.step(a)[3]:
                    env.reset()
            elapsed = time.perf_counter() - started
    return STEPS / elapsed


def vector_rate(server, num_envs: int) -> float:
    with fowm.make_vec("xarm/lift", num_envs, connect=server.endpoint, namespace=server.namespace) as envs:
        rounds = max(STEPS // num_envs, 50)
        actions = np.random.default_rng(0).uniform(-1, 1, (rounds, num_envs, 4)).astype(np.float32)
        for _ in range(2):
            envs.reset(seed=0)
            started = time.perf_counter()
            for a in actions:
                envs.step(a)  # next-step autoreset: no reset calls needed
            elapsed = time.perf_counter() - started
    return rounds * num_envs / elapsed


def main() -> None:
    reference = gym_xarm_rate()
    with fowm.LocalServer() as server:
        rows = [("fowm, 1 env", single_rate(server))]
        rows += [(f"fowm, vector of {n}", vector_rate(server, n)) for n in (8, 32)]
    theirs = reference["steps_per_s"]
    substeps = reference["substeps"]
    print(f"xarm lift from Python, state observations, {STEPS} env steps per row:")
    print("                              env steps/s  physics steps/s  vs gym-xarm (env steps, physics steps)")
    print(f"  gym-xarm 0.1.1 (in-process) {theirs:11.0f}  {theirs * substeps:15.0f}  ({substeps} physics steps per env step)")
    for name, rate in rows:
        print(f"  {name:27} {rate:11.0f}  {rate * FOWM_PHYSICS_STEPS:15.0f}  {rate / theirs:6.2f}x {rate * FOWM_PHYSICS_STEPS / (theirs * substeps):6.2f}x")
    print(f"  (fowm: {FOWM_PHYSICS_STEPS} physics steps per env step, remote over zenoh on loopback)")


if __name__ == "__main__":
    main()
