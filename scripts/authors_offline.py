"""The authors' own agent as the end-to-end oracle: their `TDMPC`, trained offline on one of our
datasets, evaluated in our env through the Python client.

    .venv/bin/python scripts/authors_offline.py --reference ../shared/reference/fowm \\
        --dataset data/push-expert --updates 2000 [--eval-at 500,1000] [--episodes 20] [--seed 1] \\
        [--set mlp_dim=256 ...] [--connect ENDPOINT] [--threads 1] [--csv FILE]

scripts/reference_code.py copies their `src/` to a temporary directory on the CPU and imports it
(nothing of theirs is copied into this project). The config is theirs for the dataset's task
(cfgs/config.yaml, then cfgs/tasks/xarm_<task>.yaml, as their cfg.py merges them), with `--set`
overrides in their key names (e.g. the comparison's cpu sizes). The dataset becomes the dict their
`get_dataset_dict` returns (observations, next_observations, actions clipped to ±(1 − 10⁻⁵),
rewards, masks 1 − terminated, dones at each episode's last step) and fills their `ReplayBuffer`,
as their `train_off2on.py` does; `agent.update(buffer, step)` runs `--updates` times.

At each `--eval-at` point (and at the end) their `agent.act(obs, t0, eval_mode=True, step)` plays
`--episodes` episodes of our env (`fowm.make(task, obs=..., action_repeat=...)` from the dataset's
manifest; a local server unless `--connect`), seeded 1 000 000 + i as `fowm-agent eval` seeds them,
and also their policy alone (`mpc = False`: tanh π(z), no noise). Each episode's return and success
(any step) go to `--csv`, flushed after each evaluation (a crash keeps every finished one); a
line per evaluation is printed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_code import authors_config, load_reference, parse_value  # noqa: E402  (scripts/reference_code.py)

# Their task config files, by our task ids: those their code ships, and push's for reach (their
# push values are the paper's xArm values, as agent/configs/reach.toml's are).
TASK_FILES = {"xarm/push": "xarm_push.yaml", "xarm/lift": "xarm_lift.yaml", "xarm/reach": "xarm_push.yaml"}
EVALUATION_SEED = 1_000_000  # evaluation episode i has seed 1 000 000 + i, as in fowm-agent eval
DATA_CLIP_EPS = 1e-5


def parse_sets(sets: list[str]) -> dict:
    """`key=value` overrides, numbers parsed."""
    values = {}
    for text in sets:
        key, sep, value = text.partition("=")
        if not sep or not key:
            sys.exit(f"--set {text!r} is not key=value")
        values[key] = parse_value(value)
    return values


def dataset_dict(data) -> dict:
    """Our dataset as their get_dataset_dict returns an xArm buffer.pkl (state observations)."""
    if set(data.obs) != {"state"}:
        sys.exit(f"the dataset observes {sorted(data.obs)}; this script trains on state datasets")
    observations, next_observations, actions, rewards, masks, dones = [], [], [], [], [], []
    for episode in data.episodes():
        state = episode["obs"]["state"]
        length = len(episode["reward"])
        observations.append(state[:-1])
        next_observations.append(state[1:])
        actions.append(episode["action"])
        rewards.append(episode["reward"])
        masks.append(1.0 - episode["terminated"].astype(np.float32))
        done = np.zeros(length, dtype=bool)
        done[-1] = True
        dones.append(done)
    lim = 1 - DATA_CLIP_EPS  # their is_data_clip
    return {
        "observations": np.concatenate(observations).astype(np.float32),
        "next_observations": np.concatenate(next_observations).astype(np.float32),
        "actions": np.clip(np.concatenate(actions), -lim, lim).astype(np.float32),
        "rewards": np.concatenate(rewards).astype(np.float32),
        "masks": np.concatenate(masks).astype(np.float32),
        "dones": np.concatenate(dones),
    }


def data_success(data) -> float:
    """The share of the dataset's episodes in which success held at some step."""
    if data.success is None:
        return float("nan")
    wins, step = 0, 0
    for length in data.episode_length.tolist():
        wins += bool(data.success[step:step + length].any())
        step += length
    return wins / max(len(data), 1)


