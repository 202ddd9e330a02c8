"""The real-robot tasks from Python, against the controller twin (`fowm-server twin`): with no
options `fowm.make("real/xarm7-reach", obs="all")` finds a twin on this machine's controller ports."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.passive_env_checker import (
    check_action_space, check_observation_space, env_reset_passive_checker, env_step_passive_checker,
)

import fowm
from fowm import LocalServer, LocalTwin


@pytest.fixture(scope="module")
def default_twin():
    """A twin, and a server given the robot config the twin wrote: the make options that reach it."""
    with LocalTwin(scene="reach", speed=10.0) as twin, LocalServer(args=["--robot-config", twin.robot_config]) as server:
        yield twin, {"connect": server.endpoint, "namespace": server.namespace}


def test_make_real_reach_runs_against_a_twin_through_a_server_with_its_robot_config(default_twin):
    twin, extra = default_twin
    env = fowm.make("real/xarm7-reach", obs="all", **extra)
    try:
        space = env.observation_space
        assert space["rgb"].shape == (3, 224, 224) and space["rgb"].dtype == np.uint8
        assert space["state"].shape == (8,)
        assert env.action_space.shape == (2,)
        obs, info = env.reset(seed=1)
        assert obs["rgb"].shape == (3, 224, 224) and obs["state"].shape == (8,)
        assert info["reward_provider"] == "twin"
        rng = np.random.default_rng(0)
        for _ in range(5):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
            assert reward in (0.0, 1.0) and not terminated
            assert "is_success" in info
            # Positions are relative to the safety cube's centre: inside its 15 cm half side.
            assert np.all(np.abs(obs["state"][:3]) <= 0.15 + 1e-3), obs["state"]
        env.unwrapped.emergency_stop()
        with pytest.raises(fowm.EpisodeOver):
            env.step([0.0, 0.0])
    finally:
        env.close()


def test_a_server_without_a_robot_config_drives_no_arm(server):
    with pytest.raises(fowm.BadRequest, match="drives no arm"):
        fowm.make("real/xarm7-reach", connect=server.endpoint, namespace=server.namespace)


def test_the_gymnasium_ids_and_robot_options_are_checked(default_twin):
    twin, extra = default_twin
    with pytest.raises(ValueError, match="unknown robot options"):
        fowm.make("real/xarm7-pick", robot={"arm": "left"}, **extra)
    with pytest.raises(fowm.BadRequest, match="magic"):
        fowm.make("real/xarm7-pick", robot={"reward": "magic"}, **extra)
    env = gym.make("fowm/RealXarm7Pick-v0", obs="state", **extra)
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (8,) and env.action_space.shape == (4,)
        assert env.spec.id == "fowm/RealXarm7Pick-v0"
    finally:
        env.close()


@pytest.mark.parametrize("task", ["real/xarm7-reach", "real/xarm7-pick"])
@pytest.mark.parametrize("obs", ["state", "all"])
def test_the_real_tasks_pass_gymnasiums_env_checks(default_twin, task, obs):
    """gymnasium's checks of spaces, reset and step; not its determinism checks: a real arm (and
    the twin, whose physics runs on the wall clock) never repeats an episode to the last bit."""
    twin, extra = default_twin
    with fowm.make(task, obs=obs, image_size=64, render_mode="rgb_array", render_size=48, **extra) as env:
        check_observation_space(env.observation_space)
        check_action_space(env.action_space)
        obs_0, _ = env_reset_passive_checker(env, seed=0)
        assert env.observation_space.contains(obs_0)
        env.action_space.seed(0)
        step = env_step_passive_checker(env, env.action_space.sample())
        assert env.observation_space.contains(step[0])
        frame = env.render()
        assert frame.shape == (48, 48, 3) and frame.std() > 0
