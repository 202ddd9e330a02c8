"""gymnasium's conventions on fowm envs: the registration's episode limit, gym.make(...,
max_episode_steps=N) and gym.make_vec, reset options, writable observations, type information."""

from __future__ import annotations

import importlib.resources
import os

import gymnasium as gym
import numpy as np
import pytest

import fowm


def make(server, env_id, **kwargs):
    return gym.make(env_id, connect=server.endpoint, namespace=server.namespace, **kwargs)


def test_the_registration_carries_the_episode_limit_and_gym_make_can_shorten_it(server):
    env = make(server, "fowm/XarmReach-v0")
    try:
        assert env.spec.max_episode_steps == 50
        assert gym.spec("fowm/RealXarm7Pick-v0").max_episode_steps == 50
    finally:
        env.close()
    env = make(server, "fowm/XarmPush-v0", max_episode_steps=7)
    try:
        env.reset(seed=0)
        steps, truncated = 0, False
        while not truncated:
            _, _, _, truncated, _ = env.step(env.action_space.sample())
            steps += 1
        assert steps == 7
    finally:
        env.close()


def test_fowm_make_gives_the_spec_gymnasium_make_would(server):
    import warnings

    from gymnasium.utils.env_checker import check_env
    env = fowm.make("xarm/push", connect=server.endpoint, namespace=server.namespace, obs="state")
    try:
        assert env.spec.id == "fowm/XarmPush-v0" and env.spec.max_episode_steps == 50
        assert env.spec.kwargs["obs"] == "state" and env.spec.kwargs["connect"] == server.endpoint
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
        assert not [w for w in caught if "spec" in str(w.message)], [str(w.message) for w in caught]
    finally:
        env.close()
    again = gym.make(env.spec)
    try:
        assert again.unwrapped.task == "xarm/push" and again.spec.id == "fowm/XarmPush-v0"
    finally:
        again.close()


def test_gym_make_vec_builds_fowm_vector_envs(server):
    envs = gym.make_vec("fowm/XarmReach-v0", num_envs=3, connect=server.endpoint, namespace=server.namespace)
    try:
        obs, _ = envs.reset(seed=0)
        assert obs.shape == (3, 14) and obs.flags.writeable
        obs, *_ = envs.step(envs.action_space.sample())
        assert obs.shape == (3, 14)
    finally:
        envs.close()
    with pytest.raises(ValueError, match="below"):
        fowm.make_vec("xarm/reach", 2, connect=server.endpoint, namespace=server.namespace, max_episode_steps=10)


def test_reset_options_are_refused_by_name_not_ignored(server):
    env = fowm.make("xarm/reach", connect=server.endpoint, namespace=server.namespace)
    try:
        env.reset(seed=0, options={})
        with pytest.raises(ValueError, match="start_position"):
            env.reset(options={"start_position": 3})
    finally:
        env.close()
    envs = fowm.make_vec("xarm/reach", 2, connect=server.endpoint, namespace=server.namespace)
    try:
        with pytest.raises(ValueError, match="no reset options"):
            envs.reset(options={"mode": 1})
    finally:
        envs.close()


@pytest.mark.parametrize("obs_mode", ["state", "all"])
def test_observations_are_writable_arrays(server, obs_mode):
    env = fowm.make("xarm/push", obs=obs_mode, image_size=32, connect=server.endpoint, namespace=server.namespace)
    try:
        obs, _ = env.reset(seed=0)
        arrays = obs.values() if isinstance(obs, dict) else [obs]
        for array in arrays:
            assert array.flags.writeable
            array[...] = 0  # a wrapper normalising in place
        obs, *_ = env.step(env.action_space.sample())
        assert all(a.flags.writeable for a in (obs.values() if isinstance(obs, dict) else [obs]))
    finally:
        env.close()


def test_the_package_ships_type_information():
    assert importlib.resources.files("fowm").joinpath("py.typed").is_file()
    assert gym.Env in fowm.FowmEnv.__mro__
    assert getattr(fowm.FowmEnv, "__orig_bases__", None), "FowmEnv subclasses gym.Env[ObsType, ActType]"


