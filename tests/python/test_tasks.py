"""Every task in every observation mode is a well-formed gymnasium env, served by a real server."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fowm

TASKS = list(fowm.TASKS)
# The simulated tasks; the real ones need a controller (tests/python/test_real_robot.py).
SIM_TASKS = [task for task in TASKS if task.startswith("xarm/")]
STATE_DIMS = {"xarm/reach": 14, "xarm/lift": 28, "xarm/pick": 28}


def make(server, task, **kwargs):
    return fowm.make(task, connect=server.endpoint, namespace=server.namespace, **kwargs)


def test_the_server_lists_exactly_these_tasks(server):
    client = fowm.Client(server.endpoint, server.namespace)
    assert sorted(client.info(server.name)["tasks"]) == sorted(TASKS)
    client.close()


@pytest.mark.parametrize("task", SIM_TASKS)
@pytest.mark.parametrize("obs", ["state", "rgb", "all"])
def test_check_env(server, task, obs):
    with make(server, task, obs=obs, image_size=32, render_mode="rgb_array", render_size=48) as env:
        check_env(env)
        frame = env.render()
        assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8 and frame.std() > 0
        if obs == "state":
            assert env.observation_space.shape == (STATE_DIMS.get(task, 35),)
        elif obs == "rgb":
            assert env.observation_space == gym.spaces.Box(0, 255, (3, 32, 32), np.uint8)
        else:
            assert set(env.observation_space.spaces) == {"rgb", "state"}
            assert env.observation_space["state"].shape == (4,)
        action_dims = 4 if task in ("xarm/lift", "xarm/pick") else 3
        assert env.action_space == gym.spaces.Box(-1.0, 1.0, (action_dims,), np.float32)


def test_action_repeat_and_frame_stack(server):
    with make(server, "xarm/push", obs="rgb", image_size=48, action_repeat=2, frame_stack=3) as env:
        assert env.max_episode_steps == 25
        assert env.observation_space.shape == (9, 48, 48)
        obs, _ = env.reset(seed=0)
        np.testing.assert_array_equal(obs[0:3], obs[6:9])
        obs, *_ = env.step(np.array([1.0, 0.0, 0.0], np.float32))
        assert obs.shape == (9, 48, 48)


def test_bad_options_name_the_option(server):
    with pytest.raises(fowm.BadRequest, match="image_size"):
        make(server, "xarm/reach", obs="rgb", image_size=0)
    with pytest.raises(fowm.BadRequest, match="frame_stack"):
        make(server, "xarm/reach", frame_stack=99)
    with pytest.raises(ValueError, match="obs"):
        make(server, "xarm/reach", obs="depth")


def test_the_d4rl_hopper_is_a_gymnasium_env_that_falls_and_terminates(server):
    with make(server, "d4rl/hopper", render_mode="rgb_array", render_size=48) as env:
        check_env(env)
        assert env.observation_space.shape == (11,)
        assert env.action_space == gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        assert env.max_episode_steps == 1000
        assert env.render().std() > 0
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(300):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
            if terminated or truncated:
                break
        assert terminated and not truncated, "a random hopper falls"
        assert obs[0] <= 0.7 or abs(obs[1]) >= 0.2, obs
        assert info["is_success"] is False and "x_velocity" in info
    with pytest.raises(fowm.BadRequest, match="observes its state only"):
        make(server, "d4rl/hopper", obs="rgb")
    env = gym.make("fowm/D4rlHopper-v0", connect=server.endpoint, namespace=server.namespace)
    assert env.spec.max_episode_steps == 1000
    check_env(env.unwrapped)
    env.close()


def test_the_d4rl_antmaze_is_a_gymnasium_env_with_a_sparse_goal(server):
    with make(server, "d4rl/antmaze-medium", render_mode="rgb_array", render_size=48) as env:
        check_env(env)
        assert env.observation_space.shape == (29,)
        assert env.action_space == gym.spaces.Box(-1.0, 1.0, (8,), np.float32)
        assert env.max_episode_steps == 1000
        assert env.render().std() > 0
        obs, info = env.reset(seed=0)
        assert abs(obs[0]) <= 0.1 and abs(obs[1]) <= 0.1, "the ant starts at the origin"
        assert 19.0 <= info["goal_distance"] / np.sqrt(2) <= 20.5 + 0.2
        for _ in range(20):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert reward == 0.0 and not terminated and info["is_success"] is False
    env = gym.make("fowm/D4rlAntmazeMedium-v0", connect=server.endpoint, namespace=server.namespace)
    assert env.spec.max_episode_steps == 1000
    env.close()
