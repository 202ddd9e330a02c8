"""Reading datasets on demand: `fowm.dataset.lazy` reads only the rows asked for, episode by episode
the same arrays as `load`, and `fowm.dataset.Windows` is a torch Dataset of training windows."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from fowm import dataset
from fowm.servers.local_server import find_binary

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def reach_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("lazy") / "reach"
    result = subprocess.run([str(find_binary("fowm-agent")), "collect", "--task", "xarm/reach", "--policy",
                             "scripted:noise=0.2", "--episodes", "5", "--obs", "all", "--image-size", "16",
                             "--out", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    return out


def test_lazy_episodes_equal_the_loaded_ones(reach_data):
    loaded = dataset.load(reach_data)
    lazy = dataset.lazy(reach_data)
    assert len(lazy) == len(loaded) == 5
    for eager, on_demand in zip(loaded.episodes(), lazy.episodes()):
        for key in ("action", "reward", "terminated", "truncated", "success"):
            np.testing.assert_array_equal(eager[key], on_demand[key])
        assert set(eager["obs"]) == set(on_demand["obs"]) == {"rgb", "state"}
        for key in eager["obs"]:
            np.testing.assert_array_equal(eager["obs"][key], on_demand["obs"][key])
    third = lazy.episode(3)
    assert third["obs"]["rgb"].shape == (third["action"].shape[0] + 1, 3, 16, 16)


def test_windows_is_a_torch_dataset_of_horizon_windows(reach_data):
    windows = dataset.Windows(reach_data, horizon=5)
    loaded = dataset.load(reach_data)
    lengths = loaded.episode_length.tolist()
    assert len(windows) == sum(n - 4 for n in lengths)
    item = windows[len(windows) - 1]  # the last window of the last episode
    assert item["action"].shape == (5, 3) and item["obs"]["state"].shape == (6, 4)
    last = list(loaded.episodes())[-1]
    np.testing.assert_array_equal(item["action"].numpy(), last["action"][-5:])
    np.testing.assert_array_equal(item["obs"]["state"].numpy(), last["obs"]["state"][-6:])
    loader = torch.utils.data.DataLoader(windows, batch_size=8, shuffle=True)
    batch = next(iter(loader))
    assert batch["action"].shape == (8, 5, 3) and batch["obs"]["rgb"].shape == (8, 6, 3, 16, 16)
    with pytest.raises(ValueError, match="horizon"):
        dataset.Windows(reach_data, horizon=0)


def test_load_reads_through_safe_open_into_whole_arrays(tmp_path, monkeypatch):
    """`load` copies each tensor once out of safe_open's maps into arrays for the whole dataset (never
    safetensors.numpy.load_file), with the same result as concatenating the chunks."""
    import safetensors.numpy
    from safetensors.numpy import load_file

    rng = np.random.default_rng(0)
    lengths = [3, 5, 2, 4, 6]
    episodes = [{
        "obs": {"rgb": rng.integers(0, 255, size=(n + 1, 3, 8, 8), dtype=np.uint8),
                "state": rng.normal(size=(n + 1, 4)).astype(np.float32)},
        "action": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32), "reward": rng.normal(size=n).astype(np.float32),
        "terminated": np.zeros(n, np.uint8), "truncated": np.eye(n, dtype=np.uint8)[-1], "success": np.eye(n, dtype=np.uint8)[-1],
    } for n in lengths]
    manifest = dataset.new_manifest(task="xarm/reach", observations={"rgb": {"dtype": "uint8", "shape": [3, 8, 8]},
                                                                     "state": {"dtype": "float32", "shape": [4]}},
                                    action_low=[-1] * 3, action_high=[1] * 3, source_policy="scripted", command="test",
                                    image_size=8, has_success=True)
    monkeypatch.setattr(dataset, "CHUNK_EPISODES", 2)
    written = dataset.write_episodes(tmp_path / "data", manifest, episodes)
    assert len(written["chunks"]) == 3 and written["steps"] == 20 and written["success_rate"] == 1.0

    chunks = [load_file(tmp_path / "data" / chunk["file"]) for chunk in written["chunks"]]
    monkeypatch.setattr(safetensors.numpy, "load_file", lambda *args, **kwargs: pytest.fail("load used load_file"))
    data = dataset.load(tmp_path / "data")
    for name in chunks[0]:
        expected = np.concatenate([chunk[name] for chunk in chunks])
        actual = data.obs[name[4:]] if name.startswith("obs.") else getattr(data, name)
        assert actual.dtype == expected.dtype
        np.testing.assert_array_equal(actual, expected)
    for mine, original in zip(data.episodes(), episodes):
        np.testing.assert_array_equal(mine["obs"]["rgb"], original["obs"]["rgb"])
        np.testing.assert_array_equal(mine["action"], original["action"])
    with pytest.raises(dataset.DatasetError, match="already exists"):
        dataset.write_episodes(tmp_path / "data", manifest, episodes)


def test_a_loaded_datasets_manifest_rewrites_it_relabelled(tmp_path, monkeypatch):
    """Rewriting a dataset with its own manifest (here with new rewards) gives a dataset of just the new
    chunks and totals: none of the source's chunks or counts carry over, and the source's manifest is
    left as it was."""
    rng = np.random.default_rng(1)
    episodes = [{
        "obs": {"state": rng.normal(size=(n + 1, 4)).astype(np.float32)},
        "action": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32), "reward": rng.normal(size=n).astype(np.float32),
        "terminated": np.zeros(n, np.uint8), "truncated": np.eye(n, dtype=np.uint8)[-1], "success": np.eye(n, dtype=np.uint8)[-1],
    } for n in [3, 4, 5]]
    manifest = dataset.new_manifest(task="xarm/push", observations={"state": {"dtype": "float32", "shape": [4]}},
                                    action_low=[-1] * 3, action_high=[1] * 3, source_policy="scripted", command="test",
                                    has_success=True)
    monkeypatch.setattr(dataset, "CHUNK_EPISODES", 2)
    dataset.write_episodes(tmp_path / "source", manifest, episodes)
    source = dataset.load(tmp_path / "source")
    before = json.dumps(source.manifest, sort_keys=True)
    relabelled = [{**episode, "reward": episode["reward"] + 1} for episode in source.episodes()]
    written = dataset.write_episodes(tmp_path / "relabelled", source.manifest, relabelled)
    assert json.dumps(source.manifest, sort_keys=True) == before
    assert (written["episodes"], written["steps"], len(written["chunks"])) == (3, 12, 2)
    again = dataset.load(tmp_path / "relabelled")
    for mine, original in zip(again.episodes(), source.episodes()):
        np.testing.assert_allclose(mine["reward"], original["reward"] + 1)
