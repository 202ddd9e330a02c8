"""The near-expert check's tables (docs/results/near-expert), from its runs' small files.

    python3 scripts/near_expert_tables.py docs/results/near-expert/after

Reads every RUN (a folder with run.toml and eval.csv) under the given folder, grouped by arm (the
folder above `seed-N`), and prints Markdown: each arm's success (%) per seed at every evaluation of
eval.csv, the extra evaluations of its final checkpoint (`eval_*.csv` written by `fowm-agent eval
--csv`, e.g. eval_pi.csv for `--policy pi`), and paired differences between arms that share seeds
(mean with a 95 % t interval over seeds; the untrained step 0 left out). Standard library only.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
from pathlib import Path

# Two-sided 95 % Student t quantiles by degrees of freedom.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def run_figures(run: Path) -> dict[str, float]:
    """Success (%) of a run: `step N` for each eval.csv row, and one entry per eval_*.csv file."""
    figures = {f"step {int(row['step'])}": 100 * float(row["episode_success"]) for row in read_rows(run / "eval.csv")}
    for extra in sorted(run.glob("eval_*.csv")):
        if extra.name == "eval_episodes.csv":
            continue
        rows = read_rows(extra)
        if rows:
            figures[extra.stem.removeprefix("eval_")] = 100 * statistics.fmean(float(r["episode_success"]) for r in rows)
    return figures


def interval(differences: list[float]) -> str:
    mean = statistics.fmean(differences)
    if len(differences) < 2:
        return f"{mean:+.1f}"
    half = T_975.get(len(differences) - 1, 1.96) * statistics.stdev(differences) / math.sqrt(len(differences))
    return f"{mean:+.1f} [{mean - half:+.1f}, {mean + half:+.1f}]"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path)
    args = parser.parse_args()
    arms: dict[str, dict[int, dict[str, float]]] = {}
    for run_toml in sorted(args.folder.rglob("run.toml")):
        run = run_toml.parent
        if not run.name.startswith("seed-") or not (run / "eval.csv").exists():
            continue
        arm = str(run.parent.relative_to(args.folder))
        arms.setdefault(arm, {})[int(run.name.removeprefix("seed-"))] = run_figures(run)
    if not arms:
        print(f"no runs under {args.folder}", file=sys.stderr)
        return 1
    for arm, seeds in arms.items():
        columns = sorted({c for figures in seeds.values() for c in figures},
                         key=lambda c: (not c.startswith("step"), int(c.split()[1]) if c.startswith("step") else 0, c))
        print(f"### {arm}\n")
        print("| seed | " + " | ".join(columns) + " |")
        print("| --- |" + " --- |" * len(columns))
        for seed, figures in sorted(seeds.items()):
            print(f"| {seed} | " + " | ".join(f"{figures[c]:.0f}" if c in figures else "" for c in columns) + " |")
        means = [statistics.fmean(f[c] for f in seeds.values() if c in f) for c in columns]
        print("| mean | " + " | ".join(f"**{m:.1f}**" for m in means) + " |\n")
        # Within an arm: each extra evaluation against the last eval.csv row, paired by seed.
        last = [c for c in columns if c.startswith("step")][-1]
        for extra in (c for c in columns if not c.startswith("step")):
            shared = [s for s, f in seeds.items() if extra in f and last in f]
            if shared:
                print(f"- {extra} − {last}: {interval([seeds[s][extra] - seeds[s][last] for s in shared])} points")
        print()
    names = list(arms)
    print("### Paired differences between arms (points of success, by seed)\n")
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = set.intersection(*(set(f) for f in arms[a].values()), *(set(f) for f in arms[b].values()))
            for column in sorted(common - {"step 0"}):
                shared = sorted(set(arms[a]) & set(arms[b]))
                if len(shared) >= 2:
                    differences = [arms[a][s][column] - arms[b][s][column] for s in shared]
                    print(f"- {a} − {b}, {column}: {interval(differences)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
