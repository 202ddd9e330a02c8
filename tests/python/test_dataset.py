"""Datasets across the language boundary: Rust-collected data read with safetensors.numpy, and D4RL
files (written here with h5py) imported and then checked by the Rust tools."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest
from safetensors.numpy import load_file

import fowm
from fowm import dataset
from fowm.servers.local_server import find_binary


def agent(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(find_binary("fowm-agent")), *args], capture_output=True, text=True, timeout=300)


def test_rust_datasets_load_with_safetensors_numpy(tmp_path, server):
    out = tmp_path / "reach"
    result = agent("collect", "--task", "xarm/reach", "--policy", "scripted", "--episodes", "3", "--obs", "all",
                   "--seed", "4", "--out", str(out))
    assert result.returncode == 0, result.stderr
    raw = load_file(out / "chunk-00000.safetensors")
    assert raw["obs.rgb"].dtype == np.uint8 and raw["obs.rgb"].shape == (78, 3, 84, 84)
    assert raw["obs.state"].dtype == np.float32 and raw["obs.state"].shape == (78, 4)
    assert raw["action"].shape == (75, 3) and raw["episode_length"].tolist() == [25, 25, 25]

    data = dataset.load(out)
    assert len(data) == 3 and data.manifest["success_rate"] == 1.0
    episodes = list(data.episodes())
    assert episodes[2]["obs"]["rgb"].shape == (26, 3, 84, 84)
    assert episodes[2]["truncated"][-1] == 1 and episodes[2]["success"][-1] == 1
    # The stored first frame of episode 2 (seed 4 + 2) is what the env shows after that reset.
    with fowm.make("xarm/reach", obs="all", action_repeat=2, connect=server.endpoint, namespace=server.namespace) as env:
        obs, _ = env.reset(seed=6)
        np.testing.assert_array_equal(episodes[2]["obs"]["rgb"][0], obs["rgb"])
        np.testing.assert_array_equal(episodes[2]["obs"]["state"][0], obs["state"])


def write_d4rl(path, episodes=((5, "terminal"), (4, "timeout"), (3, None)), obs_dim=6, act_dim=3, drop=()):
    rng = np.random.default_rng(0)
    n = sum(length for length, _ in episodes)
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    end = 0
    for length, kind in episodes:
        end += length
        if kind == "terminal":
            terminals[end - 1] = True
        elif kind == "timeout":
            timeouts[end - 1] = True
    columns = {
        "observations": rng.normal(size=(n, obs_dim)),
        "next_observations": rng.normal(size=(n, obs_dim)),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }
    with h5py.File(path, "w") as handle:
        for key, value in columns.items():
            if key not in drop:
                handle[key] = value
    return columns


def write_d4rl_like(path, kind, episodes):
    """A file with the key layout, dtypes and shapes of D4RL's own: `hopper` as hopper-medium-v2.hdf5
    (with next_observations, infos/* and metadata/*), `antmaze` as antmaze-medium-play-v2.hdf5
    (no next_observations; infos/goal, qpos, qvel)."""
    rng = np.random.default_rng(1)
    obs_dim, act_dim, nq, nv = (11, 3, 6, 6) if kind == "hopper" else (29, 8, 15, 14)
    n = sum(length for length, _ in episodes)
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    end = 0
    for length, ending in episodes:
        end += length
        if ending in ("terminal", "both"):
            terminals[end - 1] = True
        if ending in ("timeout", "both"):
            timeouts[end - 1] = True
    observations = rng.normal(size=(n, obs_dim)).astype(np.float32)
    with h5py.File(path, "w") as handle:
        handle["observations"] = observations
        handle["actions"] = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
        handle["rewards"] = rng.normal(size=n).astype(np.float32)
        handle["terminals"] = terminals
        handle["timeouts"] = timeouts
        handle["infos/qpos"] = rng.normal(size=(n, nq))
        handle["infos/qvel"] = rng.normal(size=(n, nv))
        if kind == "hopper":
            handle["next_observations"] = rng.normal(size=(n, obs_dim)).astype(np.float32)
            handle["infos/action_log_probs"] = rng.normal(size=n).astype(np.float32)
            handle["metadata/algorithm"] = np.bytes_("SAC")
            handle["metadata/policy/fc0/weight"] = rng.normal(size=(256, obs_dim)).astype(np.float32)
        else:
            handle["infos/goal"] = np.tile(np.float32([20.5, 20.5]), (n, 1))
    return {key: np.asarray(h5py.File(path, "r")[key]) for key in ("observations", "actions", "rewards")}


def test_d4rls_own_hopper_layout_imports_with_its_terminals_and_timeouts(tmp_path):
    source = tmp_path / "hopper-medium-v2.hdf5"
    columns = write_d4rl_like(source, "hopper", ((7, "terminal"), (1000, "timeout"), (4, "terminal")))
    out = tmp_path / "hopper"
    dataset.import_d4rl(source, out, task="d4rl/hopper")
    assert agent("dataset", "check", str(out)).returncode == 0
    data = dataset.load(out)
    assert data.manifest["task"] == "d4rl/hopper" and data.manifest["observations"]["state"]["shape"] == [11]
    assert data.episode_length.tolist() == [7, 1000, 4]
    first, second, third = data.episodes()
    assert first["terminated"][-1] and not first["truncated"].any(), "a fall is terminal"
    assert second["truncated"][-1] and not second["terminated"].any(), "a timeout is not"
    np.testing.assert_array_equal(second["action"], columns["actions"][7:1007])


def test_d4rls_own_antmaze_layout_imports_as_qlearning_dataset_reads_it(tmp_path):
    source = tmp_path / "antmaze-medium-play-v2.hdf5"
    columns = write_d4rl_like(source, "antmaze", ((6, "timeout"), (3, "terminal"), (5, "timeout"), (4, "both")))
    out = tmp_path / "antmaze"
    dataset.import_d4rl(source, out, task="d4rl/antmaze-medium")
    assert agent("dataset", "check", str(out)).returncode == 0
    data = dataset.load(out)
    # No next_observations: each timeout step is dropped (its next observation is unknown), the
    # step before it ends the episode truncated, with the timeout row's observation as its last; a
    # row both terminal and timeout is a timeout row, dropped too (as qlearning_dataset does).
    assert data.episode_length.tolist() == [5, 3, 4, 3]
    first, second, third, fourth = data.episodes()
    assert fourth["truncated"].tolist() == [0, 0, 1] and not fourth["terminated"].any()
    assert first["truncated"].tolist() == [0, 0, 0, 0, 1] and not first["terminated"].any()
    np.testing.assert_array_equal(first["obs"]["state"], columns["observations"][0:6])
    np.testing.assert_array_equal(first["action"], columns["actions"][0:5])
    assert second["terminated"].tolist() == [0, 0, 1], "the terminal step is kept"
    np.testing.assert_array_equal(second["obs"]["state"], columns["observations"][6:10])
    np.testing.assert_array_equal(third["reward"], columns["rewards"][9:13])


def test_d4rl_import_round_trips_and_passes_the_rust_check(tmp_path):
    source = tmp_path / "small.hdf5"
    columns = write_d4rl(source)
    out = tmp_path / "imported"
    result = subprocess.run([sys.executable, "-m", "fowm.dataset", "import-d4rl", str(source), "--task", "xarm/reach",
                             "--out", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "3 episodes, 12 steps" in result.stdout

    check = agent("dataset", "check", str(out))
    assert check.returncode == 0, check.stdout + check.stderr
    stats = agent("dataset", "stats", str(out))
    assert "episodes: 3" in stats.stdout and "success rate: unknown" in stats.stdout, stats.stdout

    data = dataset.load(out)
    assert data.manifest["source_policy"] == "d4rl:small.hdf5" and data.manifest["success_rate"] is None
    assert data.episode_length.tolist() == [5, 4, 3]
    first, second, last = data.episodes()
    np.testing.assert_array_equal(first["obs"]["state"][:5], columns["observations"][:5].astype(np.float32))
    np.testing.assert_array_equal(first["obs"]["state"][5], columns["next_observations"][4].astype(np.float32))
    np.testing.assert_array_equal(second["action"], columns["actions"][5:9])
    assert first["terminated"].tolist() == [0, 0, 0, 0, 1] and second["truncated"].tolist() == [0, 0, 0, 1]
    assert last["truncated"].tolist() == [0, 0, 1], "a trailing unfinished episode is kept, truncated"


def test_d4rl_import_names_what_is_wrong(tmp_path):
    source = tmp_path / "partial.hdf5"
    write_d4rl(source, drop=("timeouts", "terminals"))
    with pytest.raises(dataset.DatasetError, match="missing terminals, timeouts"):
        dataset.import_d4rl(source, tmp_path / "out", task="xarm/reach")
    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"not hdf5")
    with pytest.raises(dataset.DatasetError, match="cannot read as HDF5"):
        dataset.import_d4rl(garbage, tmp_path / "out", task="xarm/reach")
    with pytest.raises(dataset.DatasetError, match="manifest.json"):
        dataset.load(tmp_path / "nothing-here")
