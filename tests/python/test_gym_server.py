"""`fowm.serve` hosts Python gymnasium envs under the wire protocol: fowm's own clients (Python and
the Rust agent) drive them as they drive fowm-server, and the server keeps the protocol's checks."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
import uuid

import gymnasium as gym
import numpy as np
import pytest

import zenoh

import fowm
from fowm.client import Client, _account_of
from fowm.protocol import Keys
from fowm.servers.local_server import find_binary, free_loopback_endpoint, on_a_free_port, spawn_ready
from fowm.protocol import array_to_wire


class Painter(gym.Env):
    """A small continuous-control env with a camera: a dot moved by the action, drawn by render()."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = "rgb_array", fail_at: int | None = None):
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Dict({
            "position": gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
            "velocity": gym.spaces.Box(-np.inf, np.inf, (2,), np.float64),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.fail_at = fail_at
        self.position = np.zeros(2)
        self.t = 0

    def _obs(self):
        return {"position": self.position.astype(np.float32), "velocity": np.full(2, self.t, np.float64)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-0.5, 0.5, 2)
        self.t = 0
        return self._obs(), {"note": "fresh", "nested": {"dropped": True}}

    def step(self, action):
        self.t += 1
        if self.fail_at is not None and self.t >= self.fail_at:
            raise RuntimeError("the painter's brush broke")
        self.position = np.clip(self.position + 0.1 * action, -1, 1)
        distance = float(np.linalg.norm(self.position))
        return self._obs(), -distance, distance < 0.05, False, {"is_success": distance < 0.05, "distance": np.float32(distance)}

    def render(self):
        frame = np.zeros((48, 64, 3), np.uint8)
        row, col = ((self.position + 1) / 2 * [47, 63]).astype(int)
        frame[row, 8 + col // 2 % 48] = 255
        frame[..., 1] = self.t % 256
        return frame


def limited(env: gym.Env, steps: int) -> gym.Env:
    return gym.wrappers.TimeLimit(env, max_episode_steps=steps)


@pytest.fixture(scope="module")
def hosted():
    namespace = f"gs-{uuid.uuid4().hex[:8]}"
    tasks = {
        "gym/Pendulum-v1": lambda: gym.make("Pendulum-v1"),
        "painter": lambda: limited(Painter(), 30),
        "painter-blind": lambda: limited(Painter(render_mode=None), 30),
        "painter-fails": lambda: limited(Painter(fail_at=3), 30),
    }
    endpoint, server = on_a_free_port(
        lambda endpoint: fowm.serve(tasks, name="gym-host", listen=endpoint, namespace=namespace, reap_grace=1.0))
    with server:
        yield server, endpoint, namespace


def test_a_served_env_steps_exactly_as_the_gymnasium_env_itself(hosted):
    server, endpoint, namespace = hosted
    env = fowm.make("gym/Pendulum-v1", connect=endpoint, namespace=namespace)
    local = gym.make("Pendulum-v1")
    assert env.observation_space == local.observation_space
    assert env.action_space == local.action_space
    obs, _ = env.reset(seed=11)
    expected, _ = local.reset(seed=11)
    np.testing.assert_array_equal(obs, expected)
    rng = np.random.default_rng(0)
    steps = 0
    while True:
        action = rng.uniform(-3, 3, 1).astype(np.float32)  # beyond the bounds: clipped, as the protocol says
        obs, reward, terminated, truncated, info = env.step(action)
        expected, expected_reward, _, expected_truncated, _ = local.step(np.clip(action, -2, 2))
        np.testing.assert_array_equal(obs, expected)
        assert reward == pytest.approx(expected_reward, rel=1e-12)
        assert info["is_success"] is False
        steps += 1
        if terminated or truncated:
            break
    assert steps == 200 and truncated and expected_truncated
    with pytest.raises(fowm.EpisodeOver):
        env.step(np.zeros(1, np.float32))
    env.close()


def test_action_repeat_frame_stack_and_dict_observations(hosted):
    server, endpoint, namespace = hosted
    env = fowm.make("painter", connect=endpoint, namespace=namespace, action_repeat=3, frame_stack=2)
    space = env.observation_space
    assert isinstance(space, gym.spaces.Dict) and set(space.spaces) == {"position", "velocity"}
    assert space["position"].shape == (4,) and space["velocity"].dtype == np.float32
    obs, info = env.reset(seed=5)
    assert info == {"note": "fresh"}  # values that are not a bool, number or string are dropped
    np.testing.assert_array_equal(obs["velocity"], [0, 0, 0, 0])
    local = Painter()
    local.reset(seed=5)
    total = sum(local.step(np.full(2, 0.5, np.float32))[1] for _ in range(3))
    obs, reward, terminated, truncated, info = env.step(np.full(2, 0.5, np.float32))
    assert reward == pytest.approx(total)
    np.testing.assert_array_equal(obs["velocity"], [0, 0, 3, 3])  # the stack: the reset frame, then this one
    assert info["distance"] == pytest.approx(float(np.linalg.norm(local.position)), rel=1e-6)
    for _ in range(20):
        if terminated or truncated:
            break
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    assert truncated and not terminated  # 30 env steps at repeat 3: 10 agent steps
    env.close()


def test_camera_observations_and_render(hosted):
    server, endpoint, namespace = hosted
    env = fowm.make("painter", connect=endpoint, namespace=namespace, obs="all", image_size=32, render_mode="rgb_array",
                    render_size=40)
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (3, 32, 32) and obs["rgb"].dtype == np.uint8
    assert set(obs) == {"position", "velocity", "rgb"}
    obs, *_ = env.step(np.zeros(2, np.float32))
    assert obs["rgb"][1].min() == 1  # the green channel counts the steps
    assert env.render().shape == (40, 40, 3)
    env.close()
    rgb = fowm.make("painter", connect=endpoint, namespace=namespace, obs="rgb", image_size=16)
    assert rgb.observation_space.shape == (3, 16, 16)
    assert rgb.reset(seed=0)[0].shape == (3, 16, 16)
    rgb.close()
    with pytest.raises(fowm.BadRequest, match="render_mode='rgb_array'"):
        fowm.make("painter-blind", connect=endpoint, namespace=namespace, obs="rgb")


def test_vector_envs_step_in_one_batch(hosted):
    server, endpoint, namespace = hosted
    envs = fowm.make_vec("gym/Pendulum-v1", 3, connect=endpoint, namespace=namespace)
    obs, _ = envs.reset(seed=[1, 2, 3])
    for i, seed in enumerate([1, 2, 3]):
        np.testing.assert_array_equal(obs[i], gym.make("Pendulum-v1").reset(seed=seed)[0])
    obs, reward, terminated, truncated, _ = envs.step(np.zeros((3, 1), np.float32))
    assert obs.shape == (3, 3) and reward.shape == (3,) and not terminated.any()
    envs.close()
    # Same-step autoreset: the server resets ended envs within their step item.
    envs = fowm.make_vec("painter", 2, connect=endpoint, namespace=namespace, autoreset_mode="same_step",
                         action_repeat=15)
    envs.reset(seed=0)
    envs.step(np.zeros((2, 2), np.float32))
    obs, _, _, truncated, info = envs.step(np.zeros((2, 2), np.float32))
    assert truncated.all() and info["_final_obs"].all()
    np.testing.assert_array_equal(info["final_obs"][0]["velocity"], [30, 30])
    np.testing.assert_array_equal(obs["velocity"][0], [0, 0])  # the reset's observation
    envs.close()


def test_bad_requests_are_refused_by_name_and_the_server_keeps_serving(hosted):
    server, endpoint, namespace = hosted
    with pytest.raises(fowm.UnknownTask, match="painter"):
        fowm.make("no/such-task", connect=endpoint, namespace=namespace)
    env = fowm.make("painter", connect=endpoint, namespace=namespace)
    client, step_key = env.unwrapped._client, env.unwrapped._keys["step"]
    with pytest.raises(fowm.EpisodeOver):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    with pytest.raises(fowm.InvalidAction, match="vector of 2"):
        client.request(step_key, {"action": array_to_wire(np.zeros(3, np.float32))})
    with pytest.raises(fowm.InvalidAction, match="NaN"):
        client.request(step_key, {"action": array_to_wire(np.array([np.nan, 0], np.float32))})
    with pytest.raises(fowm.BadRequest, match="unknown field 'speed'"):
        client.request(step_key, {"action": array_to_wire(np.zeros(2, np.float32)), "speed": 1})
    with pytest.raises(fowm.BadRequest, match="bytes"):
        client.request(step_key, {"action": {"dtype": "float32", "shape": [2], "data": b"\x00" * 5}})
    with pytest.raises(fowm.BadRequest, match="image_size = 0"):
        fowm.make("painter", connect=endpoint, namespace=namespace, image_size=0)
    with pytest.raises(fowm.BadRequest, match="no scripted expert"):
        client.request(step_key.replace("/step", "/expert"), {})
    # Another client's key does not reach this env.
    other = Client(endpoint, namespace)
    try:
        with pytest.raises(fowm.UnknownEnv):
            other.request(step_key, {"action": array_to_wire(np.zeros(2, np.float32))})
        assert other.request(other.keys.server_op("gym-host", "status"), {})["envs"] == []
    finally:
        other.close()
    obs, *_ = env.step(np.zeros(2, np.float32))
    assert obs["position"].shape == (2,)
    env.close()


def test_an_env_that_raises_is_crashed_alone(hosted):
    server, endpoint, namespace = hosted
    broken = fowm.make("painter-fails", connect=endpoint, namespace=namespace)
    healthy = fowm.make("painter", connect=endpoint, namespace=namespace)
    broken.reset(seed=0)
    healthy.reset(seed=0)
    broken.step(np.zeros(2, np.float32))
    broken.step(np.zeros(2, np.float32))
    with pytest.raises(fowm.InternalError, match="brush broke"):
        broken.step(np.zeros(2, np.float32))
    with pytest.raises(fowm.InternalError, match="crashed"):
        broken.reset(seed=0)
    healthy.step(np.zeros(2, np.float32))
    broken.close()
    healthy.close()


def test_envs_of_a_client_that_went_away_are_reaped(hosted):
    server, endpoint, namespace = hosted
    client = Client(endpoint, namespace)
    made = client.request(client.keys.server_op("gym-host", "make"), {"task": "painter", "owner": client.id})
    assert made["spec"]["max_episode_steps"] == 30
    before = server._status(None)["reaped"]
    instance = server._instances[made["env_id"]]
    deadline = time.monotonic() + 10
    while instance.status()["owner_seen_s"] is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert 0 <= instance.status()["owner_seen_s"] < 5, "the reaper saw the client's token"
    client.close()
    deadline = time.monotonic() + 10
    while made["env_id"] in server._instances and time.monotonic() < deadline:
        time.sleep(0.2)
    assert made["env_id"] not in server._instances
    assert server._status(None)["reaped"] == before + 1


def test_envs_that_cannot_be_served_are_named_when_serving_starts():
    discrete = lambda: gym.make("CartPole-v1")  # noqa: E731
    with pytest.raises(ValueError, match="only 1-D float Box action spaces"):
        fowm.serve(discrete, listen=free_loopback_endpoint())
    with pytest.raises(ValueError, match="no episode limit"):
        fowm.serve(lambda: Painter(), task="painter", listen=free_loopback_endpoint())


def test_the_command_line_serves_gymnasium_ids(tmp_path):
    namespace = f"gs-{uuid.uuid4().hex[:8]}"
    bad = subprocess.run([sys.executable, "-m", "fowm.servers.gym_server", "NoSuchEnv-v9"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "NoSuchEnv-v9" in bad.stderr
    identity_file = tmp_path / "gym-host.key"
    command = [sys.executable, "-m", "fowm.servers.gym_server", "Pendulum-v1", "--namespace", namespace,
               "--name", "cli-host", "--identity-file", str(identity_file)]
    endpoint, proc = on_a_free_port(
        lambda endpoint: spawn_ready(command, endpoint, ready_line="serving gym/Pendulum-v1 as cli-host"))
    try:
        # The identity is made on first start, private to its owner, and clients may pin it.
        assert identity_file.stat().st_mode & 0o777 == 0o600
        from nacl.signing import SigningKey

        public = bytes(SigningKey(fowm.client.read_signing_key(str(identity_file))).verify_key)
        client = fowm.Client(endpoint, namespace, timeout=10.0)
        client.pin("cli-host", public)
        assert client.info("cli-host")["server"] == "cli-host"
        client.close()
        env = fowm.make("gym/Pendulum-v1", connect=endpoint, namespace=namespace)
        assert env.reset(seed=0)[0].shape == (3,)
        env.close()
    finally:
        proc.terminate()
        try:
            code = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert code == 0


def test_the_agent_trains_on_a_gymnasium_env_served_from_python(hosted, tmp_path):
    server, endpoint, namespace = hosted
    out = tmp_path / "run"
    steps_before = server._status(None)["steps"]
    sets = ["train_steps=300", "seed_steps=100", "eval_freq=150", "eval_episodes=1", "num_samples=64", "num_elites=8",
            "iterations=2", "horizon=3", "mlp_dim=64", "batch_size=32"]
    run = subprocess.run(
        [str(find_binary("fowm-agent")), "train", "--method", "tdmpc", "--task", "gym/Pendulum-v1", "--connect", endpoint,
         "--namespace", namespace, "--server", "gym-host", "--out", str(out), *sum((["--set", s] for s in sets), [])],
        capture_output=True, text=True, timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr[-3000:]
    with open(out / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert rows and all(np.isfinite(float(row[key])) for row in rows for key in row if key.endswith("loss") and row[key])
    with open(out / "eval.csv") as handle:
        evaluations = list(csv.DictReader(handle))
    assert len(evaluations) >= 2 and all(float(row["episode_reward"]) < 0 for row in evaluations)  # Pendulum's costs
    # 300 training steps, 2 or 3 evaluation episodes of 100 (Pendulum's 200 steps at action repeat 2).
    assert server._status(None)["steps"] - steps_before >= 300 + 2 * 100
    assert (out / "checkpoint.safetensors").exists()


def test_a_request_sent_again_with_its_number_gets_the_first_reply_and_runs_once(hosted):
    server, endpoint, namespace = hosted
    env = fowm.make("painter", connect=endpoint, namespace=namespace)
    env.reset(seed=1)
    client, step_key = env.unwrapped._client, env.unwrapped._keys["step"]
    payload = fowm.protocol.encode({"action": array_to_wire(np.full(2, 0.5, np.float32))})
    instance = server._instances[env.unwrapped.env_id]

    def step(number: int) -> dict:
        attachment, signature = client._signer.attachment(step_key, 10.0, payload, number)
        return client._exchange(step_key, step_key, "alive", "gym-host", payload, attachment, 10.0, signature=signature)

    base = client._signer.number()  # signed numbers rise per env
    first = step(base + 1)
    assert instance.steps == 1
    again = step(base + 1)
    assert instance.steps == 1, "the repeat was run"
    assert np.array_equal(again["obs"]["position"], first["obs"]["position"])
    step(base + 2)
    assert instance.steps == 2
    # A request number that is not an unsigned integer is refused by name, and the env serves on.
    import msgpack

    plain = msgpack.unpackb(client._secret.attachment(10.0), raw=False)
    for bad in ("seven", -1, 1.5):
        attachment = msgpack.packb({**plain, "request": bad})
        with pytest.raises(fowm.BadRequest, match="request"):
            client._exchange(step_key, step_key, "alive", "gym-host", payload, attachment, 10.0)
    assert instance.steps == 2
    step(base + 3)
    assert instance.steps == 3
    env.close()


def test_the_client_sends_again_only_what_is_safe_to_send_again(hosted):
    """A session posing as server "flaky" drops the first query of each request (its reply lost on
    the way) and answers the next; it never answers status."""
    import msgpack
    import zenoh

    server, endpoint, namespace = hosted
    # Unsigned: flaky seals nothing, and its repeats are told apart by their attachments.
    client = Client(endpoint, namespace, timeout=5.0, signed=False)
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", f'["{endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    prefix = f"{namespace}/srv/flaky/"
    seen: list[tuple[str, dict]] = []  # each query's op and caller attachment
    got: list[tuple[str, int]] = []  # each query's op and request number

    def answer(query):
        op = str(query.key_expr)[len(prefix):]
        caller = msgpack.unpackb(query.attachment.to_bytes(), raw=False)
        again = (op, caller) in seen
        seen.append((op, caller))
        got.append((op, caller.get("request", 0)))
        if again and op != "status":
            body = {"server": "flaky", "version": "2", "tasks": []} if op == "info" else {"results": []}
            query.reply(query.key_expr, fowm.protocol.encode(body))

    queryable = session.declare_queryable(prefix + "**", answer, complete=True)
    token = session.liveliness().declare_token(f"{namespace}/alive/flaky/{session.zid()}")
    try:
        deadline = time.monotonic() + 5
        while "flaky" not in client.servers() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert client.info("flaky")["server"] == "flaky"
        assert got == [("info", 0), ("info", 0)]
        assert client.batch("flaky", []) == []
        assert client.batch("flaky", []) == []
        numbers = [n for op, n in got if op == "batch"]
        assert len(numbers) == 4 and numbers[0] == numbers[1] != 0 and numbers[2] == numbers[3] != numbers[0]
        with pytest.raises(fowm.Unavailable, match="no server answers"):
            client.request(client.keys.server_op("flaky", "make"), {"task": "painter"})
        assert [op for op, _ in got].count("make") == 1
        started = time.monotonic()
        with pytest.raises(fowm.Unavailable, match="sent 4 times"):
            client.status("flaky")
        assert time.monotonic() - started < 3
        assert [op for op, _ in got].count("status") == 4
        policies = {op: client.repeat_policy(client.keys.server_op("flaky", op)) for op in ("info", "make", "batch")}
        assert policies == {"info": "unchanged", "make": "never", "batch": "numbered"}
        env_key = f"{prefix}env/{'0' * 32}/"
        assert client.repeat_policy(env_key + "step") == "numbered"
        assert client.repeat_policy(env_key + "close") == "never"
        assert client.repeat_policy(f"{namespace}/agent/a/act") == "never"
    finally:
        token.undeclare()
        queryable.undeclare()
        session.close()
        client.close()


def test_silent_connections_neither_lock_clients_out_nor_stay_open(hosted):
    """As the Rust server: zenoh's default of 100 pending handshakes is raised and the accept timeout cut."""
    import socket

    from fowm._wire import ACCEPT_PENDING, ACCEPT_TIMEOUT_MS

    _, endpoint, namespace = hosted
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    attack = [socket.create_connection((host, int(port))) for _ in range(ACCEPT_PENDING - 56)]
    try:
        started = time.monotonic()
        client = Client(endpoint, namespace)
        try:
            assert client.info("gym-host")["server"] == "gym-host", "a client gets through"
        finally:
            client.close()
        for sock in attack[:5]:
            sock.settimeout(4 * ACCEPT_TIMEOUT_MS / 1000)
            assert sock.recv(64) == b"", "the server closed the silent connection"
        assert time.monotonic() - started < 4 * ACCEPT_TIMEOUT_MS / 1000
    finally:
        for sock in attack:
            sock.close()


def test_listening_beyond_loopback_needs_access_control_or_insecure(tmp_path):
    from fowm.servers.gym_server import is_local_endpoint

    assert is_local_endpoint("tcp/127.0.0.1:7447") and is_local_endpoint("tcp/[::1]:1")
    assert not is_local_endpoint("tcp/0.0.0.0:7447") and not is_local_endpoint("tls/robot-pc:7447")
    painter = {"painter": lambda: limited(Painter(), 30)}
    with pytest.raises(ValueError, match="refusing to listen on tcp/0.0.0.0:0 without access control"):
        fowm.serve(painter, listen="tcp/0.0.0.0:0")
    acl = tmp_path / "acl.json5"
    acl.write_text('{ access_control: { enabled: true, default_permission: "allow", rules: [], subjects: [], '
                   'policies: [] } }')
    for kwargs in ({"insecure": True}, {"zenoh_config": str(acl)}):
        with fowm.serve(painter, listen="tcp/0.0.0.0:0", **kwargs) as server:
            assert server.name
    cli = subprocess.run([sys.executable, "-m", "fowm.servers.gym_server", "Pendulum-v1", "--listen", "tcp/0.0.0.0:0"],
                         capture_output=True, text=True, timeout=60)
    assert cli.returncode == 2 and "--insecure" in cli.stderr, cli.stderr


def test_memory_budgets_and_oversized_batches_are_refused_before_any_work(tmp_path):
    """As the Rust server: makes are priced against the server's and each client's memory budget, and a
    batch whose reply would not fit a message is refused whole, before any of its steps runs."""
    painter = {"painter": lambda: limited(Painter(), 30)}
    namespace = f"gs-{uuid.uuid4().hex[:8]}"
    endpoint, server = on_a_free_port(lambda endpoint: fowm.serve(
        painter, name="budget", listen=endpoint, namespace=namespace, client_memory_budget=150 << 20))
    with server:
        client = Client(endpoint, namespace)
        try:
            make = client.keys.server_op("budget", "make")
            big = {"task": "painter", "options": {"obs": "rgb", "image_size": 1024, "frame_stack": 8}}
            ids = [client.request(make, big)["env_id"] for _ in range(3)]  # 8 + 24 + 6 MiB each
            with pytest.raises(fowm.TooLarge, match="this client has .* MiB left of its 150 MiB"):
                client.request(make, big)
            # A batch resetting all three would reply ~72 MiB: refused whole, nothing reset.
            batch = client.keys.server_op("budget", "batch")
            resets = {"items": [{"env_id": i, "op": "reset", "seed": 0} for i in ids]}
            with pytest.raises(fowm.TooLarge, match="split it"):
                client.request(batch, resets)
            status = client.request(client.keys.server_op("budget", "status"), {})
            assert [e["resets"] for e in status["envs"]] == [0, 0, 0], "no item ran"
            assert len(client.request(batch, {"items": resets["items"][:2]})["results"]) == 2
        finally:
            client.close()


def test_malformed_signed_attachments_are_refused_by_name_and_the_server_keeps_serving(hosted):
    import msgpack

    server, endpoint, namespace = hosted
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    make_key = f"{namespace}/srv/gym-host/make"
    body = msgpack.packb({"task": "painter"})
    hosted_before = len(server._instances)
    cases = [
        ("a short signer", {"request": 9, "signer": b"\7" * 31, "signature": b"\7" * 64}, "32 bytes"),
        ("a short signature", {"request": 9, "signer": b"\7" * 32, "signature": b"\7" * 63}, "signature 64"),
        ("a signer without a signature", {"request": 9, "signer": b"\7" * 32}, "either a key, or a signer"),
        ("a key beside a signer", {"key": "ab" * 16, "request": 9, "signer": b"\7" * 32, "signature": b"\7" * 64},
         "either a key, or a signer"),
        ("a signer as text", {"request": 9, "signer": "ab" * 16, "signature": b"\7" * 64}, "either a key, or a signer"),
        ("no request number", {"signer": b"\7" * 32, "signature": b"\7" * 64}, "request number"),
        ("a forged signature", {"request": 9, "signer": b"\7" * 32, "signature": b"\7" * 64}, "does not verify"),
    ]
    try:
        for what, fields, named in cases:
            attachment = msgpack.packb({"timeout_ms": 5000, **fields})
            reply = next(iter(session.get(make_key, payload=body, attachment=attachment, timeout=5.0)))
            assert reply.err is not None, what
            error = msgpack.unpackb(reply.err.payload.to_bytes(), raw=False)
            if "seal" in error:  # an error to a request with a signature is sealed
                error = msgpack.unpackb(error["error"], raw=False)
            assert error["code"] == "bad_request" and named in error["message"], (what, error)
        assert len(server._instances) == hosted_before, "nothing was made"
        client = Client(endpoint, namespace)
        try:
            env_id = client.request(client.keys.server_op("gym-host", "make"), {"task": "painter"})["env_id"]
            client.request(client.keys.env_op("gym-host", env_id, "close"), {})
        finally:
            client.close()
    finally:
        session.close()


def test_the_key_pairs_of_one_account_share_its_quotas():
    """Requests sent as an account (`by/ACCOUNT/`, which the router's access control binds to the session's
    account) count against the account's quotas however many key pairs send them, as on fowm-server; each env
    still answers only to the key pair that made it."""
    painter = {"painter": lambda: limited(Painter(), 30)}
    namespace = f"gs-{uuid.uuid4().hex[:8]}"
    endpoint, server = on_a_free_port(lambda endpoint: fowm.serve(
        painter, name="shares", listen=endpoint, namespace=namespace, max_envs_per_client=2))
    with server:
        clients = [Client(endpoint, namespace) for _ in range(3)]
        try:
            def make(client: Client, account: str | None) -> str:
                client.keys = Keys(namespace, account)
                return client.request(client.keys.server_op("shares", "make"), {"task": "painter"})["env_id"]

            first = make(clients[0], "alice")
            make(clients[1], "alice")
            with pytest.raises(fowm.TooManyEnvs, match="account 'alice' holds its limit of 2 envs"):
                make(clients[2], "alice")
            make(clients[2], "bob")  # another account's share
            make(clients[2], None)  # the key pair's own
            spec = clients[1].keys.env_op("shares", first, "spec")
            with pytest.raises(fowm.UnknownEnv):
                clients[1].request(spec, {})
            assert clients[0].request(clients[0].keys.env_op("shares", first, "spec"), {})["task"] == "painter"
            with pytest.raises(fowm.BadRequest, match="names no account"):
                clients[0].request(f"{namespace}/srv/shares/by/alice", {})
        finally:
            for client in clients:
                client.close()


def test_a_client_authenticating_as_an_account_sends_as_it():
    config = zenoh.Config()
    assert _account_of(config) is None
    config.insert_json5("transport/auth/usrpwd/user", '"alice"')
    assert _account_of(config) == "alice"
    keys = Keys("fowm", "alice")
    assert keys.env_op("lab", "ab" * 16, "step") == f"fowm/srv/lab/by/alice/env/{'ab' * 16}/step"
    assert keys.op_of_key("lab", keys.server_op("lab", "make")) == "make"
    with pytest.raises(ValueError, match="account"):
        Keys("fowm", "a/b")


def test_a_second_server_of_one_name_is_refused_with_the_reason(hosted):
    server, endpoint, namespace = hosted
    painter = {"painter": lambda: limited(Painter(), 30)}
    with pytest.raises(ValueError, match="a server named 'gym-host' already serves"):
        fowm.serve(painter, name="gym-host", connect=endpoint, namespace=namespace)


def test_an_oversized_body_is_refused_without_the_server_holding_it():
    """zenoh refuses a message over the gym server's limit in its transport (as for fowm-server)."""
    def peak_rss_mib(pid: int) -> int:
        with open(f"/proc/{pid}/status") as status:
            line = next(line for line in status if line.startswith("VmHWM:"))
        return int(line.split()[1]) // 1024

    namespace = f"gs-{uuid.uuid4().hex[:8]}"
    command = [sys.executable, "-m", "fowm.servers.gym_server", "Pendulum-v1", "--namespace", namespace,
               "--name", "big-body"]
    endpoint, proc = on_a_free_port(lambda e: spawn_ready(command, e, ready_line="serving gym/Pendulum-v1"))
    try:
        client = Client(endpoint, namespace)
        try:
            assert client.info("big-body")["server"] == "big-body"
            before = peak_rss_mib(proc.pid)
            replies = client.session.get(f"{namespace}/srv/big-body/info", payload=b"\x91" * (128 << 20), timeout=5.0)
            list(replies)
            grown = peak_rss_mib(proc.pid) - before
            assert grown < 64, f"a 128 MiB body grew the server by {grown} MiB"
            assert client.info("big-body")["server"] == "big-body", "still serving"
        finally:
            client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_signed_requests_are_checked_and_their_replies_sealed(hosted):
    """As fowm-server (tests/tests/signed_requests.rs): a signed make and step run, each reply carries the
    server's valid seal, a sniffed step sent again once the client moved on is refused, an altered one does
    not verify, and the env belongs to the public key alone."""
    import msgpack
    import zenoh
    from nacl.signing import SigningKey, VerifyKey

    from fowm import signing

    server, endpoint, namespace = hosted
    key = SigningKey.generate()
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    numbers = iter(range(time.time_ns() // 1000, 1 << 63))

    def signed(key_expr: str, body: dict, number: int | None = None) -> tuple[bytes, bytes, bytes]:
        payload, number = msgpack.packb(body), number or next(numbers)
        signature = key.sign(signing.request_message(key_expr, 10_000, number, payload)).signature
        caller = {"timeout_ms": 10_000, "request": number, "signer": bytes(key.verify_key), "signature": signature}
        return payload, msgpack.packb(caller), signature

    def send(key_expr: str, payload: bytes, attachment: bytes, signature: bytes):
        reply = next(iter(session.get(key_expr, payload=payload, attachment=attachment, timeout=10.0)))
        if reply.ok is not None:
            seal = msgpack.unpackb(reply.ok.attachment.to_bytes())
            body = reply.ok.payload.to_bytes()
            VerifyKey(seal["server"]).verify(signing.reply_message(signature, True, body), seal["signature"])
            assert seal["server"] == bytes(server.identity.verify_key)
            return msgpack.unpackb(body, raw=False)
        sealed = msgpack.unpackb(reply.err.payload.to_bytes())
        VerifyKey(sealed["seal"]["server"]).verify(signing.reply_message(signature, False, sealed["error"]),
                                                  sealed["seal"]["signature"])
        return msgpack.unpackb(sealed["error"], raw=False)

    prefix = f"{namespace}/srv/gym-host"
    try:
        made = send(f"{prefix}/make", *signed(f"{prefix}/make", {"task": "painter"}))
        env_id = made["env_id"]
        step_key = f"{prefix}/env/{env_id}/step"
        send(f"{prefix}/env/{env_id}/reset", *signed(f"{prefix}/env/{env_id}/reset", {"seed": 1}))
        action = {"action": array_to_wire(np.full(2, 0.5, np.float32))}
        sniffed = signed(step_key, action)
        assert "obs" in send(step_key, *sniffed)
        assert "obs" in send(step_key, *signed(step_key, action))
        instance = server._instances[env_id]
        assert instance.steps == 2
        refused = send(step_key, *sniffed)
        assert refused["code"] == "bad_request" and "replayed" in refused["message"], refused
        payload, attachment, signature = signed(step_key, action)
        altered = msgpack.packb({"action": array_to_wire(np.full(2, -0.5, np.float32))})
        refused = send(step_key, altered, attachment, signature)
        assert "does not verify" in refused["message"], refused
        assert instance.steps == 2
        # The env is the public key's: the Python client's secret keys never reach it.
        assert instance.key == "signer:" + bytes(key.verify_key).hex()
        send(f"{prefix}/env/{env_id}/close", *signed(f"{prefix}/env/{env_id}/close", {}))
    finally:
        session.close()
