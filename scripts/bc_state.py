"""Plain behaviour cloning on a state dataset, evaluated in our env: can anything imitate the data?

    .venv/bin/python scripts/bc_state.py --dataset data/push-expert [--normalise] [--updates 2000,4000]
        [--episodes 20] [--seed 1] [--lr 3e-4] [--csv FILE] [--connect ENDPOINT]

An MLP (Linear → LayerNorm → Mish, twice, 256 wide, then Linear and tanh: π's shape at the cpu
budget) regresses the dataset's actions (clipped to ±(1 − 10⁻⁵)) from its state observations, batch
128, Adam at `--lr` (3e-4); `--normalise` standardises the inputs by the dataset's mean and std. At each count in
`--updates` it plays `--episodes` episodes of the dataset's task (seeds 1 000 000 + i, as
`fowm-agent eval`), and prints the success rate (any step) and the mean return; `--csv` appends
them as rows (seed, lr, normalise, updates, episodes, success, mean_return).
"""

from __future__ import annotations

import argparse
import csv
import os

import numpy as np
import torch
from torch import nn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--normalise", action="store_true", help="standardise the inputs")
    parser.add_argument("--updates", default="1000,2000,4000", help="comma-separated update counts to evaluate at")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam's learning rate")
    parser.add_argument("--csv", help="append each evaluation as a row of this CSV file")
    parser.add_argument("--connect", help="a fowm server's endpoint (default: a local server)")
    args = parser.parse_args()

    import fowm
    from fowm import dataset as fowm_dataset

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    data = fowm_dataset.load(args.dataset)
    states, actions = [], []
    for episode in data.episodes():
        states.append(episode["obs"]["state"][:-1])
        actions.append(episode["action"])
    x = torch.tensor(np.concatenate(states))
    y = torch.tensor(np.concatenate(actions)).clamp(-1 + 1e-5, 1 - 1e-5)
    mean, std = (x.mean(0), x.std(0) + 1e-3) if args.normalise else (torch.zeros(x.shape[1]), torch.ones(x.shape[1]))
    net = nn.Sequential(nn.Linear(x.shape[1], 256), nn.LayerNorm(256), nn.Mish(), nn.Linear(256, 256),
                        nn.LayerNorm(256), nn.Mish(), nn.Linear(256, y.shape[1]))
    optimiser = torch.optim.Adam(net.parameters(), lr=args.lr)
    env = fowm.make(data.manifest["task"], obs="state", action_repeat=int(data.manifest.get("action_repeat", 2)),
                    connect=args.connect)

    def act(obs):
        with torch.no_grad():
            return torch.tanh(net((torch.tensor(obs)[None] - mean) / std))[0].numpy()

    counts = sorted(int(u) for u in args.updates.split(","))
    update = 0
    for count in counts:
        while update < count:
            batch = torch.randint(0, len(x), (128,))
            loss = ((torch.tanh(net((x[batch] - mean) / std)) - y[batch]) ** 2).sum(-1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            update += 1
        wins, total = 0, 0.0
        for i in range(args.episodes):
            obs, _ = env.reset(seed=1_000_000 + i)
            done, success = False, False
            while not done:
                obs, reward, terminated, truncated, info = env.step(act(obs))
                total += float(reward)
                success |= bool(info["is_success"])
                done = terminated or truncated
            wins += success
        success_pct, mean_return = 100 * wins / args.episodes, total / args.episodes
        print(f"updates {count}: loss {loss.item():.4f}, success {success_pct:.1f} %, "
              f"mean return {mean_return:.3f}", flush=True)
        if args.csv:
            append_row(args.csv, {"seed": args.seed, "lr": args.lr, "normalise": int(args.normalise),
                                  "updates": count, "episodes": args.episodes, "success": success_pct,
                                  "mean_return": round(mean_return, 4)})
    env.close()


def append_row(path: str, row: dict) -> None:
    """Appends `row` to the CSV at `path`, with a header when the file is new."""
    new = not os.path.exists(path) or os.path.getsize(path) == 0
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


if __name__ == "__main__":
    main()
