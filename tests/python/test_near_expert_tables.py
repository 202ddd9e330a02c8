"""scripts/near_expert_tables.py: per-seed success tables and paired differences from runs' small files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "near_expert_tables.py"


def write_run(folder: Path, successes: list[float], pi: list[int]) -> None:
    folder.mkdir(parents=True)
    (folder / "run.toml").write_text('task = "xarm/push"\n')
    rows = "".join(f"{1000 * i},0,offline,-1.0,{s}\n" for i, s in enumerate(successes))
    (folder / "eval.csv").write_text("step,env_step,phase,episode_reward,episode_success\n" + rows)
    (folder / "eval_episodes.csv").write_text("step,episode_success\n0,0\n")
    episodes = "".join(f"{i},{1000000 + i},-1.0,{s},25\n" for i, s in enumerate(pi))
    (folder / "eval_pi.csv").write_text("episode,seed,episode_reward,episode_success,episode_length\n" + episodes)


def test_tables_give_each_seed_the_mean_and_paired_differences(tmp_path):
    write_run(tmp_path / "push/fowm/seed-1", [0.0, 0.25], [1, 1, 0, 0])
    write_run(tmp_path / "push/fowm/seed-2", [0.0, 0.35], [1, 0, 0, 0])
    write_run(tmp_path / "push/raw/seed-1", [0.0, 0.05], [0, 0, 0, 0])
    write_run(tmp_path / "push/raw/seed-2", [0.0, 0.15], [1, 0, 0, 0])
    out = subprocess.run([sys.executable, SCRIPT, tmp_path], capture_output=True, text=True, check=True).stdout
    assert "### push/fowm" in out and "| seed | step 0 | step 1000 | pi |" in out
    assert "| 1 | 0 | 25 | 50 |" in out and "| mean | **0.0** | **30.0** | **37.5** |" in out
    # π − the last evaluation, by seed: +25 and −10.
    assert "- pi − step 1000: +7.5" in out
    # fowm − raw by seed at step 1000: +20 both times (an interval of zero width); step 0 left out.
    assert "- push/fowm − push/raw, step 1000: +20.0 [+20.0, +20.0]" in out
    assert "step 0:" not in out


def test_a_folder_without_runs_is_an_error(tmp_path):
    done = subprocess.run([sys.executable, SCRIPT, tmp_path], capture_output=True, text=True)
    assert done.returncode == 1 and "no runs under" in done.stderr
