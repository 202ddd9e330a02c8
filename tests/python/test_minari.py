"""Minari datasets: ours exported and read back by the official `minari` package (load_dataset), Minari
datasets made by minari's own DataCollector imported into ours, and bad input named.

minari (and pillow, which its hdf5 storage imports) is installed without dependencies into a cached
test-only folder, `.cache/test-packages/minari-0.5.4/`, never into the project's environment; its
other dependencies (gymnasium, h5py, numpy, packaging, typing_extensions) are the project's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from fowm import dataset
from fowm.dataset import cli as dataset_cli
from fowm.servers.local_server import find_binary
from packages import install

PACKAGES = ["minari==0.5.4", "pillow==11.3.0"]


@pytest.fixture(scope="module")
def minari(tmp_path_factory):
    install("minari-0.5.4", PACKAGES)
    root = tmp_path_factory.mktemp("minari-datasets")
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    import minari

    yield minari
    if previous is None:
        del os.environ["MINARI_DATASETS_PATH"]
    else:
        os.environ["MINARI_DATASETS_PATH"] = previous


def test_ours_exported_are_read_by_minari_load_dataset_and_import_back(minari, reach, tmp_path):
    result = subprocess.run([sys.executable, "-m", "fowm.dataset", "export-minari", str(reach),
                             "--dataset-id", "fowm/reach/scripted-v0"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    loaded = minari.load_dataset("fowm/reach/scripted-v0")
    assert loaded.total_episodes == 3 and loaded.total_steps == 75
    assert isinstance(loaded.observation_space, gym.spaces.Dict)
    assert loaded.observation_space["rgb"].shape == (3, 32, 32) and loaded.action_space.shape == (3,)
    ours = list(dataset.load(reach).episodes())
    for theirs, mine in zip(loaded.iterate_episodes(), ours):
        np.testing.assert_array_equal(theirs.observations["rgb"], mine["obs"]["rgb"])
        np.testing.assert_array_equal(theirs.observations["state"], mine["obs"]["state"])
        np.testing.assert_array_equal(theirs.actions, mine["action"])
        np.testing.assert_allclose(theirs.rewards, mine["reward"])
        np.testing.assert_array_equal(theirs.truncations, mine["truncated"].astype(bool))
        np.testing.assert_array_equal(theirs.terminations, mine["terminated"].astype(bool))
        np.testing.assert_array_equal(theirs.infos["success"][1:], mine["success"].astype(bool))
    assert [e["seed"] for e in loaded.storage.get_episode_metadata(range(3))] == [3, 4, 5]

    # And back, by id: the same dataset.
    back = tmp_path / "back"
    dataset_cli.main(["import-minari", "fowm/reach/scripted-v0", "--task", "xarm/reach", "--out", str(back)])
    again = dataset.load(back)
    original = dataset.load(reach)
    for key in ("action", "reward", "terminated", "truncated", "success", "episode_length"):
        np.testing.assert_array_equal(getattr(again, key), getattr(original, key))
    for key in ("rgb", "state"):
        np.testing.assert_array_equal(again.obs[key], original.obs[key])
    assert again.manifest["success_rate"] == original.manifest["success_rate"]
    check = subprocess.run([str(find_binary("fowm-agent")), "dataset", "check", str(back)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


def make_minari_dataset(minari, dataset_id: str, episodes: int = 3):
    """A dataset written by minari itself (create_dataset_from_buffers; its DataCollector would need
    jax) from episodes of gymnasium's Pendulum, cut at 7 steps (truncated), with a success info."""
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Pendulum-v1", max_episode_steps=7)
    buffers = []
    for seed in range(episodes):
        observation, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        observations, actions, rewards, terminations, truncations, success = [observation], [], [], [], [], [False]
        done = False
        while not done:
            action = env.action_space.sample()
            observation, reward, terminated, truncated, _ = env.step(action)
            observations.append(observation)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            success.append(bool(reward > -1.0))
            done = terminated or truncated
        buffers.append(EpisodeBuffer(id=seed, seed=seed, observations=np.stack(observations), actions=np.stack(actions),
                                     rewards=rewards, terminations=terminations, truncations=truncations,
                                     infos={"success": np.array(success)}))
    return minari.create_dataset_from_buffers(dataset_id, buffers, env=env, eval_env=env, algorithm_name="random",
                                              author="fowm tests", author_email="tests@example.invalid",
                                              code_permalink="https://example.invalid", description="test")


