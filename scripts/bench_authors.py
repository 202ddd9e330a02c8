"""The reference side of `fowm-agent bench`: the authors' own FOWM / TD-MPC code, timed on the CPU.

    .venv/bin/python scripts/bench_authors.py --reference ../shared/reference/fowm \
        [--case update_rgb|update_state|plan]... [--runs 3] [--threads 2] [--sizes paper|tiny] [--json]

scripts/reference_code.py copies the reference tree's `src/` to a temporary directory, points its
CUDA device at the CPU there and imports it. The agent is the authors' `TDMPC` with the config
their own files give for xArm lift (cfgs/config.yaml, then cfgs/pixels.yaml for images, then
cfgs/tasks/xarm_lift.yaml, as their cfg.py merges them): latent 50, MLP 512, encoder 256, 32
channels, 5 Q heads, horizon 5, batch 256, 512 + 51 policy samples, 6 iterations, 50 elites,
84² images with frame stack 1. The observations are those `fowm-agent bench` uses: "all" (rgb
3×84×84 + state 4) for update_rgb and plan, "state" (35) for update_state; action dim 4.

- update_rgb / update_state: one `agent.update(buffer, step)`, end to end: it samples a PER batch
  from the authors' `helper.ReplayBuffer` (filled from a dataset dict of 40 random episodes of 25
  steps, as their offline buffer is), augments it, updates the model, the policy and the target;
- plan: one `agent.act(obs, t0=False, eval_mode=False, step=...)` (encoding and planning, with
  exploration noise, as when collecting online).

Each case runs once untimed, its matmuls and convolutions counted by torch's FlopCounterMode, then
`--runs` times; the mean ms and the GFLOP of one call are printed (one JSON object with --json:
`{case}_ms`, `{case}_gflop`, `torch`, `threads`). `--sizes tiny` shrinks everything for a quick
check.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_code import authors_config, load_reference  # noqa: E402  (scripts/reference_code.py)

CASES = ("update_rgb", "update_state", "plan")
ACTION_DIM, RGB_STATE_DIM, STATE_DIM, EPISODES = 4, 4, 35, 40
# What their train script sets beside the config files: the buffer on the CPU, the env's shapes.
RUN_SETTINGS = dict(task="xarm_lift", device="cpu", buffer_device="cpu", action_dim=ACTION_DIM)
TINY = dict(latent_dim=8, mlp_dim=16, enc_dim=16, num_channels=4, batch_size=4, num_samples=16,
            num_elites=4, iterations=1, max_buffer_size=200)


def make_config(reference: Path, case: str, sizes: str) -> types.SimpleNamespace:
    """Their config for `case`, merged as their cfg.py does."""
    rgb = case != "update_state"
    overrides = dict(RUN_SETTINGS, modality="all" if rgb else "state")
    if sizes == "tiny":
        overrides.update(TINY)
    cfg = authors_config(reference, "xarm_lift.yaml", pixels=rgb, overrides=overrides)
    if rgb:
        cfg.obs_shape = {"rgb": (3, cfg.img_size, cfg.img_size), "state": (RGB_STATE_DIM,)}
    else:
        cfg.obs_shape = (STATE_DIM,)
    return cfg


def random_dataset(cfg) -> dict:
    """A dataset dict as their offline buffer reads it: EPISODES random episodes of episode_length."""
    rng = np.random.default_rng(0)
    n, t = EPISODES * cfg.episode_length, cfg.episode_length

    def observations():
        if cfg.modality == "state":
            return rng.uniform(-1, 1, (n, *cfg.obs_shape)).astype(np.float32)
        return {"rgb": rng.integers(0, 256, (n, *cfg.obs_shape["rgb"]), dtype=np.uint8),
                "state": rng.uniform(-1, 1, (n, *cfg.obs_shape["state"])).astype(np.float32)}

    dones = np.zeros(n, dtype=bool)
    dones[t - 1::t] = True
    return {"observations": observations(), "next_observations": observations(),
            "actions": rng.uniform(-1, 1, (n, cfg.action_dim)).astype(np.float32),
            "rewards": rng.uniform(-1, 0, n).astype(np.float32),
            "masks": np.ones(n, dtype=np.float32), "dones": dones}


def time_ms(runs: int, f) -> tuple[float, float]:
    """Mean ms of `f(i)` over `runs` runs, after one untimed run whose FLOPs are counted; and
    those GFLOP."""
    counter = FlopCounterMode(display=False)
    with counter:
        f(0)
    started = time.perf_counter()
    for i in range(1, runs + 1):
        f(i)
    return (time.perf_counter() - started) * 1e3 / runs, counter.get_total_flops() / 1e9


def measure(tdmpc, helper, reference: Path, case: str, runs: int, sizes: str) -> tuple[float, float]:
    """Mean ms and GFLOP of one `case` with the authors' agent."""
    torch.manual_seed(0)
    np.random.seed(0)
    cfg = make_config(reference, case, sizes)
    with contextlib.redirect_stdout(sys.stderr):  # their buffer prints its device
        agent = tdmpc.TDMPC(cfg)
        if case == "plan":
            size = cfg.img_size
            obs = {"rgb": np.zeros((3, size, size), dtype=np.uint8), "state": np.zeros(RGB_STATE_DIM, np.float32)}
            step = cfg.offline_steps
            return time_ms(runs, lambda i: agent.act(obs, t0=False, eval_mode=False, step=step + i))
        buffer = helper.ReplayBuffer(cfg, dataset=random_dataset(cfg))
        return time_ms(runs, lambda i: agent.update(buffer, i))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, type=Path, help="the authors' fowm tree (holds src/algorithm)")
    parser.add_argument("--case", choices=CASES, action="append", help="what to time (repeatable; default: all)")
    parser.add_argument("--runs", type=int, default=3, help="timed runs per case (after one untimed)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch threads")
    parser.add_argument("--sizes", choices=("paper", "tiny"), default="paper", help="tiny: a quick check")
    parser.add_argument("--json", action="store_true", help="print one JSON object (for fowm-agent bench)")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="fowm-bench-ref-") as tmp:
        tdmpc, helper, _ = load_reference(args.reference, Path(tmp))
        figures = {}
        for case in args.case or CASES:
            ms, gflop = measure(tdmpc, helper, args.reference, case, max(args.runs, 1), args.sizes)
            figures[f"{case}_ms"], figures[f"{case}_gflop"] = ms, gflop
    figures["torch"] = torch.__version__
    figures["threads"] = torch.get_num_threads()
    print(json.dumps(figures) if args.json else "\n".join(f"{k}: {v}" for k, v in figures.items()))


if __name__ == "__main__":
    main()
