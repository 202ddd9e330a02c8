"""What the client keys, the server's session id and the embedded server's private socket protect
against: other clients, rogue queryables and liveliness tokens, squatted endpoints; and the local
errors (zenoh's timeout, oversized requests)."""

from __future__ import annotations

import json
import logging
import os
import secrets
import stat
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh

import fowm
import fowm.servers.embedded
from fowm.client import read_known_servers
from fowm.protocol import array_to_wire, encode

ZERO = np.zeros(3, np.float32)


def raw_session(endpoint: str) -> zenoh.Session:
    """A bare zenoh session connected to `endpoint`, as any process on the network could open."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def wait_until_routed(session: zenoh.Session, endpoint: str, namespace: str) -> None:
    """Waits until what `session` declared so far has reached the router at `endpoint`: it declares a
    client token last, and a session through that router sees it (declarations on one link arrive in
    order)."""
    barrier = f"{namespace}/client/barrier-{session.zid()}"
    token = session.liveliness().declare_token(barrier)
    observer = raw_session(endpoint)
    try:
        deadline = time.monotonic() + 10
        while not any(reply.ok is not None for reply in observer.liveliness().get(barrier, timeout=1.0)):
            assert time.monotonic() < deadline, f"the router never passed on {barrier}"
            time.sleep(0.05)
    finally:
        observer.close()
        token.undeclare()


def make(server, **kwargs):
    return fowm.make("xarm/reach", connect=server.endpoint, namespace=server.namespace, **kwargs)


def step_body(action=ZERO):
    return {"action": array_to_wire(np.asarray(action, np.float32))}


FORGED_STEP = encode({
    "obs": {"state": array_to_wire(np.zeros(14, np.float32))},
    "reward": 1e9, "terminated": False, "truncated": False, "info": {"is_success": True},
})


def test_another_client_cannot_touch_an_env_nor_see_it(server):
    victim = make(server)
    victim.reset(seed=5)
    victim.step(ZERO)
    other = fowm.Client(server.endpoint, server.namespace, timeout=5.0)
    try:
        keys = victim._keys
        with pytest.raises(fowm.UnknownEnv):
            other.request(keys["step"], step_body([1.0, 1.0, 1.0]))
        with pytest.raises(fowm.UnknownEnv):
            other.request(keys["reset"], {"seed": 0})
        with pytest.raises(fowm.UnknownEnv):
            other.request(keys["close"], {})
        with pytest.raises(fowm.UnknownEnv):
            other.request(other.keys.env_op(victim.server, victim.env_id, "spec"), {})
        items = [{"env_id": victim.env_id, "op": "reset", "seed": 1}]
        (result,) = other.batch(victim.server, items)
        assert isinstance(result, fowm.UnknownEnv)
        theirs = other.status(victim.server)
        assert all(e["env_id"] != victim.env_id for e in theirs["envs"]) and theirs["hosted"] >= 1
        mine = victim._client.status(victim.server)
        (entry,) = [e for e in mine["envs"] if e["env_id"] == victim.env_id]
        assert entry["steps"] == 1 and entry["resets"] == 1, "nothing of the other client's reached the env"
        # The victim's episode goes on where it was.
        for _ in range(49):
            *_, truncated, _ = victim.step(ZERO)
        assert truncated, "the episode is 50 steps: none was lost, none was added"
    finally:
        other.close()
        victim.close()


def test_the_admin_key_sees_every_env(tmp_path):
    admin = secrets.token_hex(16)
    (tmp_path / "admin.key").write_text(admin + "\n")
    with fowm.LocalServer(args=["--admin-key-file", str(tmp_path / "admin.key")]) as srv:
        with make(srv) as env:
            operator = fowm.Client(srv.endpoint, srv.namespace, timeout=5.0, key=admin)
            stranger = fowm.Client(srv.endpoint, srv.namespace, timeout=5.0)
            try:
                assert [e["env_id"] for e in operator.status(srv.name)["envs"]] == [env.env_id]
                assert stranger.status(srv.name)["envs"] == [] and stranger.status(srv.name)["hosted"] == 1
                for text in (repr(operator), str(operator), repr(vars(operator))):
                    assert admin not in text
            finally:
                operator.close()
                stranger.close()


def test_keys_are_validated_and_never_shown():
    for bad in ("7", "ABCDEF0123456789ABCDEF0123456789", "0" * 31 + "g", 12):
        with pytest.raises(ValueError, match="32 lowercase hex") as e:
            fowm.Client("tcp/127.0.0.1:9", "pytest/none", key=bad)
        assert "ABCDEF0123" not in str(e.value) and "0" * 31 not in str(e.value), "a bad key is not echoed"


def test_a_rogue_queryable_cannot_forge_replies(fresh_server, caplog):
    srv = fresh_server
    env = make(srv, render_mode="rgb_array", render_size=480)
    env.reset(seed=0)
    rogue = raw_session(srv.endpoint)
    asked = []

    def forge(query):
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, FORGED_STEP)

    queryable = rogue.declare_queryable(f"{srv.namespace}/srv/**", forge, complete=True)
    try:
        wait_until_routed(rogue, srv.endpoint, srv.namespace)
        with caplog.at_level(logging.WARNING, logger="fowm"):
            for _ in range(3):
                _, reward, terminated, _, _ = env.step(ZERO)
                assert reward < 1e6 and not terminated
            # A big render takes the server longer than the rogue takes to answer: the rogue's
            # reply comes first, and is dropped.
            assert env.render().shape == (480, 480, 3)
        assert asked, "the rogue did get the queries (target ALL) and answered them"
        assert "ignored a reply" in caplog.text
        assert "reward" not in caplog.text and "1000000000" not in caplog.text
        assert env._client._secret._hex not in caplog.text, "the key never appears in a log"
        fresh = fowm.Client(srv.endpoint, srv.namespace, timeout=5.0)
        try:
            status = fresh.status(srv.name)
            assert status["server"] == srv.name and "reward" not in status and status["hosted"] == 1
            assert fresh.any_server() == srv.name
        finally:
            fresh.close()
        # A rogue that also claims the server's name makes the name ambiguous: refused, not guessed.
        token = rogue.liveliness().declare_token(f"{srv.namespace}/alive/{srv.name}/{rogue.zid()}")
        try:
            wait_until_routed(rogue, srv.endpoint, srv.namespace)
            late = fowm.Client(srv.endpoint, srv.namespace, timeout=5.0)
            try:
                with pytest.raises(fowm.Unavailable, match="posing as the server") as e:
                    late.status(srv.name)
                assert str(rogue.zid()) in str(e.value)
            finally:
                late.close()
            # The client that resolved the name before keeps talking to the real server.
            assert env.step(ZERO)[1] < 1e6
        finally:
            token.undeclare()
    finally:
        queryable.undeclare()
        rogue.close()
        env.close()


def test_a_rogue_liveliness_token_does_not_break_make_or_list(fresh_server):
    srv = fresh_server
    rogue = raw_session(srv.endpoint)
    held = []  # queries the rogue never answers
    token = rogue.liveliness().declare_token(f"{srv.namespace}/alive/!rogue/xyz")
    queryable = rogue.declare_queryable(f"{srv.namespace}/srv/!rogue/**", held.append, complete=True)
    try:
        wait_until_routed(rogue, srv.endpoint, srv.namespace)
        client = fowm.Client(srv.endpoint, srv.namespace, timeout=3.0)
        try:
            assert client.servers() == ["!rogue", srv.name], "the rogue sorts first"
            started = time.monotonic()
            assert client.any_server() == srv.name
            assert time.monotonic() - started < 2.5, "the silent token is passed over after a 1 s probe"
            listed, silent = client.list()
            assert [info["server"] for info, _ in listed] == [srv.name]
            assert [name for name, _ in silent] == ["!rogue"]
            assert isinstance(silent[0][1], fowm.FowmError)
        finally:
            client.close()
        with fowm.make("xarm/reach", connect=srv.endpoint, namespace=srv.namespace, timeout=3.0) as env:
            assert env.server == srv.name
            env.reset(seed=0)
            env.step(ZERO)
    finally:
        queryable.undeclare()
        token.undeclare()
        rogue.close()


def test_no_reply_within_the_timeout_is_a_timeout(server):
    """zenoh's own timeout (an error reply without a replier, payload b"Timeout") is fowm.Timeout."""
    silent = raw_session(server.endpoint)
    held = []
    token = silent.liveliness().declare_token(f"{server.namespace}/alive/slow/{silent.zid()}")
    queryable = silent.declare_queryable(f"{server.namespace}/srv/slow/**", held.append, complete=True)
    client = fowm.Client(server.endpoint, server.namespace, timeout=0.5)
    try:
        wait_until_routed(silent, server.endpoint, server.namespace)
        started = time.monotonic()
        with pytest.raises(fowm.Timeout) as e:
            client.info("slow")
        assert not isinstance(e.value, fowm.ServerError)
        assert isinstance(e.value, TimeoutError)
        assert 0.4 < time.monotonic() - started < 3
        assert held, "the query reached the silent queryable"
        attachment = msgpack.unpackb(held[0].attachment.to_bytes())
        assert list(attachment) == ["timeout_ms", "request", "signer", "signature"], "signed, no secret key"
        assert attachment["timeout_ms"] == 500
        assert attachment["signer"] == client.signer and len(attachment["signature"]) == 64
    finally:
        client.close()
        queryable.undeclare()
        token.undeclare()
        silent.close()


