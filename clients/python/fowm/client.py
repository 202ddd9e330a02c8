"""`Client`: a zenoh session in a namespace that finds fowm servers and sends them requests.

Requests are signed (docs/protocol.md, "Signed requests"): each carries the client's Ed25519 public
key, its timeout, a rising number and the signature of them and the body in the zenoh attachment;
the envs a client makes answer only to its public key, and nothing secret crosses the wire. Servers
seal their replies with their identity key; a client takes a reply only under the seal of the
identity pinned for that server name (given with `pin`, or learnt from the zenoh session the
server's liveliness token `{ns}/alive/{server}/{zid}` names), and drops and logs any other. A client
made with a secret `key` (or `signed=False`) sends `{"key", "timeout_ms"}` instead (and `"request"`
on env ops and batches), trusting replies by their session alone.

A request whose query ends with no reply at all before its timeout (the link to the router dropped:
docs/server.md, "Known limits") is sent again, up to `REPEATS` times, when that is safe: a server
answers an env op or batch repeated with the same number with the first reply, without running it
again, and `info`, `status` and `label` change nothing twice. `make`, `close` and agent requests
are not repeated.
"""

from __future__ import annotations

import builtins
import fcntl
import itertools
import json
import logging
import os
import re
import secrets
import threading
import time
from typing import Any

import msgpack
import nacl.signing
import zenoh

from . import errors, signing
from ._wire import MAX_REQUEST_BYTES
from .protocol import DEFAULT_NAMESPACE, Keys, decode, encode, is_hex, is_hex_id

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TIMEOUT = 10.0
# How long `any_server` waits for each candidate's `info`.
PROBE_TIMEOUT = 1.0
# The payload of the error reply zenoh makes when a query times out.
_ZENOH_TIMEOUT = b"Timeout"
# How many times a request that got no reply at all is sent again, when that is safe.
REPEATS = 3
# The pause before the first repeat (seconds); it doubles for each next one.
_FIRST_REPEAT_PAUSE = 0.05
# Repeat policies (`repeat_policy`).
NUMBERED, UNCHANGED, NEVER = "numbered", "unchanged", "never"

# A file of pinned server identities: one "NAME HEX" per line, NAME `{namespace}/{server}` or
# `{namespace}/agent/{agent}`; clients pin what it names and record there each name they learn.
KNOWN_SERVERS_ENV = "FOWM_KNOWN_SERVERS"

_log = logging.getLogger("fowm")
_ALL = zenoh.QueryTarget.ALL
_NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE
_Sample = zenoh.Sample


class _Secret:
    """A client key (32 lowercase hex digits) that never shows in a repr, str or log line."""

    __slots__ = ("_hex", "_attachments", "_numbered")

    def __init__(self, hex_key: str):
        self._hex = hex_key
        # The attachment of each timeout that requests used (a handful: the client's and probes').
        self._attachments: dict[float, bytes] = {}
        # Per timeout, a numbered attachment's bytes up to its number.
        self._numbered: dict[float, bytes] = {}

    def attachment(self, timeout: float, request: int = 0) -> bytes:
        """The attachment of a request that waits `timeout` seconds: {"key", "timeout_ms"}, and
        "request" when `request` is not 0, in that order (encoded once per timeout)."""
        if request:
            prefix = self._numbered.get(timeout)
            if prefix is None:
                if len(self._numbered) >= 64:
                    self._numbered.clear()
                # The map header for three entries, the two of the plain attachment, the third key.
                prefix = b"\x83" + self.attachment(timeout)[1:] + msgpack.packb("request")
                self._numbered[timeout] = prefix
            return prefix + msgpack.packb(request)
        attachment = self._attachments.get(timeout)
        if attachment is None:
            if len(self._attachments) >= 64:
                self._attachments.clear()
            attachment = msgpack.packb({"key": self._hex, "timeout_ms": max(1, round(timeout * 1000))},
                                       use_bin_type=True)
            self._attachments[timeout] = attachment
        return attachment

    def __repr__(self) -> str:
        return "<secret>"

    __str__ = __repr__