def test_datasets_made_by_minari_import(minari, tmp_path):
    made = make_minari_dataset(minari, "tests/pendulum/random-v0")
    out = tmp_path / "ours"
    folder = Path(os.environ["MINARI_DATASETS_PATH"]) / "tests/pendulum/random-v0"
    from fowm.dataset.minari import import_minari

    manifest = import_minari(folder, out, task="pendulum")
    assert manifest["episodes"] == 3 and manifest["steps"] == 21 and manifest["obs_mode"] == "state"
    assert manifest["source_policy"] == "minari:tests/pendulum/random-v0" and manifest["action_low"] == [-2.0]
    data = dataset.load(out)
    for theirs, mine in zip(made.iterate_episodes(), data.episodes()):
        np.testing.assert_array_equal(mine["obs"]["state"], theirs.observations.astype(np.float32))
        np.testing.assert_array_equal(mine["action"], theirs.actions.astype(np.float32))
        np.testing.assert_array_equal(mine["reward"], theirs.rewards.astype(np.float32))
        assert mine["truncated"].tolist() == [0] * 6 + [1]
        np.testing.assert_array_equal(mine["success"], theirs.infos["success"][1:])


def test_bad_minari_datasets_are_named_and_leave_nothing(minari, tmp_path):
    from fowm.dataset.minari import export_minari, import_minari

    def fails(source, match: str) -> None:
        out = tmp_path / "out"
        with pytest.raises(dataset.DatasetError, match=match):
            import_minari(source, out, task="pendulum")
        assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")], "partial output left"

    fails(tmp_path / "nothing", r"nothing: not a Minari dataset folder .*metadata\.json missing")
    make_minari_dataset(minari, "tests/bad/random-v0")
    data_dir = Path(os.environ["MINARI_DATASETS_PATH"]) / "tests/bad/random-v0" / "data"
    metadata = json.loads((data_dir / "metadata.json").read_text())
    (data_dir / "metadata.json").write_text(json.dumps({**metadata, "data_format": "arrow"}))
    fails("tests/bad/random-v0", r"metadata\.json: data_format 'arrow' is not supported")
    (data_dir / "metadata.json").write_text(json.dumps({k: v for k, v in metadata.items() if k != "action_space"}))
    fails("tests/bad/random-v0", r"metadata\.json: missing field 'action_space'")
    (data_dir / "metadata.json").write_text(json.dumps(metadata))

    import h5py

    with h5py.File(data_dir / "main_data.hdf5", "a") as handle:
        rewards = handle["episode_2/rewards"][()]
        del handle["episode_2/rewards"]
        handle["episode_2/rewards"] = rewards[:-1]
    fails("tests/bad/random-v0", r"main_data\.hdf5 episode_2: observations \(state\) has 8 rows, expected 7")
    with h5py.File(data_dir / "main_data.hdf5", "a") as handle:
        del handle["episode_2/rewards"]
        rewards[3] = np.inf
        handle["episode_2/rewards"] = rewards
    fails("tests/bad/random-v0", r"main_data\.hdf5 episode_2: rewards row 3 is not finite")

    with pytest.raises(dataset.DatasetError, match="not a Minari dataset id"):
        export_minari(tmp_path / "nothing", "no version")
    with pytest.raises(dataset.DatasetError, match=r"nothing/manifest\.json"):
        export_minari(tmp_path / "nothing", "tests/y-v0", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


class _SpacesOf(gym.Env):
    """An env with the spaces of Minari's `mujoco/hopper/*` (gymnasium's Hopper-v5: Box(11) float64
    observations, Box(3) actions in [-1, 1]) or of a goal-conditioned Dict (achieved_goal (2), desired_goal (2),
    observation (27), as Minari's `D4RL/antmaze/*`; Box(8) actions), stepping at random; the hopper falls
    (terminates) at its 5th step."""

    def __init__(self, kind):
        self.kind = kind
        if kind == "hopper":
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (11,), np.float64)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        else:
            box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)  # noqa: E731
            self.observation_space = gym.spaces.Dict(
                {"achieved_goal": box(2), "desired_goal": box(2), "observation": box(27)})
            self.action_space = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        terminated = self.kind == "hopper" and self.t == 5
        reward = float(self.np_random.normal()) if self.kind == "hopper" else 0.0
        return self.observation_space.sample(), reward, terminated, False, {}


