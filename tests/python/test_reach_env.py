"""The Python gymnasium env against a real fowm-server."""

from __future__ import annotations

import gc
import secrets
import time

import gymnasium as gym
import msgpack
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fowm
from fowm.protocol import array_from_wire, array_to_wire, decode, encode


def make(server, **kwargs):
    return fowm.make("xarm/reach", connect=server.endpoint, namespace=server.namespace, **kwargs)


def test_spaces_and_dtypes(server):
    with make(server) as env:
        assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (14,), np.float32)
        assert env.action_space == gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        obs, info = env.reset(seed=0)
        assert obs.dtype == np.float32 and obs.shape == (14,)
        assert obs in env.observation_space
        assert info == {"is_success": False} or info["is_success"] in (True, False)


def test_passes_gymnasium_check_env(server):
    env = make(server)
    check_env(env, skip_render_check=True)
    env.close()


def test_episode_is_50_steps_with_success_in_info(server):
    env = make(server)
    obs, _ = env.reset(seed=3)
    goal_rel = obs[6:9]
    steps, successes = 0, 0
    while True:
        to_goal = goal_rel - obs[0:3]
        action = np.clip(to_goal * 20.0, -1, 1)
        obs, reward, terminated, truncated, info = env.step(action)
        assert reward <= 0.0 and not terminated
        successes += bool(info["is_success"])
        steps += 1
        if truncated:
            break
    assert steps == 50
    assert successes > 20, "a scripted reach toward the goal succeeds for most of the episode"
    with pytest.raises(fowm.EpisodeOver):
        env.step(np.zeros(3, np.float32))
    env.close()


def test_seeded_resets_are_reproducible(server):
    a, b = make(server), make(server, seed=11)
    obs_a, _ = a.reset(seed=11)
    obs_b, _ = b.reset()  # the make-time seed applies to the first reset
    np.testing.assert_array_equal(obs_a, obs_b)
    for _ in range(5):
        act = np.array([0.3, -0.2, 0.1], np.float32)
        np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])
    a.close()
    b.close()


def test_server_errors_carry_code_and_message(server):
    env = make(server)
    env.reset(seed=0)
    with pytest.raises(fowm.InvalidAction) as e:
        env.step(np.zeros(5, np.float32))
    assert e.value.code == "invalid_action" and "5 elements" in e.value.message
    with pytest.raises(fowm.InvalidAction):
        env.step(np.array([0.0, np.nan, 0.0], np.float32))
    with pytest.raises(fowm.UnknownTask) as e:
        fowm.make("xarm/nope", connect=server.endpoint, namespace=server.namespace)
    assert "xarm/reach" in e.value.message
    client = env._client
    assert len(env.env_id) == 32 and int(env.env_id, 16) >= 0, "env ids are 128-bit handles in hex"
    with pytest.raises(fowm.UnknownEnv):
        client.request(client.keys.env_op(env.server, secrets.token_hex(16), "step"), {})
    with pytest.raises(fowm.BadRequest, match="32 lowercase hex"):
        client.request(client.keys.env_op(env.server, "7", "step"), {})
    with pytest.raises(fowm.BadRequest, match=r"invalid reset request body: seed: a value of the wrong type \(a string\)"):
        client.request(client.keys.env_op(env.server, env.env_id, "reset"), {"seed": "x"})
    with pytest.raises(fowm.BadRequest, match="options.image_size: invalid value: integer `-3`"):
        fowm.make("xarm/reach", connect=server.endpoint, namespace=server.namespace, obs="rgb", image_size=-3)
    with pytest.raises(ValueError):
        env.reset(seed=-1)
    # The env still works after all of that.
    env.step(np.zeros(3, np.float32))
    env.close()
    with pytest.raises(fowm.UnknownEnv):
        client.request(client.keys.env_op(env.server, env.env_id, "step"), {"action": array_to_wire(np.zeros(3, np.float32))})


def test_garbage_collected_env_releases_its_instance(server):
    env = make(server)
    env.reset(seed=0)
    client, key = env._client, env._keys["step"]
    del env
    gc.collect()
    deadline = time.monotonic() + 5
    while True:
        try:
            client.request(key, {"action": array_to_wire(np.zeros(3, np.float32))})
        except fowm.UnknownEnv:
            break
        assert time.monotonic() < deadline, "the collected env's instance was not closed"
        time.sleep(0.05)


def test_dead_server_raises_within_the_timeout(fresh_server):
    env = fowm.make("xarm/reach", connect=fresh_server.endpoint, namespace=fresh_server.namespace, timeout=3.0)
    env.reset(seed=0)
    fresh_server.stop(kill=True)
    started = time.monotonic()
    with pytest.raises((fowm.Timeout, fowm.Unavailable)):
        env.step(np.zeros(3, np.float32))
    assert time.monotonic() - started < 5


def test_no_server_is_unavailable_in_plain_words():
    expected = r"no fowm-server answered at tcp/127.0.0.1:9 \(namespace 'pytest/none'; is one running"
    with pytest.raises(fowm.Unavailable, match=expected) as e:
        fowm.make("xarm/reach", connect="tcp/127.0.0.1:9", namespace="pytest/none", timeout=1.0)
    assert ".rs:" not in str(e.value), "zenoh's source locations are taken out"


def test_zenoh_source_locations_are_taken_out_of_errors():
    from fowm.client import _without_source_locations
    nested = ("[127.0.0.1:7999: Connection refused (os error 111) at /x/src/tcp.rs:105.] at /x/src/tcp.rs:133. "
              "at /y/unicast.rs:287.")
    assert _without_source_locations(nested) == "[127.0.0.1:7999: Connection refused (os error 111)]"
    assert _without_source_locations("look at the server at tcp/host:7447") == "look at the server at tcp/host:7447"


def test_wire_arrays_decode_without_copy():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    wire = decode(encode({"a": array_to_wire(a)}))["a"]
    b = array_from_wire(wire)
    np.testing.assert_array_equal(a, b)
    assert not b.flags.writeable and not b.flags.owndata
    with pytest.raises(TypeError):
        array_to_wire(np.zeros(2, np.int16))
    assert msgpack.unpackb(encode({"k": b"\x00"}))["k"] == b"\x00"


def test_local_server_starts_serves_and_stops_cleanly():
    with fowm.LocalServer() as srv:
        assert srv.running
        client = fowm.Client(srv.endpoint, srv.namespace, timeout=5.0)
        assert client.servers() == [srv.name]
        assert client.any_server() == srv.name
        assert "xarm/reach" in client.info(srv.name)["tasks"]
        client.close()
    assert not srv.running and srv.proc.returncode == 0, "SIGTERM gives a clean exit"


def test_missing_server_binary_is_named(monkeypatch, tmp_path):
    monkeypatch.setenv("FOWM_SERVER_BIN", str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError):
        fowm.LocalServer()