class _Signer:
    """A client's Ed25519 key: signs each request with a new number (never below the clock in µs)."""

    __slots__ = ("_key", "public", "_last", "_lock")

    def __init__(self, seed: bytes | None):
        self._key = nacl.signing.SigningKey(seed) if seed is not None else nacl.signing.SigningKey.generate()
        self.public = bytes(self._key.verify_key)
        self._last = 0
        self._lock = threading.Lock()

    def number(self) -> int:
        with self._lock:
            self._last = max(self._last + 1, time.time_ns() // 1000)
            return self._last

    def attachment(self, key: str, timeout: float, payload: bytes, number: int = 0) -> tuple[bytes, bytes]:
        """The signed attachment of a request to `key` carrying `payload`, and its signature."""
        timeout_ms, number = max(1, round(timeout * 1000)), number or self.number()
        signature = self._key.sign(signing.request_message(key, timeout_ms, number, payload)).signature
        caller = {"timeout_ms": timeout_ms, "request": number, "signer": self.public, "signature": signature}
        return msgpack.packb(caller, use_bin_type=True), signature

    def __repr__(self) -> str:
        return f"<signer {self.public.hex()}>"


class Route:
    """A prepared request target: one key of a server (or agent service) with its parsed service
    name, its zenoh key expression and the attachment of a request that waits `timeout` seconds.

    `Client.route` makes one; `Client.call` sends a body encoded beforehand to it. Envs keep one
    per operation they send often (step, reset), so that a request parses and encodes nothing but
    its body. The attachment holds the client's secret key: a route never shows it (no `__dict__`,
    a repr without it)."""

    __slots__ = ("key", "root", "server", "timeout", "key_expr", "attachment", "repeat")

    def __init__(self, key: str, root: str, server: str, timeout: float, attachment: bytes, repeat: str = NEVER):
        self.key = key
        self.root = root
        self.server = server
        self.timeout = timeout
        self.key_expr = zenoh.KeyExpr(key)
        self.attachment = attachment
        self.repeat = repeat

    def __repr__(self) -> str:
        return f"fowm.client.Route({self.key!r}, timeout={self.timeout:g})"


class Client:
    """A client-mode zenoh session connected to `connect`, in `namespace`.

    It declares a liveliness token `{namespace}/client/{id}` while open, and the envs it makes name
    it as their owner, so servers close them if this process goes away without closing them.
    `zenoh_config` is a native zenoh config file (JSON5) to start from, e.g. with credentials: a
    client that authenticates as a zenoh account (`transport/auth/usrpwd/user`) sends its requests
    as that account (`{ns}/srv/{server}/by/{account}/...`), whose quotas it then shares.

    Each client signs with an Ed25519 key (random, or `signing_key`: a 32-byte seed, e.g. the one in
    an admin or learner key file of `fowm-server keygen`, see `read_signing_key`). The envs it makes
    answer only to its public key: another client gets `UnknownEnv` for them, and `status` lists
    only the caller's own envs (with `hosted`, the count of every client's). With `key` (32
    lowercase hex digits, e.g. a server's secret admin key) or `signed=False` it sends a secret key
    instead; that key never appears in a repr or a log.
    """

    def __init__(self, connect: str = DEFAULT_ENDPOINT, namespace: str = DEFAULT_NAMESPACE, timeout: float = DEFAULT_TIMEOUT,
                 zenoh_config: str | None = None, key: str | None = None, signing_key: bytes | None = None,
                 signed: bool = True, known_servers: str | None = None):
        if "/" not in connect:
            raise ValueError(f"endpoint {connect!r} must be PROTOCOL/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
        if not timeout > 0:
            raise ValueError(f"timeout must be positive, got {timeout!r}")
        if key is not None and not is_hex_id(key):
            raise ValueError("key must be 32 lowercase hex digits (e.g. secrets.token_hex(16))")
        self.keys = Keys(namespace)
        self.endpoint = connect
        self.timeout = float(timeout)
        self._secret = _Secret(key if key is not None else secrets.token_hex(16))
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing_key must be a 32-byte Ed25519 seed")
        if signing_key is not None and (key is not None or not signed):
            raise ValueError("a client either signs (signing_key) or carries a secret key (key, signed=False)")
        self._signer = _Signer(signing_key) if signed and key is None else None
        # The identity pinned for each (root, server): (public key, the session it was learnt from, or
        # None when given with `pin`).
        self._pins: dict[tuple[str, str], tuple[bytes, str | None]] = {}
        # The known-servers file (`known_servers`, else $FOWM_KNOWN_SERVERS): its names are pinned, and
        # each identity learnt on first use is recorded there.
        self._known_servers = known_servers if known_servers is not None else os.environ.get(KNOWN_SERVERS_ENV)
        if self._known_servers:
            for (root, server), public in read_known_servers(self._known_servers, namespace).items():
                self._pins[(root, server)] = (public, None)
        # The last request number given out: from a random start below 2**63, so that two clients
        # sharing a key do not reuse each other's numbers (itertools.count is atomic under the GIL).
        self._numbers = itertools.count(secrets.randbits(63) + 1)
        # The zenoh session id each server name resolved to.
        self._server_zids: dict[tuple[str, str], str] = {}
        self._zids_lock = threading.Lock()
        try:
            config = zenoh.Config.from_file(str(zenoh_config)) if zenoh_config else zenoh.Config()
        except Exception as e:
            raise ValueError(f"cannot use zenoh config file {zenoh_config}: {e}") from e
        self.keys = Keys(namespace, _account_of(config))
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([connect]))
        config.insert_json5("scouting/multicast/enabled", "false")
        global _zenoh_pid
        if _zenoh_pid is not None and _zenoh_pid != os.getpid():
            raise errors.Unavailable(
                "this process was forked from one that already used zenoh, whose runtime does not survive a fork: "
                "start workers with the 'spawn' or 'forkserver' method (e.g. AsyncVectorEnv(..., context='spawn'))"
            )
        _zenoh_pid = os.getpid()
        try:
            self.session = zenoh.open(config)
        except Exception as e:  # zenoh raises its own ZError
            raise errors.Unavailable(
                f"no fowm-server answered at {connect} (namespace {namespace!r}; is one running there? "
                f"`fowm-server --listen {connect}` starts one): {_without_source_locations(str(e))}"
            ) from e
        self.id = str(self.session.zid())
        self._token = self.session.liveliness().declare_token(self.keys.client(self.id))

    def __repr__(self) -> str:
        return (f"fowm.Client(connect={self.endpoint!r}, namespace={self.keys.namespace!r}, timeout={self.timeout:g}, "
                f"id={self.id!r})")

    def close(self) -> None:
        self._token.undeclare()
        self.session.close()

    @property
    def signer(self) -> bytes | None:
        """The public key this client signs with (the owner of the envs it makes), if it signs."""
        return None if self._signer is None else self._signer.public

    def pin(self, server: str, identity: bytes | str, root: str = "alive") -> None:
        """Trusts replies of `server` (`root` "agent-alive": an agent service) only under the seal of
        `identity` (32 bytes, or 64 hex digits as the server's ready line prints it), from whichever
        session they come: a rogue that claims the name is refused."""
        public = bytes.fromhex(identity) if isinstance(identity, str) else bytes(identity)
        if len(public) != 32:
            raise ValueError("an identity is a 32-byte Ed25519 public key")
        self._pins[(root, server)] = (public, None)

    def pinned(self, server: str, root: str = "alive") -> bytes | None:
        """The identity `server` is pinned to: given, or learnt from its session's replies."""
        pin = self._pins.get((root, server))
        return None if pin is None else pin[0]

    # --- finding servers -------------------------------------------------------------------------

    def _server_tokens(self, key_expr: str, timeout: float, root: str = "alive") -> list[tuple[str, str]]:
        """The (name, session id) of every liveliness token under `root` ("alive": servers,
        "agent-alive": agent services) matching `key_expr`, sorted."""
        try:
            replies = self.session.liveliness().get(key_expr, timeout=timeout)
        except Exception as e:
            raise errors.Unavailable(f"liveliness query failed: {e}") from e
        tokens = set()
        for reply in replies:
            if reply.ok is not None:
                parsed = self.keys.server_of_alive_key(str(reply.ok.key_expr), root)
                if parsed:
                    tokens.add(parsed)
        return sorted(tokens)

    def servers(self) -> list[str]:
        """Names of the servers alive in the namespace (their liveliness tokens), sorted."""
        return sorted({name for name, _ in self._server_tokens(self.keys.alive_any(), self.timeout)})

    def resolve(self, server: str, timeout: float | None = None, root: str = "alive") -> str:
        """The zenoh session id that `server`'s liveliness token names, looked up now (and cached):
        `Unavailable` if there is none, or if several sessions claim the name. `root` "agent-alive"
        resolves an agent service instead of a server."""
        timeout = self.timeout if timeout is None else float(timeout)
        pattern = f"{self.keys.namespace}/{root}/{server}/*"
        zids = sorted({zid for name, zid in self._server_tokens(pattern, timeout, root) if name == server})
        if not zids:
            what = "fowm server" if root == "alive" else "fowm agent"
            raise errors.Unavailable(f"no {what} named {server!r} in namespace {self.keys.namespace!r}")
        if len(zids) > 1:
            raise errors.Unavailable(
                f"{len(zids)} sessions claim the server name {server!r} ({', '.join(zids)}): another process is posing "
                "as the server; configure access control (docs/server.md)"
            )
        with self._zids_lock:
            self._server_zids[(root, server)] = zids[0]
        return zids[0]

    def any_server(self) -> str:
        """The first server by name that answers `info` within min(1 s, timeout): tokens that do not
        answer (or whose name several sessions claim) are passed over. Waits up to the timeout."""
        deadline = time.monotonic() + self.timeout
        probe = min(PROBE_TIMEOUT, self.timeout)
        while True:
            passed_over = []
            for server in self.servers():
                try:
                    self.info(server, timeout=probe)
                    return server
                except errors.FowmError as e:
                    passed_over.append(f"{server}: {e}")
            if time.monotonic() >= deadline:
                tried = f" (passed over: {'; '.join(passed_over)})" if passed_over else ""
                raise errors.Unavailable(
                    f"no fowm server in namespace {self.keys.namespace!r} answered at {self.endpoint} within "
                    f"{self.timeout:g} s{tried}: is one running, in this namespace? (`fowm-server list` shows "
                    "the servers it reaches)"
                )
            time.sleep(0.05)

    # --- server operations -----------------------------------------------------------------------

    def info(self, server: str, timeout: float | None = None) -> dict:
        """The server's name, protocol version and tasks."""
        return self.request(self.keys.server_op(server, "info"), {}, timeout=timeout)

    def status(self, server: str, timeout: float | None = None) -> dict:
        """The server's uptime and counters, `hosted` (every client's instances) and `envs` (this
        client's instances; every instance for the server's admin key)."""
        return self.request(self.keys.server_op(server, "status"), {}, timeout=timeout)

    def list(self) -> tuple[list[tuple[dict, dict | Exception]], list[tuple[str, Exception]]]:
        """Every server alive in the namespace that answers `info`: `(listed, silent)`, where
        `listed` holds (info, status or the error getting it) and `silent` (name, error) for each
        announced server that did not answer."""
        listed: list[tuple[dict, dict | Exception]] = []
        silent: list[tuple[str, Exception]] = []
        for server in self.servers():
            try:
                info = self.info(server)
            except errors.FowmError as e:
                silent.append((server, e))
                continue
            try:
                status: dict | Exception = self.status(server)
            except errors.FowmError as e:
                status = e
            listed.append((info, status))
        return listed, silent

    def batch(self, server: str, items: builtins.list[dict]) -> builtins.list[dict | errors.ServerError]:
        """Resets (`{"env_id", "op": "reset", "seed"}`) and steps (`{"env_id", "op": "step",
        "action": ARRAY}`) of distinct instances in one round trip: each item's reply, or its error."""
        results = self.request(self.keys.server_op(server, "batch"), {"items": items})["results"]
        if len(results) != len(items):
            raise errors.InternalError(f"the batch reply holds {len(results)} results for {len(items)} items")
        return [r["ok"] if "ok" in r else errors.error_from_reply(r.get("error")) for r in results]

    # --- requests --------------------------------------------------------------------------------

    def _payload(self, key: str, body: dict) -> bytes:
        payload = encode(body)
        if len(payload) > MAX_REQUEST_BYTES:
            raise errors.TooLarge(
                f"the request to {key} has {len(payload)} bytes, more than the {MAX_REQUEST_BYTES} servers accept"
            )
        return payload

    def _service_of(self, key: str) -> tuple[str, str]:
        service = self.keys.service_of_key(key)
        if service is None:
            raise ValueError(
                f"{key!r} is not a key under a server's prefix {self.keys.namespace}/srv/SERVER/ "
                f"or an agent's {self.keys.namespace}/agent/AGENT/"
            )
        return service

    def route(self, key: str, timeout: float | None = None) -> Route:
        """A prepared target for requests to `key` (under `{ns}/srv/{server}/` or an agent's
        prefix) that wait `timeout` seconds (the client's timeout by default); see `call`."""
        timeout = self.timeout if timeout is None else float(timeout)
        root, server = self._service_of(key)
        return Route(key, root, server, timeout, self._secret.attachment(timeout), self.repeat_policy(key))

    def repeat_policy(self, key: str) -> str:
        """Whether a request to `key` that got no reply may be sent again: `NUMBERED` (env ops and
        batches: numbered, the server answers a repeat with the first reply), `UNCHANGED` (info,
        status, label) or `NEVER` (make, close, agents)."""
        server = self.keys.server_of_key(key)
        if server is None:
            return NEVER
        op = self.keys.op_of_key(server, key)
        if op in ("info", "status", "label"):
            return UNCHANGED
        if op == "batch" or (op.startswith("env/") and not op.endswith("/close")):
            return NUMBERED
        return NEVER

    def request(self, key: str, body: dict, *, timeout: float | None = None) -> Any:
        """Sends one request to `key` (under `{ns}/srv/{server}/`) and returns the decoded reply;
        error replies raise ServerError subclasses, no reply within the timeout `Timeout`.

        Only the server's own session may answer: replies from other sessions are ignored (and
        logged); if the server's token names a new session (it restarted), that one is accepted."""
        timeout = self.timeout if timeout is None else float(timeout)
        root, server = self._service_of(key)
        payload = self._payload(key, body)
        return self._repeating(key, key, root, server, payload, self._secret.attachment(timeout), timeout,
                               self.repeat_policy(key))

    def call(self, route: Route, payload: bytes) -> Any:
        """`request` to a prepared route, with the body already encoded (`protocol.encode`, or a
        byte-identical encoder): the same checks, replies and errors."""
        if len(payload) > MAX_REQUEST_BYTES:
            raise errors.TooLarge(
                f"the request to {route.key} has {len(payload)} bytes, more than the {MAX_REQUEST_BYTES} servers accept"
            )
        return self._repeating(route.key, route.key_expr, route.root, route.server, payload, route.attachment,
                               route.timeout, route.repeat)

    def _repeating(self, key: str, key_expr, root: str, server: str, payload: bytes, attachment: bytes,
                   timeout: float, repeat: str) -> Any:
        """`_exchange`, sent again after a pause while the query ends with no reply at all, up to
        `REPEATS` times and the timeout, as `repeat` allows (see the module's doc). `attachment` is
        the unnumbered one; a `NUMBERED` request gets its number here."""
        signature = None
        if self._signer is not None:
            attachment, signature = self._signer.attachment(key, timeout, payload)
        elif repeat == NUMBERED:
            attachment = self._secret.attachment(timeout, next(self._numbers))
        started, pause = time.monotonic(), _FIRST_REPEAT_PAUSE
        for sent in range(1, REPEATS + 2):
            left = timeout - (time.monotonic() - started)
            reply = self._exchange(key, key_expr, root, server, payload, attachment, max(left, 0.001), quiet=True,
                                   signature=signature)
            if reply is not _NO_REPLY:
                return reply
            if repeat == NEVER or sent > REPEATS or time.monotonic() - started + pause >= timeout:
                break
            _log.debug("no reply at all to %s; sending it again (%d)", key, sent)
            time.sleep(pause)
            pause *= 2
            if self._signer is not None and repeat == UNCHANGED:
                # A signed label must not repeat its number: signed again.
                attachment, signature = self._signer.attachment(key, timeout, payload)
        times = f" (sent {sent} times)" if sent > 1 else ""
        raise errors.Unavailable(f"no server answers {key}{times}")

    def _exchange(self, key: str, key_expr, root: str, server: str, payload: bytes, attachment: bytes,
                  timeout: float, quiet: bool = False, signature: bytes | None = None) -> Any:
        """Sends the query and takes the first reply of the server's session (see `request`), under
        the pinned seal for a signed request (`signature`); a query that ends with no reply at all
        returns `_NO_REPLY` when `quiet`, else raises `Unavailable`."""
        pin = self._pins.get((root, server)) if signature is not None else None
        if pin is not None and pin[1] is None and signature is not None:
            return self._exchange_pinned(key, key_expr, root, server, payload, attachment, timeout, quiet, signature,
                                         pin[0])
        # A plain read: the dict is only replaced item by item (under the lock, in `resolve`).
        expected = self._server_zids.get((root, server))
        if expected is None:
            expected = self.resolve(server, timeout, root)
        started = time.monotonic()
        try:
            replies = self.session.get(
                key_expr,
                payload=payload,
                attachment=attachment,
                # Every queryable on the key gets it, so that a rogue's nearer one cannot hide the
                # server's; only the server's reply is taken.
                target=_ALL,
                # Deliver each reply at once rather than at the query's end.
                consolidation=_NO_CONSOLIDATION,
                timeout=timeout,
            )
        except Exception as e:  # zenoh's ZError: the session is closed, or the query cannot go
            raise errors.Unavailable(f"the query to {key} failed: {e}") from e
        ignored, re_resolved = 0, False
        for reply in replies:
            replier = reply.replier_id
            zid = None if replier is None else str(replier.zid)
            if zid == expected:
                # The common case first: the server's own reply.
                taken = self._servers_reply(key, root, server, zid, reply, signature, timeout)
                if taken is not _NOT_TAKEN:
                    return taken
                ignored += 1
                continue
            if zid is None:
                if reply.err is not None:
                    raise _local_failure(key, reply.err.payload.to_bytes(), timeout)
                ignored += 1
                _log.warning("ignored a reply to %s without a replier id (the server %r is session %s)", key, server,
                             expected)
                continue
            if reply.err is not None and reply.err.payload.to_bytes() == _ZENOH_TIMEOUT:
                # A router timed the query out toward another session's queryable: not an answer.
                _log.debug("a router timed out %s toward session %s", key, zid)
                continue
            if not re_resolved:
                # A server of that name may have restarted: its token then names the new session.
                re_resolved = True
                try:
                    expected = self.resolve(server, timeout, root)
                except errors.FowmError:
                    pass
            if zid == expected:
                taken = self._servers_reply(key, root, server, zid, reply, signature, timeout)
                if taken is not _NOT_TAKEN:
                    return taken
            ignored += 1
            _log.warning("ignored a reply to %s from session %s, which is not the server %r's (%s)", key, zid, server,
                         expected)
        if time.monotonic() - started >= timeout * 0.99:
            raise errors.Timeout(f"no reply from {key} within {timeout:g} s")
        if ignored:
            raise errors.Unavailable(
                f"{ignored} replies to {key} came from other sessions than {server!r}'s and were ignored"
            )
        if quiet:
            return _NO_REPLY
        raise errors.Unavailable(f"no server answers {key}")

    def _servers_reply(self, key: str, root: str, server: str, zid: str, reply, signature: bytes | None,
                       timeout: float) -> Any:
        """The decoded reply of the server's session `zid` (its error raised), or `_NOT_TAKEN` when the
        reply to a signed request lacks a valid seal of the server's identity."""
        if signature is None or (reply.err is not None and reply.err.payload.to_bytes() == _ZENOH_TIMEOUT):
            return _outcome(key, reply.result, timeout)
        sealed = self._sealed_by_session(key, root, server, zid, reply, signature)
        return _NOT_TAKEN if sealed is None else _sealed_outcome(key, *sealed, timeout)

    def _sealed_by_session(self, key: str, root: str, server: str, zid: str, reply,
                           signature: bytes) -> tuple[bool, bytes] | None:
        """The reply of the server's session `zid` to a signed request, (ok, body or error bytes), if
        its seal verifies and its identity is the one learnt for the name: a session keeps one
        identity, and a new session of the server's (a restart) may bring another."""
        unsealed = _unseal(reply, signature)
        if unsealed is None:
            _log.warning("ignored a reply to %s from session %s without a valid seal", key, zid)
            return None
        identity, ok, body = unsealed
        pin = self._pins.get((root, server))
        # A pin given (or from a known-servers file) admits its identity only; a learnt one, its
        # session's.
        if pin is not None and pin[0] != identity and pin[1] in (None, zid):
            _log.warning("ignored a reply to %s sealed by %s, not by the identity pinned for %r (%s)", key,
                         identity.hex(), server, pin[0].hex())
            return None
        learnt: str | None = zid
        if pin is None and self._known_servers:
            name = f"{self.keys.namespace}/{server}" if root == "alive" else f"{self.keys.namespace}/agent/{server}"
            filed = record_known_server(self._known_servers, name, identity)
            if filed != identity:  # another process recorded another identity first
                _log.warning("ignored a reply to %s sealed by %s: %s pins %r to %s", key, identity.hex(),
                             self._known_servers, server, filed.hex())
                self._pins[(root, server)] = (filed, None)
                return None
            learnt = None  # recorded: pinned as the file pins it
        if pin is None or pin[1] is not None:
            self._pins[(root, server)] = (identity, learnt)
        return ok, body

    def _exchange_pinned(self, key: str, key_expr, root: str, server: str, payload: bytes, attachment: bytes,
                         timeout: float, quiet: bool, signature: bytes, identity: bytes) -> Any:
        """`_exchange` for a server pinned by hand: the first reply under its identity's valid seal,
        from whichever session."""
        started = time.monotonic()
        try:
            replies = self.session.get(key_expr, payload=payload, attachment=attachment, target=_ALL,
                                       consolidation=_NO_CONSOLIDATION, timeout=timeout)
        except Exception as e:
            raise errors.Unavailable(f"the query to {key} failed: {e}") from e
        ignored = 0
        for reply in replies:
            if reply.replier_id is None and reply.err is not None:
                raise _local_failure(key, reply.err.payload.to_bytes(), timeout)
            unsealed = _unseal(reply, signature)
            if unsealed is not None and unsealed[0] == identity:
                return _sealed_outcome(key, unsealed[1], unsealed[2], timeout)
            if reply.err is not None and reply.err.payload.to_bytes() == _ZENOH_TIMEOUT:
                continue
            ignored += 1
            _log.warning("ignored a reply to %s not sealed by %s's pinned identity", key, server)
        if ignored:  # the likelier cause, even at the timeout: say so
            raise errors.Unavailable(f"{ignored} replies to {key} were not sealed by {server!r}'s pinned identity and "
                                     "were ignored")
        if time.monotonic() - started >= timeout * 0.99:
            raise errors.Timeout(f"no reply from {key} within {timeout:g} s")
        if quiet:
            return _NO_REPLY
        raise errors.Unavailable(f"no server answers {key}")

    def send(self, key: str, body: dict) -> None:
        """Sends a request without waiting for its reply."""
        payload = self._payload(key, body)
        if self._signer is not None:
            attachment, _ = self._signer.attachment(key, self.timeout, payload)
        else:
            attachment = self._secret.attachment(self.timeout)
        self.session.get(key, payload=payload, attachment=attachment, target=zenoh.QueryTarget.ALL,
                         timeout=self.timeout)


def read_known_servers(path: str, namespace: str) -> dict[tuple[str, str], bytes]:
    """The identities a known-servers file pins in `namespace`, by (root, name) ("alive": servers,
    "agent-alive": agent services); a missing file pins none, a bad line is a ValueError naming it."""
    pins: dict[tuple[str, str], bytes] = {}
    if not os.path.exists(path):
        return pins
    for number, line in enumerate(open(path).read().splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) != 2 or not is_hex(words[1], 64):
            raise ValueError(f"{path}:{number}: expected NAME and 64 hex digits, got {line[:80]!r}")
        rest = words[0][len(namespace) + 1:] if words[0].startswith(f"{namespace}/") else None
        if rest is None:
            continue
        root, name = ("agent-alive", rest[len("agent/"):]) if rest.startswith("agent/") else ("alive", rest)
        if name and "/" not in name:
            pins[(root, name)] = bytes.fromhex(words[1])
    return pins


def record_known_server(path: str, name: str, identity: bytes) -> bytes:
    """Adds "NAME HEX" to the known-servers file (made if missing), atomically, unless it names NAME
    already (recorded meanwhile by another process: the first identity stays); returns the identity the
    file pins NAME to. Processes recording at once take turns on an exclusive lock of `{path}.lock` (as
    fowm's Rust client), so none loses an entry."""
    with open(f"{path}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        existing = open(path).read() if os.path.exists(path) else ""
        # Another process may have recorded the name since: the first identity recorded stays.
        for line in existing.splitlines():
            words = line.split("#", 1)[0].split()
            if len(words) == 2 and words[0] == name:
                return bytes.fromhex(words[1])
        if existing and not existing.endswith("\n"):
            existing += "\n"
        temporary = f"{path}.tmp-{os.getpid()}-{threading.get_ident()}"
        with open(temporary, "w") as f:
            f.write(f"{existing}{name} {identity.hex()}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    return identity


# The seed in a secret key file of `fowm-server keygen`, for `signing_key=`.
read_signing_key = signing.read_secret_key_file


# What `_exchange` returns for a query that ended with no reply at all.
_NO_REPLY = object()
# What `_servers_reply` returns for a reply it does not take.
_NOT_TAKEN = object()


def _without_source_locations(text: str) -> str:
    """`text` without the source locations zenoh's errors carry (` at /.../src/x.rs:447.`)."""
    return re.sub(r"\s+at \S*?\.rs:\d+\.?", "", text).rstrip()


def _account_of(config) -> str | None:
    """The zenoh account `config` authenticates as (`transport/auth/usrpwd/user`), if any."""
    try:
        user = json.loads(config.get_json("transport/auth/usrpwd/user"))
    except Exception:
        return None
    if user is not None and not isinstance(user, str):
        raise ValueError(f"the zenoh config's transport/auth/usrpwd/user must be a string, got {user!r}")
    return user or None


def _outcome(key: str, result, timeout: float) -> Any:
    """The decoded reply of the server (`result`: a reply's Sample or ReplyError), or the exception
    its error reply stands for."""
    if type(result) is _Sample:
        try:
            return decode(result.payload.to_bytes())
        except Exception as e:
            raise errors.InternalError(f"the server's reply to {key} could not be decoded: {e}") from e
    payload = result.payload.to_bytes()
    if payload == _ZENOH_TIMEOUT:
        # zenoh's routing timed the query out on its way to the server's queryable, and stamped the
        # server's session id on that error reply (the server's own error replies are maps).
        raise errors.Timeout(f"no reply from {key} within {timeout:g} s")
    try:
        body = decode(payload)
    except Exception as e:
        raise errors.InternalError(f"the server's error reply to {key} could not be decoded: {e}") from e
    raise errors.error_from_reply(body)


def _unseal(reply, signature: bytes) -> tuple[bytes, bool, bytes] | None:
    """(the sealing identity, ok, the body or the error's bytes) of a reply to the request signed
    `signature`, if it carries a seal that verifies."""
    try:
        if reply.ok is not None:
            seal = msgpack.unpackb(reply.ok.attachment.to_bytes())
            ok, body = True, reply.ok.payload.to_bytes()
        else:
            sealed = msgpack.unpackb(reply.err.payload.to_bytes())
            seal, ok, body = sealed["seal"], False, sealed["error"]
        nacl.signing.VerifyKey(seal["server"]).verify(signing.reply_message(signature, ok, body), seal["signature"])
        return bytes(seal["server"]), ok, body
    except Exception:  # no attachment, not MessagePack, missing fields, a bad key or signature
        return None


def _sealed_outcome(key: str, ok: bool, body: bytes, timeout: float) -> Any:
    """The decoded reply, or the exception its error stands for, of a sealed reply."""
    if ok:
        try:
            return decode(body)
        except Exception as e:
            raise errors.InternalError(f"the server's reply to {key} could not be decoded: {e}") from e
    try:
        error = decode(body)
    except Exception as e:
        raise errors.InternalError(f"the server's error reply to {key} could not be decoded: {e}") from e
    raise errors.error_from_reply(error)


def _local_failure(key: str, payload: bytes, timeout: float) -> errors.FowmError:
    """The error of a reply zenoh made locally (no replier): its timeout, or another failure."""
    if payload == _ZENOH_TIMEOUT:
        return errors.Timeout(f"no reply from {key} within {timeout:g} s")
    return errors.Unavailable(f"the query to {key} failed: {payload.decode('utf-8', 'replace')}")


_shared: dict[tuple[str, str, float, str | None], Client] = {}
_shared_lock = threading.Lock()


def _after_fork_in_child() -> None:
    """zenoh does not survive a fork: its runtime's threads stay in the parent, so a forked child
    can neither use the inherited sessions nor open new ones (zenoh.open would wait forever).
    The inherited clients are kept referenced but unused (closing them would close the parent's
    links), and a new Client refuses with a clear error instead of hanging."""
    global _shared_lock
    _shared_lock = threading.Lock()
    _inherited.extend(_shared.values())
    _shared.clear()


_inherited: list[Client] = []
# The process whose zenoh runtime is running (set by the first Client).
_zenoh_pid: int | None = None
os.register_at_fork(after_in_child=_after_fork_in_child)


def shared_client(connect: str, namespace: str, timeout: float, zenoh_config: str | None = None) -> Client:
    """One client per (endpoint, namespace, timeout, zenoh config) per process, so many envs share
    one session (and one key); a forked child gets clients of its own."""
    key = (connect, namespace, float(timeout), None if zenoh_config is None else str(zenoh_config))
    with _shared_lock:
        client = _shared.get(key)
        if client is None:
            client = _shared[key] = Client(connect, namespace, timeout, zenoh_config)
        return client