def make_layout_dataset(minari, kind, dataset_id):
    from minari.data_collector import EpisodeBuffer

    env = gym.wrappers.TimeLimit(_SpacesOf(kind), max_episode_steps=8)
    buffers = []
    for seed in range(3):
        env.observation_space.seed(seed)
        observation, _ = env.reset(seed=seed)
        observations, actions, rewards, terminations, truncations = [observation], [], [], [], []
        done = False
        while not done:
            action = env.action_space.sample()
            observation, reward, terminated, truncated, _ = env.step(action)
            observations.append(observation)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            done = terminated or truncated
        if kind == "hopper":
            observations = np.stack(observations)
        else:
            observations = {key: np.stack([o[key] for o in observations]) for key in observations[0]}
        buffers.append(EpisodeBuffer(id=seed, seed=seed, observations=observations, actions=np.stack(actions),
                                     rewards=rewards, terminations=terminations, truncations=truncations, infos={}))
    return minari.create_dataset_from_buffers(dataset_id, buffers, env=env, algorithm_name="random",
                                              author="fowm tests", author_email="tests@example.invalid",
                                              code_permalink="https://example.invalid", description="test")


def test_the_hopper_layout_imports_as_d4rl_hopper_and_state_keys_pick_a_dicts_subspaces(minari, tmp_path):
    from fowm.dataset.minari import import_minari

    root = Path(os.environ["MINARI_DATASETS_PATH"])
    hopper = make_layout_dataset(minari, "hopper", "mujoco/hopper/medium-v0")
    manifest = import_minari(root / "mujoco/hopper/medium-v0", tmp_path / "hopper", task="d4rl/hopper")
    assert manifest["observations"]["state"] == {"dtype": "float32", "shape": [11]} and manifest["steps"] == 15
    data = dataset.load(tmp_path / "hopper")
    for theirs, mine in zip(hopper.iterate_episodes(), data.episodes()):
        np.testing.assert_array_equal(mine["obs"]["state"], theirs.observations.astype(np.float32))
        assert mine["terminated"].tolist() == [0, 0, 0, 0, 1] and not mine["truncated"].any(), "the fall is terminal"

    # Minari's AntMaze is Gymnasium-Robotics' (another frame and ant), not d4rl/antmaze-medium: only the
    # Dict layout is tested here, under a task of its own.
    antmaze = make_layout_dataset(minari, "antmaze", "tests/goal-dict/random-v0")
    source = root / "tests/goal-dict/random-v0"
    result = subprocess.run([sys.executable, "-m", "fowm.dataset", "import-minari", str(source), "--task",
                             "goal-dict", "--out", str(tmp_path / "antmaze"), "--state-keys",
                             "achieved_goal,observation"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    data = dataset.load(tmp_path / "antmaze")
    assert data.manifest["observations"]["state"]["shape"] == [29], "the two keys, in the order given"
    for theirs, mine in zip(antmaze.iterate_episodes(), data.episodes()):
        expected = np.concatenate([theirs.observations["achieved_goal"], theirs.observations["observation"]], axis=1)
        np.testing.assert_array_equal(mine["obs"]["state"], expected.astype(np.float32))
        assert mine["truncated"].tolist() == [0] * 7 + [1]
    whole = import_minari(source, tmp_path / "whole", task="goal-dict")
    assert whole["observations"]["state"]["shape"] == [31], "without state_keys: every subspace, in key order"
    with pytest.raises(dataset.DatasetError, match="'goal' not among the non-image subspaces"):
        import_minari(source, tmp_path / "bad", task="goal-dict", state_keys=["achieved_goal", "goal"])
    with pytest.raises(dataset.DatasetError, match="state_keys pick subspaces of a Dict"):
        import_minari(root / "mujoco/hopper/medium-v0", tmp_path / "bad", task="d4rl/hopper", state_keys=["x"])
    assert not (tmp_path / "bad").exists()
