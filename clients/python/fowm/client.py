"""`Client`: a zenoh session in a namespace that finds fowm servers and sends them requests."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import zenoh

from . import errors
from .protocol import DEFAULT_NAMESPACE, Keys, decode, encode

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TIMEOUT = 10.0


class Client:
    """A client-mode zenoh session connected to `connect`, in `namespace`.

    It declares a liveliness token `{namespace}/client/{id}` while open, and the envs it makes name
    it as their owner, so servers close them if this process goes away without closing them.
    `zenoh_config` is a native zenoh config file (JSON5) to start from, e.g. with credentials.
    """

    def __init__(self, connect: str = DEFAULT_ENDPOINT, namespace: str = DEFAULT_NAMESPACE, timeout: float = DEFAULT_TIMEOUT,
                 zenoh_config: str | None = None):
        if "/" not in connect:
            raise ValueError(f"endpoint {connect!r} must be PROTOCOL/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
        if not timeout > 0:
            raise ValueError(f"timeout must be positive, got {timeout!r}")
        self.keys = Keys(namespace)
        self.endpoint = connect
        self.timeout = float(timeout)
        try:
            config = zenoh.Config.from_file(str(zenoh_config)) if zenoh_config else zenoh.Config()
        except Exception as e:
            raise ValueError(f"cannot use zenoh config file {zenoh_config}: {e}") from e
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([connect]))
        config.insert_json5("scouting/multicast/enabled", "false")
        try:
            self.session = zenoh.open(config)
        except Exception as e:  # zenoh raises its own ZError
            raise errors.Unavailable(f"cannot connect to {connect}: {e}") from e
        self.id = str(self.session.zid())
        self._token = self.session.liveliness().declare_token(self.keys.client(self.id))

    def close(self) -> None:
        self._token.undeclare()
        self.session.close()

    def servers(self) -> list[str]:
        """Names of the servers alive in the namespace, sorted."""
        names = set()
        for reply in self.session.liveliness().get(self.keys.alive_any(), timeout=self.timeout):
            if reply.ok is not None:
                name = self.keys.server_of_alive_key(str(reply.ok.key_expr))
                if name:
                    names.add(name)
        return sorted(names)

    def any_server(self) -> str:
        """The first server by name, waiting up to the timeout for one to appear."""
        deadline = time.monotonic() + self.timeout
        while True:
            found = self.servers()
            if found:
                return found[0]
            if time.monotonic() >= deadline:
                raise errors.Unavailable(
                    f"no fowm server in namespace {self.keys.namespace!r} answered at {self.endpoint} within {self.timeout:g} s"
                )
            time.sleep(0.05)

    def info(self, server: str) -> dict:
        """The server's name, protocol version and tasks."""
        return self.request(self.keys.server_op(server, "info"), {})

    def status(self, server: str) -> dict:
        """The server's uptime, counters and instances."""
        return self.request(self.keys.server_op(server, "status"), {})

    def list(self) -> list[tuple[dict, dict | Exception]]:
        """Every server alive in the namespace: its info, and its status (or the error getting it)."""
        found = []
        for server in self.servers():
            try:
                status = self.status(server)
            except errors.FowmError as e:
                status = e
            found.append((self.info(server), status))
        return found

    def batch(self, server: str, items: list[dict]) -> list[dict | errors.ServerError]:
        """Resets (`{"env_id", "op": "reset", "seed"}`) and steps (`{"env_id", "op": "step",
        "action": ARRAY}`) of distinct instances in one round trip: each item's reply, or its error."""
        results = self.request(self.keys.server_op(server, "batch"), {"items": items})["results"]
        if len(results) != len(items):
            raise errors.InternalError(f"the batch reply holds {len(results)} results for {len(items)} items")
        return [r["ok"] if "ok" in r else errors.error_from_reply(r.get("error")) for r in results]

    def request(self, key: str, body: dict) -> Any:
        """Sends one request and returns the decoded reply; error replies raise ServerError subclasses."""
        started = time.monotonic()
        replies = self.session.get(key, payload=encode(body), timeout=self.timeout)
        try:
            reply = replies.recv()
        except Exception:
            reply = None
        if reply is None:
            if time.monotonic() - started >= self.timeout * 0.99:
                raise errors.Timeout(f"no reply from {key} within {self.timeout:g} s")
            raise errors.Unavailable(f"no server answers {key}")
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes())
        raise errors.error_from_reply(decode(reply.err.payload.to_bytes()))

    def send(self, key: str, body: dict) -> None:
        """Sends a request without waiting for its reply."""
        self.session.get(key, payload=encode(body), timeout=self.timeout)


_shared: dict[tuple[str, str, float, str | None], Client] = {}
_shared_lock = threading.Lock()


def shared_client(connect: str, namespace: str, timeout: float, zenoh_config: str | None = None) -> Client:
    """One client per (endpoint, namespace, timeout, zenoh config) per process, so many envs share
    one session."""
    key = (connect, namespace, float(timeout), None if zenoh_config is None else str(zenoh_config))
    with _shared_lock:
        client = _shared.get(key)
        if client is None:
            client = _shared[key] = Client(connect, namespace, timeout, zenoh_config)
        return client
