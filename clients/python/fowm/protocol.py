"""The fowm wire contract in Python: key expressions, MessagePack bodies, arrays and spaces.

Mirrors the Rust crate fowm-proto; docs/protocol.md is the spec of both.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import msgpack
import numpy as np

from ._wire import DEFAULT_NAMESPACE

DTYPES: dict[str, np.dtype[Any]] = {"uint8": np.dtype("<u1"), "float32": np.dtype("<f4"), "float64": np.dtype("<f8")}
_RESERVED = set("*$#?/")


def encode(body: dict) -> bytes:
    """Encodes a body as a MessagePack map (bytes as bin, strings as str)."""
    return msgpack.packb(body, use_bin_type=True)


def decode(data: bytes) -> Any:
    """Decodes a MessagePack body."""
    return _unpackb(data, raw=False)


_unpackb = msgpack.unpackb
# The encoded start of `{name: {"dtype", "shape", "data": <bin header>}}` of each (name, dtype,
# shape) that `array_body_head` met (a handful: the envs' action shapes).
_array_body_heads: dict[tuple, bytes] = {}


def _bin_header(size: int) -> bytes:
    if size < 1 << 8:
        return b"\xc4" + size.to_bytes(1, "big")
    if size < 1 << 16:
        return b"\xc5" + size.to_bytes(2, "big")
    return b"\xc6" + size.to_bytes(4, "big")


def array_body_head(name: str, dtype_name: str, shape: tuple) -> bytes:
    """The bytes of `encode({name: array_to_wire(a)})` before `a`'s data, for an array `a` of that
    dtype and shape (encoded once, then cached): the head plus the data's little-endian bytes is
    the whole body."""
    cache_key = (name, dtype_name, shape)
    head = _array_body_heads.get(cache_key)
    if head is None:
        dtype = DTYPES.get(dtype_name)
        if dtype is None:
            raise TypeError(f"arrays of dtype {dtype_name} cannot be sent; use one of {', '.join(DTYPES)}")
        size = dtype.itemsize
        for n in shape:
            size *= n
        # The map's fields in array_to_wire's order, the data's bin header last.
        head = (b"\x81" + msgpack.packb(name) + b"\x83" + msgpack.packb("dtype") + msgpack.packb(dtype_name)
                + msgpack.packb("shape") + msgpack.packb(list(shape)) + msgpack.packb("data") + _bin_header(size))
        if len(_array_body_heads) >= 256:
            _array_body_heads.clear()
        _array_body_heads[cache_key] = head
    return head


def array_to_wire(array: np.ndarray) -> dict:
    """The wire form {dtype, shape, data} of a numpy array (little-endian, row-major)."""
    array = np.asarray(array)
    name = array.dtype.name
    if name not in DTYPES:
        raise TypeError(f"arrays of dtype {name} cannot be sent; use one of {', '.join(DTYPES)}")
    array = np.ascontiguousarray(array, dtype=DTYPES[name])
    return {"dtype": name, "shape": list(array.shape), "data": array.tobytes()}


def array_from_wire(wire: dict) -> np.ndarray:
    """A read-only numpy view of a wire array's bytes (no copy)."""
    dtype = DTYPES.get(str(wire.get("dtype")))
    if dtype is None:
        raise ValueError(f"unknown array dtype {wire.get('dtype')!r}")
    return np.frombuffer(wire["data"], dtype=dtype).reshape(wire["shape"])


def space_from_wire(wire: dict) -> gym.Space:
    """The gymnasium space a wire space describes."""
    kind = wire.get("type")
    if kind == "box":
        dtype = DTYPES[wire["dtype"]]
        shape = tuple(wire["shape"])

        def bound(values: list) -> np.ndarray:
            return np.full(shape, values[0], dtype=np.float64) if len(values) == 1 else np.reshape(values, shape)

        low, high = bound(wire["low"]), bound(wire["high"])
        return gym.spaces.Box(low=low.astype(dtype), high=high.astype(dtype), shape=shape, dtype=dtype)
    if kind == "dict":
        return gym.spaces.Dict({name: space_from_wire(s) for name, s in wire["spaces"].items()})
    raise ValueError(f"unknown space type {kind!r}")


def check_chunk(name: str, what: str) -> str:
    if not name or _RESERVED & set(name):
        raise ValueError(f"{what} {name!r} must be non-empty and free of '*', '$', '#', '?' and '/'")
    return name