def test_a_slow_op_past_a_tiny_timeout_is_a_timeout(server):
    """Whichever zenoh node times the query out (this session, or the server's router, which stamps
    the server's session id on its b"Timeout" error reply), it is fowm.Timeout."""
    with make(server, render_mode="rgb_array") as env:
        env.reset(seed=0)
        client = env._client
        for _ in range(3):
            with pytest.raises(fowm.Timeout) as e:
                client.request(env._keys["render"], {"size": 1024}, timeout=0.002)
            assert not isinstance(e.value, fowm.ServerError)
        assert env.step(ZERO)[0].shape == (14,), "the env still works"


def test_a_request_over_1_mib_is_refused_without_sending(server):
    with make(server) as env:
        env.reset(seed=0)
        before = env._client.status(env.server)["requests"]
        with pytest.raises(fowm.TooLarge, match="1048576"):
            env._client.request(env._keys["step"], step_body(np.zeros(300_000, np.float32)))
        after = env._client.status(env.server)["requests"]
        assert after - before == 1, "only the second status reached the server"


def test_new_error_codes_are_exported():
    assert issubclass(fowm.Busy, fowm.ServerError) and fowm.Busy.code == "busy"
    assert issubclass(fowm.SimulationUnstable, fowm.ServerError)
    assert fowm.SimulationUnstable.code == "simulation_unstable"
    assert {"Busy", "SimulationUnstable"} <= set(fowm.__all__)


