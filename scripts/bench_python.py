"""Python through fowm, against the Rust client and against the PyPI gym-xarm lift env, in the same run.

1. Step latency of `FowmEnv.step` (xarm/push, obs state and obs rgb 84²) next to the Rust client's
   remote step on the same local fowm-server, in alternating turns so that both see the same load:
   p50 of each, and their ratio (the target is Python <= 1.2x Rust). The Rust side is the
   `remote_step` bench's remote mode (tests/benches/remote_step.rs, built with
   `cargo bench -p fowm-tests --bench remote_step --no-run`, or $FOWM_REMOTE_STEP_BIN).
2. Python env steps/s of xarm/lift (state observations) through fowm, against the PyPI gym-xarm
   lift env on this machine:

- fowm: one gymnasium env, and vector envs of 8 and 32 (`fowm.make_vec`, one batch query per
  step), against a local fowm-server over zenoh on loopback;
- gym-xarm 0.1.1 (`gym_xarm/XarmLift-v0`, in-process MuJoCo 2.3.7), installed on first use into
  `.venv-gymxarm`: it needs mujoco < 3, which the project's `.venv` cannot hold.

The two simulate different amounts per env step (fowm: 40 physics steps of 2 ms; gym-xarm: its
`n_substeps`, read from the env), so physics steps/s are printed too.

`.venv/bin/python scripts/bench_python.py` (make bench runs it); `--latency` runs part 1 only,
`--throughput` part 2 only; `--rounds N` and `--round-steps N` size part 1.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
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


def remote_step_binary() -> str:
    """The remote_step bench executable ($FOWM_REMOTE_STEP_BIN, else built by cargo now)."""
    explicit = os.environ.get("FOWM_REMOTE_STEP_BIN")
    if explicit:
        return explicit
    out = subprocess.run(
        ["cargo", "bench", "-p", "fowm-tests", "--bench", "remote_step", "--no-run", "--message-format=json"],
        cwd=ROOT, capture_output=True, text=True,
    )
    if out.returncode != 0:
        raise RuntimeError(f"building the remote_step bench failed: {out.stderr[-2000:]}")
    for line in out.stdout.splitlines():
        message = json.loads(line)
        if message.get("reason") == "compiler-artifact" and message.get("target", {}).get("name") == "remote_step":
            if message.get("executable"):
                return message["executable"]
    raise RuntimeError("cargo built no remote_step executable")


def push_action(t: int) -> np.ndarray:
    """The action sequence of the Rust bench (`action` in tests/benches/remote_step.rs)."""
    t *= 0.21
    return np.array([math.sin(t), math.cos(t), 0.3], dtype=np.float32)


class PythonStepper:
    """One `fowm.make("xarm/push")` env of an obs mode, timing `env.step` as the Rust bench times
    its remote step (resets at episode ends, untimed)."""

    def __init__(self, server, obs: str):
        self.env = fowm.make("xarm/push", connect=server.endpoint, namespace=server.namespace, server=server.name,
                             obs=obs)
        self.env.reset(seed=0)
        self.t = 0
        self.steps(200)  # warm up

    def steps(self, n: int) -> list[float]:
        env, latencies = self.env, []
        for _ in range(n):
            action = push_action(self.t)
            self.t += 1
            started = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            latencies.append(time.perf_counter() - started)
            if terminated or truncated:
                env.reset()
        return latencies


def latency_comparison(rounds: int, round_steps: int) -> None:
    binary = remote_step_binary()
    modes = ("state", "rgb")
    with fowm.LocalServer() as server:
        rust = subprocess.Popen(
            [binary, "--connect", server.endpoint, "--namespace", server.namespace, "--server", server.name],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env={**os.environ, "FOWM_LOG": "warn"},
        )

        def rust_p50(obs: str, n: int) -> float:
            rust.stdin.write(f"{obs} {n}\n")
            rust.stdin.flush()
            line = rust.stdout.readline()
            if not line:
                raise RuntimeError(f"the Rust remote_step bench ended (exit {rust.wait()})")
            return json.loads(line)["p50_us"]

        try:
            python = {obs: PythonStepper(server, obs) for obs in modes}
            for obs in modes:
                rust_p50(obs, 200)  # makes and warms up its env
            p50s = {(who, obs): [] for who in ("python", "rust") for obs in modes}
            for r in range(rounds):
                for obs in modes:
                    # Alternate who goes first, so that neither always follows the other.
                    for who in (("python", "rust") if r % 2 == 0 else ("rust", "python")):
                        if who == "python":
                            p50 = statistics.median(python[obs].steps(round_steps)) * 1e6
                        else:
                            p50 = rust_p50(obs, round_steps)
                        p50s[(who, obs)].append(p50)
            for stepper in python.values():
                stepper.env.close()
        finally:
            rust.stdin.close()
            rust.wait(30)
    print(f"step latency, xarm/push, Python FowmEnv.step vs the Rust client's RemoteEnv::step on one local "
          f"fowm-server, {rounds} alternating rounds of {round_steps} steps each:")
    print("  obs            Python p50 us   Rust p50 us   Python / Rust   (target <= 1.2x)")
    for obs in modes:
        ours, theirs = p50s[("python", obs)], p50s[("rust", obs)]
        # Each round's two p50s ran back to back under the same load: the ratio is the median of
        # the rounds' ratios (the p50 columns are the medians of the rounds' p50s).
        ratio = statistics.median(a / b for a, b in zip(ours, theirs))
        label = "rgb 84x84" if obs == "rgb" else obs
        print(f"  {label:14} {statistics.median(ours):13.0f}   {statistics.median(theirs):11.0f}   {ratio:12.2f}x")
    print(f"  (load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs)")


def throughput_comparison() -> None:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latency", action="store_true", help="only the step latency against the Rust client")
    parser.add_argument("--throughput", action="store_true", help="only the steps/s against gym-xarm")
    parser.add_argument("--rounds", type=int, default=30, help="alternating rounds of the latency comparison")
    parser.add_argument("--round-steps", type=int, default=200, help="steps per client, obs mode and round")
    args = parser.parse_args()
    both = not (args.latency or args.throughput)
    if args.latency or both:
        latency_comparison(args.rounds, args.round_steps)
    if args.throughput or both:
        throughput_comparison()


if __name__ == "__main__":
    main()
