"""LocalServer and the helpers that start listeners on free ports."""

from __future__ import annotations

import socket
import time

import pytest

import fowm
from fowm.servers import local_server


def held_endpoint(held: socket.socket) -> str:
    return f"tcp/127.0.0.1:{held.getsockname()[1]}"


def test_a_port_taken_after_it_was_chosen_is_replaced_by_another(monkeypatch):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = held_endpoint(held)
        chosen = iter([taken])
        free = local_server.free_loopback_endpoint
        monkeypatch.setattr(local_server, "free_loopback_endpoint", lambda: next(chosen, None) or free())
        with fowm.LocalServer() as server:
            assert server.running and server.endpoint != taken
            client = fowm.Client(server.endpoint, server.namespace)
            try:
                assert client.info(server.name)["server"] == server.name
            finally:
                client.close()


def test_a_server_that_cannot_listen_fails_at_once_with_its_reason():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        started = time.monotonic()
        with pytest.raises(RuntimeError, match="exited .* before it was ready(.|\n)*Address already in use"):
            fowm.LocalServer(endpoint=held_endpoint(held))
        assert time.monotonic() - started < 20, "it does not wait out the ready timeout"


def test_on_a_free_port_raises_other_errors_as_they_are():
    with pytest.raises(ValueError, match="bad task"):
        local_server.on_a_free_port(lambda endpoint: (_ for _ in ()).throw(ValueError("bad task")))