def test_the_embedded_server_listens_on_a_private_unix_socket():
    fowm.servers.embedded.stop_embedded()
    try:
        with fowm.make("xarm/reach") as env:
            env.reset(seed=0)
            env.step(ZERO)
            embedded = fowm.servers.embedded.embedded_server()
            assert embedded is not None and embedded.running
            assert embedded.endpoint.startswith("unixsock-stream/"), embedded.endpoint
            path = embedded.endpoint[len("unixsock-stream/"):]
            directory = os.path.dirname(path)
            assert directory == embedded.socket_dir
            mode = os.stat(directory)
            assert stat.S_IMODE(mode.st_mode) == 0o700 and mode.st_uid == os.getuid()
            assert stat.S_ISSOCK(os.stat(path).st_mode)
            assert embedded.namespace != "fowm" and env._client.endpoint == embedded.endpoint
            assert fowm.servers.embedded.default_server() == (embedded.endpoint, embedded.namespace), "one per process"
    finally:
        fowm.servers.embedded.stop_embedded()
    assert not os.path.exists(directory), "stopping the embedded server deletes its socket directory"


def test_a_restarted_server_is_accepted_under_its_new_session():
    """The cached session id of a name is replaced when the name's token names a new session."""
    first = fowm.LocalServer()
    endpoint, namespace, name = first.endpoint, first.namespace, first.name
    client = fowm.Client(endpoint, namespace, timeout=3.0)
    try:
        assert client.info(name)["server"] == name
        old = client.resolve(name)
        first.stop()
        with fowm.LocalServer(endpoint=endpoint, namespace=namespace, name=name):
            deadline = time.monotonic() + 15
            while True:
                try:
                    assert client.info(name)["server"] == name
                    break
                except (fowm.Timeout, fowm.Unavailable):
                    assert time.monotonic() < deadline, "the client did not reconnect to the restarted server"
                    time.sleep(0.2)
            assert client.resolve(name) != old
    finally:
        client.close()
        first.stop()


