"""`fowm.make_vec`: a gymnasium VectorEnv on one server, one round trip per step, with gymnasium 1.x
next-step autoreset; the gymnasium registrations; rendering; the embedded default server."""

from __future__ import annotations

import gc
import os
import socket
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest

import fowm


def connect(server):
    return {"connect": server.endpoint, "namespace": server.namespace}


def status(server):
    client = fowm.Client(server.endpoint, server.namespace)
    try:
        return client.status(server.name)
    finally:
        client.close()


def test_spaces_are_batched_and_resets_match_single_envs(server):
    with fowm.make_vec("xarm/push", 3, obs="all", image_size=16, **connect(server)) as envs:
        assert isinstance(envs, gym.vector.VectorEnv) and envs.num_envs == 3
        assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
        assert envs.observation_space["rgb"].shape == (3, 3, 16, 16)
        assert envs.observation_space["state"].shape == (3, 4)
        assert envs.action_space.shape == (3, 3) and envs.single_action_space.shape == (3,)
        obs, infos = envs.reset(seed=10)
        assert obs["rgb"].dtype == np.uint8 and obs["state"].dtype == np.float32
        assert obs in envs.observation_space
        assert infos["is_success"].tolist() == [False] * 3 and infos["_is_success"].all()
        again, _ = envs.reset(seed=10)
        np.testing.assert_array_equal(obs["state"], again["state"])
        for i in range(3):
            with fowm.make("xarm/push", obs="all", image_size=16, **connect(server)) as single:
                first, _ = single.reset(seed=10 + i)
                np.testing.assert_array_equal(first["rgb"], obs["rgb"][i])


def test_one_round_trip_per_step_and_next_step_autoreset(server):
    with fowm.make_vec("xarm/reach", 2, **connect(server)) as envs:
        singles = [fowm.make("xarm/reach", **connect(server)) for _ in range(2)]
        obs, _ = envs.reset(seed=3)
        for i, single in enumerate(singles):
            np.testing.assert_array_equal(single.reset(seed=3 + i)[0], obs[i])
        rng = np.random.default_rng(0)
        before = status(server)["requests"]
        for t in range(50):
            actions = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
            obs, rewards, terminated, truncated, infos = envs.step(actions)
            for i, single in enumerate(singles):
                s_obs, s_reward, s_term, s_trunc, _ = single.step(actions[i])
                np.testing.assert_array_equal(s_obs, obs[i])
                assert (s_reward, s_term, s_trunc) == (rewards[i], terminated[i], truncated[i])
        assert truncated.all(), "reach episodes are 50 steps"
        # 50 vector steps were 50 queries (the singles sent 100 more, and status counts itself once).
        assert status(server)["requests"] - before == 50 + 100 + 1
        # The next step resets both sub-envs, ignoring the actions.
        obs, rewards, terminated, truncated, infos = envs.step(np.ones((2, 3), np.float32))
        assert rewards.tolist() == [0.0, 0.0] and not terminated.any() and not truncated.any()
        for i, single in enumerate(singles):
            np.testing.assert_array_equal(single.reset()[0], obs[i])
        obs, rewards, *_ = envs.step(np.zeros((2, 3), np.float32))
        assert (rewards != 0).all(), "stepping again after the autoreset"
        for single in singles:
            single.close()


def test_registered_ids_make_envs_and_vector_envs(server):
    ids = [fowm.gym_id(task) for task in fowm.TASKS]
    assert "fowm/XarmPush-v0" in ids and "fowm/XarmPushSphereBright-v0" in ids and "fowm/XarmPegInBox-v0" in ids
    assert all(i in gym.registry for i in ids)
    env = gym.make("fowm/XarmPushSphereBright-v0", obs="rgb", image_size=24, **connect(server))
    assert env.unwrapped.task == "xarm/push-sphere-bright"
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 24, 24)
    env.close()
    envs = gym.make_vec("fowm/XarmLift-v0", num_envs=2, vectorization_mode="vector_entry_point", **connect(server))
    assert envs.action_space.shape == (2, 4)
    envs.reset(seed=1)
    envs.close()