def evaluate(agent, env, episodes: int, step: int, mpc: bool) -> list[tuple[int, float, bool]]:
    """(seed, return, success) of each episode, their agent acting as in their `evaluate`."""
    agent.cfg.mpc = mpc
    results = []
    for i in range(episodes):
        seed = EVALUATION_SEED + i
        torch.manual_seed(seed)
        np.random.seed(seed)
        obs, _ = env.reset(seed=seed)
        total, success, t, done = 0.0, False, 0, False
        while not done:
            action = agent.act(obs, t0=t == 0, eval_mode=True, step=step)
            obs, reward, terminated, truncated, info = env.step(action.numpy())
            total += float(reward)
            success |= bool(info.get("is_success", False))
            done = terminated or truncated
            t += 1
        results.append((seed, total, success))
    agent.cfg.mpc = True
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, type=Path, help="the authors' fowm tree")
    parser.add_argument("--dataset", required=True, type=Path, help="a fowm dataset folder (state observations)")
    parser.add_argument("--updates", required=True, type=int, help="offline updates")
    parser.add_argument("--eval-at", default="", help="comma-separated update counts to evaluate at (and the end)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], help="their config key=value (repeatable)")
    parser.add_argument("--connect", help="a fowm server's endpoint (default: a local server)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--csv", type=Path, help="write each evaluation episode here")
    args = parser.parse_args()

    import fowm
    from fowm import dataset as fowm_dataset

    torch.set_num_threads(args.threads)
    data = fowm_dataset.load(args.dataset)
    manifest = data.manifest
    task = manifest["task"]
    if task not in TASK_FILES:
        sys.exit(f"the dataset's task {task} has no config in their tree (they ship {sorted(TASK_FILES)})")
    state_dim = int(data.obs["state"].shape[1])
    action_dim = int(data.action.shape[1])
    action_repeat = int(manifest.get("action_repeat", 2))
    overrides = dict(task=task.replace("/", "_"), modality="state", obs_shape=(state_dim,),
                     action_dim=action_dim, device="cpu", buffer_device="cpu", seed=args.seed)
    overrides.update(parse_sets(args.set))
    eval_at = sorted({int(x) for x in args.eval_at.split(",") if x.strip()} | {args.updates})
    if eval_at[0] < 0 or eval_at[-1] > args.updates:
        sys.exit(f"--eval-at must lie in 0..{args.updates}")

    writer = None
    if args.csv:
        handle = open(args.csv, "w", newline="")
        writer = csv.writer(handle)
        writer.writerow(["updates", "policy", "episode", "seed", "episode_reward", "episode_success"])
    env = fowm.make(task, obs="state", action_repeat=action_repeat, connect=args.connect)
    print(f"{args.dataset}: {len(data)} episodes, {len(data.reward)} steps, "
          f"the data's own success {100 * data_success(data):.1f} %, mean return "
          f"{float(data.reward.sum()) / max(len(data), 1):.3f}")
    with tempfile.TemporaryDirectory(prefix="fowm-authors-") as tmp:
        tdmpc, helper, _ = load_reference(args.reference, Path(tmp))
        cfg = authors_config(args.reference, TASK_FILES[task], pixels=False, overrides=overrides)
        torch.manual_seed(args.seed)
        np.random.seed(args.seed)
        with contextlib.redirect_stdout(sys.stderr):  # their buffer prints its device
            agent = tdmpc.TDMPC(cfg)
            buffer = helper.ReplayBuffer(cfg, dataset=dataset_dict(data))
        started, step = time.perf_counter(), 0
        for target in eval_at:
            while step < target:
                metrics = agent.update(buffer, step)
                step += 1
            for policy, mpc in (("plan", True), ("pi", False)):
                results = evaluate(agent, env, args.episodes, step, mpc)
                if writer:
                    for i, (seed, total, success) in enumerate(results):
                        writer.writerow([step, policy, i, seed, f"{total:.6f}", int(success)])
                    handle.flush()
                wins = sum(s for _, _, s in results)
                mean_return = sum(r for _, r, _ in results) / max(len(results), 1)
                print(f"updates {step} ({time.perf_counter() - started:.0f} s), their {policy}: success "
                      f"{100 * wins / len(results):.1f} % ({wins}/{len(results)}), mean return {mean_return:.3f}"
                      + (f"; consistency {metrics['consistency_loss']:.2e}, reward {metrics['reward_loss']:.2e}"
                         if step else ""), flush=True)
            # Resume their training's random streams where the updates left them.
            torch.manual_seed(args.seed * 7919 + step)
            np.random.seed(args.seed * 7919 + step)
    env.close()
    if writer:
        handle.close()


if __name__ == "__main__":
    main()
