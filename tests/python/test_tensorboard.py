"""`fowm-agent train` writes TensorBoard event files beside its CSVs (RUN/tb/), read back here by
tensorboard's own reader (EventAccumulator): the same losses, episode and evaluation figures as
metrics.csv and eval.csv, and the speed; `--no-tb` writes none.

tensorboard (and protobuf, which its reader decodes with) is installed without dependencies into a
cached test-only folder, `.cache/test-packages/tensorboard-2.21.0/`, never into the project's
environment.
"""

from __future__ import annotations

import csv
import subprocess

import pytest
from fowm.servers.local_server import find_binary
from packages import install

PACKAGES = ["tensorboard==2.21.0", "protobuf==7.37.1"]

TINY = ["--set", "mlp_dim=32", "--set", "batch_size=16", "--set", "num_samples=16", "--set", "num_elites=4",
        "--set", "iterations=1", "--set", "eval_episodes=2", "--set", "offline_steps=200", "--set", "eval_freq=100",
        "--set", "train_steps=50", "--set", "seed_steps=0"]


def agent_cli(*args: str) -> None:
    out = subprocess.run([str(find_binary("fowm-agent")), *args], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tb-data")
    agent_cli("collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.2", "--episodes", "2",
              "--out", str(root / "data"))
    return root / "data"


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_run_writes_tensorboard_events_that_tensorboard_reads(data, tmp_path):
    install("tensorboard-2.21.0", PACKAGES)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    agent_cli("train", "--task", "xarm/reach", "--dataset", str(data), "--out", str(run), *TINY)
    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/consistency_loss", "train/value_loss", "train/pi_loss", "eval/episode_reward",
            "eval/episode_success", "episode/reward", "episode/success",
            "speed/offline_updates_per_second"} <= tags, tags

    # Evaluations: one point per eval.csv row, at its step, with its values (float32 on disk).
    evals = rows(run / "eval.csv")
    success = events.Scalars("eval/episode_success")
    assert [e.step for e in success] == [int(r["step"]) for r in evals]
    assert [e.value for e in success] == pytest.approx([float(r["episode_success"]) for r in evals], abs=1e-6)
    returns = events.Scalars("eval/episode_reward")
    assert [e.value for e in returns] == pytest.approx([float(r["episode_reward"]) for r in evals], rel=1e-6)

    # Updates: one point per metrics.csv row.
    metrics = rows(run / "metrics.csv")
    losses = events.Scalars("train/value_loss")
    assert [e.step for e in losses] == [int(r["step"]) for r in metrics]
    assert [e.value for e in losses] == pytest.approx([float(r["value_loss"]) for r in metrics], rel=1e-6)
    online = [r for r in metrics if r["phase"] == "online"]
    assert len(events.Scalars("episode/success")) == len(online) > 0
    assert all(e.value > 0 for e in events.Scalars("speed/offline_updates_per_second"))


def test_no_tb_writes_no_event_files(data, tmp_path):
    run = tmp_path / "run"
    agent_cli("train", "--task", "xarm/reach", "--dataset", str(data), "--out", str(run), "--no-tb", *TINY,
              "--set", "offline_steps=10", "--set", "train_steps=0")
    assert (run / "eval.csv").is_file() and not (run / "tb").exists()