def test_render_returns_frames_of_the_requested_size(server):
    with fowm.make("xarm/lift", render_mode="rgb_array", render_size=64, **connect(server)) as env:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        assert env.metadata["render_fps"] == pytest.approx(12.5)
    with fowm.make("xarm/lift", **connect(server)) as env:
        env.reset(seed=0)
        assert env.render() is None, "no render_mode: gymnasium's convention is a warning and None"
    with pytest.raises(ValueError, match="render_mode"):
        fowm.make("xarm/lift", render_mode="human", **connect(server))
    with fowm.make_vec("xarm/lift", 2, render_mode="rgb_array", render_size=32, **connect(server)) as envs:
        envs.reset(seed=0)
        frames = envs.render()
        assert len(frames) == 2 and frames[0].shape == (32, 32, 3)


def test_errors_are_per_sub_env_and_instances_are_released():
    with fowm.LocalServer(args=["--max-envs", "3"]) as server:
        with pytest.raises(fowm.TooManyEnvs, match="limit of 3"):
            fowm.make_vec("xarm/reach", 4, **connect(server))
        assert status(server)["hosted"] == 0, "the envs made before the error are closed again"
        envs = fowm.make_vec("xarm/reach", 2, **connect(server))
        with pytest.raises(fowm.EpisodeOver, match="sub-env 0"):
            envs.step(np.zeros((2, 3), np.float32))
        envs.reset(seed=0)
        with pytest.raises(fowm.InvalidAction):
            envs.step(np.full((2, 3), np.nan, np.float32))
        ids = envs.env_ids
        assert status(server)["hosted"] == 2
        del envs
        gc.collect()
        deadline = time.monotonic() + 5
        while status(server)["hosted"]:
            assert time.monotonic() < deadline, "a collected vector env releases its instances"
            time.sleep(0.05)
        assert len(ids) == 2 and all(len(i) == 32 for i in ids)


def test_a_server_killed_mid_episode_raises_within_the_timeout(fresh_server):
    envs = fowm.make_vec("xarm/reach", 4, timeout=2.0, **connect(fresh_server))
    envs.reset(seed=0)
    fresh_server.stop(kill=True)
    started = time.monotonic()
    with pytest.raises((fowm.Timeout, fowm.Unavailable)):
        envs.step(np.zeros((4, 3), np.float32))
    assert time.monotonic() - started < 4


def test_the_client_lists_servers_with_their_status(server):
    client = fowm.Client(server.endpoint, server.namespace)
    with fowm.make("xarm/reach", **connect(server)) as env:
        listed, silent = client.list()
        (info, stat), = listed
        assert silent == []
        assert info["server"] == server.name and "xarm/reach" in info["tasks"]
        assert stat["server"] == server.name and stat["hosted"] >= 1
        assert stat["envs"] == [], "another client's envs are not shown"
        mine = env._client.status(server.name)["envs"]
        assert any(e["env_id"] == env.env_id and e["task"] == "xarm/reach" for e in mine)
    client.close()


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


EMBEDDED_SCRIPT = textwrap.dedent("""
    import fowm, fowm.servers.embedded, numpy as np
    env = fowm.make("xarm/reach")
    env.reset(seed=0)
    env.step(np.zeros(3, np.float32))
    again = fowm.make("xarm/reach")
    server = fowm.servers.embedded.embedded_server()
    print("EMBEDDED", server.proc.pid if server else "none", server.socket_dir if server else "none", flush=True)
""")


def test_the_embedded_default_starts_a_server_and_stops_it_at_exit():
    out = subprocess.run([sys.executable, "-c", EMBEDDED_SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    pid, socket_dir = out.stdout.split("EMBEDDED")[1].split()[:2]
    pid = int(pid)
    assert not os.path.exists(socket_dir), "the socket directory is deleted at exit"
    with pytest.raises(ProcessLookupError):
        for _ in range(50):
            os.kill(pid, 0)
            time.sleep(0.1)


@pytest.mark.skipif(not _port_free(7447), reason="a server already listens on the default endpoint")
def test_the_embedded_default_ignores_a_server_on_the_default_endpoint():
    # Any local user could squat the well-known endpoint: the embedded default never uses it.
    with fowm.LocalServer(endpoint=fowm.DEFAULT_ENDPOINT, namespace="fowm") as squatter:
        out = subprocess.run([sys.executable, "-c", EMBEDDED_SCRIPT], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert "EMBEDDED none" not in out.stdout
        stat = status(squatter)
        assert stat["steps"] == 0 and stat["hosted"] == 0
