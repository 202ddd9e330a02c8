"""Writes tests/fixtures/rliable.json: what rliable (Agarwal et al., NeurIPS 2021) computes on fixed
scores, for the Rust statistics in agent/lab/src/stats.rs to be tested against.

    python -m venv /tmp/rl && /tmp/rl/bin/pip install rliable==1.2.0
    /tmp/rl/bin/python scripts/stats/rliable_fixture.py [--out tests/fixtures/rliable.json]

rliable is not a dependency of the project: only these numbers are committed. Scores are
(runs × tasks) matrices of success rates in steps of 1/20 (20 evaluation episodes), so ties occur
as in real reports. For each case: the IQM and the mean with their 95 % stratified-bootstrap
percentile intervals (`get_interval_estimates`, runs resampled within each task), the probability
of improvement of X over Y with its interval (independent stratified resamples of both), and the
score distribution (performance profile) at fixed thresholds with its intervals.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import rliable
from rliable import library, metrics

REPS = 50_000
TAUS = [0.0, 0.25, 0.5, 0.75, 0.9]


def cases() -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.RandomState(7)

    def scores(runs: int, tasks: int, centre: float, spread: float) -> np.ndarray:
        raw = np.clip(rng.normal(centre, spread, size=(runs, tasks)), 0, 1)
        return np.round(raw * 20) / 20  # success over 20 episodes

    return {
        "one_task": {"x": scores(8, 1, 0.6, 0.2), "y": scores(8, 1, 0.45, 0.2)},
        "two_tasks": {"x": scores(10, 2, 0.55, 0.25), "y": scores(10, 2, 0.5, 0.25)},
        "uneven_runs": {"x": scores(5, 1, 0.7, 0.15), "y": scores(9, 1, 0.7, 0.15)},
    }


def interval(point, ci) -> dict:
    return {"value": float(np.squeeze(point)), "lo": float(np.squeeze(ci[0])), "hi": float(np.squeeze(ci[1]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("tests/fixtures/rliable.json"))
    args = parser.parse_args()
    out = {"rliable": rliable.__version__ if hasattr(rliable, "__version__") else "1.2.0", "reps": REPS,
           "confidence": 0.95, "method": "percentile", "taus": TAUS, "cases": {}}
    for name, data in cases().items():
        x, y = data["x"], data["y"]
        entry = {"x": x.tolist(), "y": y.tolist()}
        for stat, func in (("iqm", metrics.aggregate_iqm), ("mean", metrics.aggregate_mean)):
            point, ci = library.get_interval_estimates(
                {"x": x}, lambda s, f=func: np.array([f(s)]), reps=REPS,
                random_state=np.random.RandomState(0))
            entry[stat] = interval(point["x"], ci["x"])
        np.random.seed(0)  # StratifiedIndependentBootstrap draws from np.random
        point, ci = library.get_interval_estimates(
            {"x_over_y": [x, y]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
            reps=REPS, random_state=np.random.RandomState(0))
        entry["probability_of_improvement"] = interval(point["x_over_y"], ci["x_over_y"])
        profile, profile_ci = library.create_performance_profile({"x": x}, TAUS, reps=REPS)
        entry["profile"] = [{"tau": t, "value": float(v), "lo": float(lo), "hi": float(hi)}
                            for t, v, lo, hi in zip(TAUS, profile["x"], profile_ci["x"][0], profile_ci["x"][1])]
        out["cases"][name] = entry
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