class Keys:
    """Key expressions of one namespace (see docs/protocol.md).

    ```text
    {ns}/alive/{server}/{zid}               liveliness token of a running server (zid: its session)
    {ns}/client/{client}                    liveliness token of a client (its envs live as long)
    {ns}/srv/{server}/{server_op}           info, status, make, batch
    {ns}/srv/{server}/env/{env_id}/{env_op} reset, step, spec, render, expert, estop, close
    {ns}/srv/{server}/by/{account}/...      the same, sent as the zenoh account `account`
    ```
    Requests under `by/{account}` count against the account's quotas (where the router's access
    control lets each account query only its own), and keys made with `account` send them so.
    """

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, account: str | None = None):
        for chunk in namespace.split("/"):
            check_chunk(chunk, "namespace chunk")
        self.namespace = namespace
        self.account = check_chunk(account, "account") if account is not None else None

    def alive(self, server: str, zid: str) -> str:
        """The liveliness token a server declares; `zid` is its zenoh session id."""
        return f"{self.namespace}/alive/{server}/{zid}"

    def alive_any(self) -> str:
        """Matches every server's liveliness token."""
        return f"{self.namespace}/alive/*/*"

    def alive_of(self, server: str) -> str:
        """Matches the liveliness tokens that claim the name `server`."""
        return f"{self.namespace}/alive/{server}/*"

    def client(self, client_id: str) -> str:
        """The liveliness token a client declares; its envs live as long as it does."""
        return f"{self.namespace}/client/{client_id}"

    def server_of_alive_key(self, key: str, root: str = "alive") -> tuple[str, str] | None:
        """The (name, session id) of a liveliness token key of this namespace: a server's
        (`root` "alive") or an agent service's ("agent-alive")."""
        prefix = f"{self.namespace}/{root}/"
        if not key.startswith(prefix):
            return None
        server, _, zid = key[len(prefix):].partition("/")
        return (server, zid) if is_plain(server) and is_plain(zid) else None

    def agent_op(self, agent: str, op: str) -> str:
        """An agent service's operation (`fowm-agent serve`)."""
        return f"{self.namespace}/agent/{check_chunk(agent, 'agent name')}/{op}"

    def service_of_key(self, key: str) -> tuple[str, str] | None:
        """(token root, name) of the server (`alive`) or agent service (`agent-alive`) that
        answers `key`, if it lies under either's prefix."""
        server = self.server_of_key(key)
        if server is not None:
            return "alive", server
        prefix = f"{self.namespace}/agent/"
        if key.startswith(prefix):
            agent, sep, rest = key[len(prefix):].partition("/")
            if sep and rest and is_plain(agent):
                return "agent-alive", agent
        return None

    def server_of_key(self, key: str) -> str | None:
        """The server whose prefix `key` lies under (`{ns}/srv/{server}/...`), if any."""
        prefix = f"{self.namespace}/srv/"
        if not key.startswith(prefix):
            return None
        server, sep, rest = key[len(prefix):].partition("/")
        return server if sep and rest and is_plain(server) else None

    def _request_prefix(self, server: str) -> str:
        by = f"/by/{self.account}" if self.account is not None else ""
        return f"{self.namespace}/srv/{server}{by}"

    def server_op(self, server: str, op: str) -> str:
        return f"{self._request_prefix(server)}/{op}"

    def env_op(self, server: str, env_id: str, op: str) -> str:
        return f"{self._request_prefix(server)}/env/{check_chunk(str(env_id), 'env id')}/{op}"

    def op_of_key(self, server: str, key: str) -> str:
        """The operation `key` under `server`'s prefix asks for (`make`, `env/ID/step`...), past
        any `by/{account}`."""
        op = key[len(f"{self.namespace}/srv/{server}/"):]
        if op.startswith("by/"):
            op = op[len("by/"):].partition("/")[2]
        return op


def is_plain(chunk: str) -> bool:
    return bool(chunk) and not _RESERVED & set(chunk)


def is_hex(text: object, digits: int) -> bool:
    """Whether `text` is exactly `digits` lowercase hex digits."""
    return isinstance(text, str) and len(text) == digits and all(c in "0123456789abcdef" for c in text)


def is_hex_id(text: object) -> bool:
    """Whether `text` is an env id or client key: 32 lowercase hex digits."""
    return is_hex(text, 32)


def check_env_id(env_id: object) -> str:
    """An env id from a reply: 32 lowercase hex digits (a 128-bit random handle)."""
    if not is_hex_id(env_id):
        raise ValueError(f"env id {env_id!r} is not 32 lowercase hex digits")
    return str(env_id)