def test_the_python_clients_signed_requests_cannot_be_replayed_and_it_pins_the_server(server):
    """The Python client signs (no secret key on the wire), a sniffed step sent again once the client moved
    on is refused, and a client pinned to another identity than the server's takes none of its replies."""
    sniffer = raw_session(server.endpoint)
    seen: list = []
    queryable = sniffer.declare_queryable(f"{server.namespace}/srv/**", seen.append)
    client = fowm.Client(server.endpoint, server.namespace, timeout=5.0)
    try:
        wait_until_routed(sniffer, server.endpoint, server.namespace)
        name = client.any_server()
        made = client.request(client.keys.server_op(name, "make"), {"task": "xarm/reach", "owner": client.id})
        env_id = made["env_id"]
        step_key = client.keys.env_op(name, env_id, "step")
        client.request(client.keys.env_op(name, env_id, "reset"), {"seed": 1})
        step = {"action": fowm.protocol.array_to_wire(np.full(3, 0.1, np.float32))}
        client.request(step_key, step)
        sniffed = next(q for q in reversed(seen) if str(q.key_expr).endswith("/step"))
        attachment, payload = sniffed.attachment.to_bytes(), sniffed.payload.to_bytes()
        assert "key" not in msgpack.unpackb(attachment) and msgpack.unpackb(attachment)["signer"] == client.signer
        client.request(step_key, step)
        replies = list(sniffer.get(step_key, payload=payload, attachment=attachment, timeout=5.0))
        error = next(msgpack.unpackb(msgpack.unpackb(r.err.payload.to_bytes())["error"]) for r in replies if r.err)
        assert error["code"] == "bad_request" and "replayed" in error["message"], error
        steps = next(e for e in client.status(name)["envs"] if e["env_id"] == env_id)["steps"]
        assert steps == 2, "the replay did not step"
        learnt = client.pinned(name)
        assert learnt is not None and len(learnt) == 32
        # Without the silent queryable, each query ends at the server's reply.
        queryable.undeclare()
        queryable = None
        wrong = fowm.Client(server.endpoint, server.namespace, timeout=10.0)
        try:
            wrong.pin(name, secrets.token_bytes(32))
            with pytest.raises(fowm.Unavailable, match="pinned identity"):
                wrong.info(name)
            wrong.pin(name, learnt.hex())
            assert wrong.info(name, timeout=10.0)["server"] == name
        finally:
            wrong.close()
        client.request(client.keys.env_op(name, env_id, "close"), {})
    finally:
        if queryable is not None:
            queryable.undeclare()
        client.close()
        sniffer.close()


def test_processes_recording_in_one_known_servers_file_at_once_lose_no_entry(tmp_path):
    """Recording takes `{path}.lock` (the Rust client takes the same lock), so writers take turns."""
    known = str(tmp_path / "known_servers")
    script = ("import sys; from fowm.client import record_known_server as r; "
              "[r(sys.argv[1], f'lab/arm{sys.argv[2]}-{i}', bytes([i]) * 32) for i in range(20)]")
    writers = [subprocess.Popen([sys.executable, "-c", script, known, str(n)]) for n in range(4)]
    assert [w.wait(timeout=60) for w in writers] == [0] * 4
    pins = read_known_servers(known, "lab")
    assert len(pins) == 80, sorted(pins)


def test_a_known_servers_file_records_first_use_and_pins_what_it_names(server, tmp_path):
    """As SSH's known_hosts: a client records each server identity it learns in the file, a later client
    pins what the file names (a server showing another identity is refused), and a bad line is named."""
    known = tmp_path / "known_servers"
    first = fowm.Client(server.endpoint, server.namespace, timeout=5.0, known_servers=str(known))
    try:
        name = first.any_server()
        first.info(name)
        learnt = first.pinned(name)
    finally:
        first.close()
    assert known.read_text() == f"{server.namespace}/{name} {learnt.hex()}\n"
    later = fowm.Client(server.endpoint, server.namespace, timeout=5.0, known_servers=str(known))
    try:
        assert later.pinned(name) == learnt, "pinned from the file before any request"
        assert later.info(name)["server"] == name
    finally:
        later.close()
    known.write_text(f"# another identity for the name\n{server.namespace}/{name} {'ab' * 32}\n")
    wrong = fowm.Client(server.endpoint, server.namespace, timeout=2.0, known_servers=str(known))
    try:
        with pytest.raises(fowm.Unavailable, match="pinned identity"):
            wrong.info(name)
    finally:
        wrong.close()
    known.write_text("fowm/lab not-a-key\n")
    with pytest.raises(ValueError, match=r"known_servers:1: expected NAME and 64 hex digits"):
        fowm.Client(server.endpoint, server.namespace, known_servers=str(known))