def test_render_mode_lists_and_gymnasium_wrappers_work_on_fowm_envs(server):
    from gymnasium.wrappers import FrameStackObservation, NormalizeObservation

    env = make(server, "fowm/XarmReach-v0", render_mode="rgb_array_list", render_size=32)
    try:
        env.reset(seed=0)
        for _ in range(3):
            env.step(env.action_space.sample())
        frames = env.render()
        assert len(frames) == 4 and frames[0].shape == (32, 32, 3)
    finally:
        env.close()
    env = FrameStackObservation(make(server, "fowm/XarmReach-v0"), 3)
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (3, 14)
        obs, *_ = env.step(env.action_space.sample())
        assert obs.shape == (3, 14) and not np.array_equal(obs[1], obs[2])
    finally:
        env.close()
    env = NormalizeObservation(make(server, "fowm/XarmPush-v0", obs="rgb", image_size=16))
    try:
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and obs.shape == (3, 16, 16)
    finally:
        env.close()


def test_vector_reset_mask_resets_only_the_masked_sub_envs(server):
    envs = fowm.make_vec("xarm/reach", 3, connect=server.endpoint, namespace=server.namespace)
    try:
        first, _ = envs.reset(seed=0)
        moved, *_ = envs.step(np.ones((3, 3), np.float32))
        obs, info = envs.reset(seed=10, options={"reset_mask": np.array([False, True, False])})
        np.testing.assert_array_equal(obs[[0, 2]], moved[[0, 2]])
        assert not np.array_equal(obs[1], moved[1])
        assert list(info["_is_success"]) == [False, True, False]
        with pytest.raises(ValueError, match="reset_mask must be a bool array"):
            envs.reset(options={"reset_mask": [1, 0, 1]})
    finally:
        envs.close()


def test_same_step_autoreset_returns_the_reset_observation_and_the_final_one_in_info(server):
    from gymnasium.vector import AutoresetMode

    envs = fowm.make_vec("xarm/reach", 2, connect=server.endpoint, namespace=server.namespace,
                         autoreset_mode="same_step", action_repeat=25)
    try:
        assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        envs.reset(seed=0)
        obs, _, terminated, truncated, info = envs.step(np.zeros((2, 3), np.float32))
        assert not truncated.any()
        obs, _, terminated, truncated, info = envs.step(np.zeros((2, 3), np.float32))
        assert truncated.all(), "two steps of 25 end the 50-step episodes"
        assert info["_final_obs"].all() and info["final_obs"][0].shape == (14,)
        assert not np.array_equal(info["final_obs"][0], obs[0]), "obs is the reset's, not the last"
        obs, reward, terminated, truncated, _ = envs.step(np.zeros((2, 3), np.float32))
        assert not truncated.any() and (reward != 0).all(), "a real step, not a reset step"
    finally:
        envs.close()


def test_async_vector_envs_run_fowm_envs_in_spawned_workers_and_refuse_forked_ones_clearly():
    """zenoh's runtime does not survive a fork: AsyncVectorEnv workers started with 'spawn' work
    (each with its own session and embedded server) and the parent's env carries on; 'fork'
    workers of a process that used zenoh fail at once with a message saying so, not hang."""
    import functools

    parent = fowm.make("xarm/reach")
    try:
        parent.reset(seed=0)
        make_reach = functools.partial(fowm.make, "xarm/reach")
        envs = gym.vector.AsyncVectorEnv([make_reach] * 2, context="spawn")
        try:
            obs, _ = envs.reset(seed=1)
            assert obs.shape == (2, 14)
            obs, reward, *_ = envs.step(envs.action_space.sample())
            assert obs.shape == (2, 14) and reward.shape == (2,)
        finally:
            envs.close()
        # A forked worker's env fails (its error goes to the worker's stderr), it does not hang.
        with pytest.raises(Exception):
            gym.vector.AsyncVectorEnv([make_reach], context="fork", daemon=True)
        read, write = os.pipe()
        child = os.fork()
        if child == 0:  # the forked child: what does it get for an env?
            try:
                fowm.make("xarm/reach")
                message = "made an env"
            except Exception as e:
                message = f"{type(e).__name__}: {e}"
            os.write(write, message.encode())
            os._exit(0)
        os.close(write)
        os.waitpid(child, 0)
        message = os.read(read, 4096).decode()
        assert "Unavailable" in message and "'spawn'" in message, message
        obs, *_ = parent.step(parent.action_space.sample())
        assert obs.shape == (14,)
        assert fowm.servers.embedded.embedded_server().running
    finally:
        parent.close()
