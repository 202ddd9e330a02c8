"""`fowm.serve`: host Python gymnasium envs under the fowm wire protocol (docs/protocol.md), so that
`fowm-agent train --connect ...`, the Rust client and `fowm.make` drive them as they drive
fowm-server's tasks.

    import gymnasium as gym, fowm
    server = fowm.serve({"gym/Pendulum-v1": lambda: gym.make("Pendulum-v1")}, name="pendulum",
                        listen="tcp/127.0.0.1:7447")
    server.wait()            # until Ctrl-C (or server.close() from another thread)

    python -m fowm.servers.gym_server Pendulum-v1 MountainCarContinuous-v0 --listen tcp/127.0.0.1:7447

Observations: a Box of numbers becomes `state` (float32, flattened); a uint8 H×W×3 image `rgb`
(3×S×S, centre-cropped and resized to the make option `image_size`); a Dict one key per sub-space.
`obs = "rgb"` / `"all"` add the env's `render()` frame (envs made with `render_mode="rgb_array"`).
Actions are float32 Boxes (other action spaces are refused when serving starts). The server keeps the
protocol's guarantees: envs answer only to the key that made them, requests are checked field by
field, queues and instance counts are bounded, and envs of clients that went away are closed.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import queue
import secrets
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import msgpack
import numpy as np

from .. import signing
from .._wire import (
    ACCEPT_PENDING,
    ACCEPT_TIMEOUT_MS,
    BASE_ENV_BYTES,
    CLIENT_MEMORY_BUDGET,
    MAX_ACTION_REPEAT,
    MAX_ATTACHMENT_BYTES,
    MAX_BATCH_ITEMS,
    MAX_FRAME_STACK,
    MAX_IMAGE_SIZE,
    MAX_REPLY_BYTES,
    MAX_REQUEST_BYTES,
    MAX_TIMEOUT_MS,
    MEMORY_BUDGET,
    OBS_MODES,
    PROTOCOL_VERSION,
    QUEUE_PER_ENV,
    QUEUED_PER_CLIENT,
)
from ..protocol import DEFAULT_NAMESPACE, DTYPES, Keys, array_to_wire, check_chunk, encode, is_hex_id, is_plain

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
MAKE_OPTIONS = {"obs", "image_size", "action_repeat", "frame_stack", "robot"}


class WireError(Exception):
    """An error reply to send: a wire error `code` and a message for people."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message

    def body(self) -> bytes:
        return encode({"code": self.code, "message": self.message})


def _bad(message: str) -> WireError:
    return WireError("bad_request", message)


# --- observations ------------------------------------------------------------------------------------

def _is_image(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3 and space.shape[2] == 3


def square_resize(frame: np.ndarray, size: int) -> np.ndarray:
    """An H×W×3 uint8 frame centre-cropped to a square and resized (bilinear) to 3×size×size."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be H×W×3, got shape {frame.shape}")
    height, width = frame.shape[:2]
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    square = frame[top:top + side, left:left + side].astype(np.float32)
    if side != size:
        centres = (np.arange(size) + 0.5) * side / size - 0.5
        low = np.clip(np.floor(centres).astype(int), 0, side - 1)
        high = np.clip(low + 1, 0, side - 1)
        weight = np.clip(centres - low, 0.0, 1.0)
        rows = square[low] * (1 - weight)[:, None, None] + square[high] * weight[:, None, None]
        square = rows[:, low] * (1 - weight)[None, :, None] + rows[:, high] * weight[None, :, None]
    return np.ascontiguousarray(np.clip(np.rint(square), 0, 255).astype(np.uint8).transpose(2, 0, 1))


RENDERED = "<render>"  # the source of the key filled from env.render()


@dataclass
class _Part:
    """One key of the wire observation: where it comes from and its space per frame."""

    name: str
    source: str | None  # the env's Dict key, None for a Box observation, RENDERED for render()
    image: bool
    low: np.ndarray | None = None  # state bounds (flattened), for the space
    high: np.ndarray | None = None


@dataclass
class _Layout:
    """How an env's observations become wire observations, under one set of make options."""

    parts: list[_Part]
    image_size: int
    frame_stack: int
    as_dict: bool  # a Dict space (the env's own is one, or obs = "all"); else the one key's Box

    def space(self) -> dict:
        spaces = {}
        for part in self.parts:
            k, s = self.frame_stack, self.image_size
            if part.image:
                spaces[part.name] = {"type": "box", "dtype": "uint8", "shape": [3 * k, s, s], "low": [0.0], "high": [255.0]}
            else:
                assert part.low is not None and part.high is not None  # state parts have bounds
                spaces[part.name] = {"type": "box", "dtype": "float32", "shape": [len(part.low) * k],
                                     "low": [float(v) for v in np.tile(part.low, k)],
                                     "high": [float(v) for v in np.tile(part.high, k)]}
        return {"type": "dict", "spaces": spaces} if self.as_dict else next(iter(spaces.values()))

    def frame(self, obs: Any, render: Callable[[], Any]) -> dict[str, np.ndarray]:
        """One frame of each key from the env's observation (and its render, if asked)."""
        frame = {}
        for part in self.parts:
            if part.source == RENDERED:
                value = render()
                if value is None:
                    raise WireError("internal", "the env's render() returned None (make it with render_mode='rgb_array')")
            elif part.source is None:
                value = obs
            else:
                value = obs[part.source]
            if part.image:
                frame[part.name] = square_resize(value, self.image_size)
            else:
                frame[part.name] = np.asarray(value, dtype=np.float32).reshape(-1)
        return frame

    def observation_bytes(self) -> int:
        total = 0
        for part in self.parts:
            state_values = 0 if part.low is None else len(part.low)
            total += 3 * self.image_size ** 2 * self.frame_stack if part.image else 4 * state_values * self.frame_stack
        return total


def _native_parts(space: gym.Space, where: str) -> list[_Part]:
    """The wire keys of an env's own observation space; a ValueError names what cannot be served."""

    def box(name: str, source: str | None, sub: gym.Space) -> _Part:
        if not isinstance(sub, gym.spaces.Box):
            raise ValueError(f"{where}: observation {source or 'space'} is a {type(sub).__name__}; only Box spaces "
                             "(and a Dict of Boxes) can be served")
        if _is_image(sub):
            return _Part(name, source, True)
        if not np.issubdtype(sub.dtype, np.number):
            raise ValueError(f"{where}: observation {source or 'space'} has dtype {sub.dtype}")
        low = np.asarray(sub.low, dtype=np.float64).reshape(-1)
        high = np.asarray(sub.high, dtype=np.float64).reshape(-1)
        return _Part(name, source, False, low, high)

    if isinstance(space, gym.spaces.Dict):
        parts = []
        for key, sub in space.spaces.items():
            check_chunk(key, f"{where}: observation key")
            parts.append(box(key, key, sub))
        return parts
    part = box("state", None, space)
    if part.image:
        part.name = "rgb"
    return [part]


# --- one task ------------------------------------------------------------------------------------------

@dataclass
class _Task:
    """A servable task: how to make its env, and what the probe instance showed."""

    task: str
    make_env: Callable[[], gym.Env]
    native: list[_Part]
    action_low: np.ndarray
    action_high: np.ndarray
    max_episode_steps: int
    step_seconds: float

    def layout(self, options: dict) -> _Layout:
        mode = options["obs"]
        parts = [] if mode == "rgb" else list(self.native)
        if mode in ("rgb", "all"):
            if any(p.name == "rgb" for p in parts):
                raise _bad(f"obs = {mode!r}: {self.task} already observes an image named rgb; use obs = 'state'")
            parts.append(_Part("rgb", RENDERED, True))
        as_dict = mode == "all" or any(p.source not in (None, RENDERED) for p in self.native) and mode != "rgb"
        return _Layout(parts, options["image_size"], options["frame_stack"], as_dict)


def _probe(task: str, make_env: Callable[[], gym.Env], max_episode_steps: int | None) -> _Task:
    """Makes one env of `task` to read its spaces and limits; a ValueError says what is not servable."""
    env = make_env()
    try:
        if not isinstance(env, gym.Env):
            raise ValueError(f"{task}: the env function returned a {type(env).__name__}, not a gymnasium.Env")
        action = env.action_space
        if not isinstance(action, gym.spaces.Box) or len(action.shape) != 1 or not np.issubdtype(action.dtype, np.floating):
            raise ValueError(f"{task}: the action space is {action}; only 1-D float Box action spaces can be served")
        native = _native_parts(env.observation_space, task)
        limit = max_episode_steps or _episode_limit(env)
        if not limit:
            raise ValueError(f"{task}: the env has no episode limit (a TimeLimit wrapper or spec.max_episode_steps): "
                             "make it with gym.make(..., max_episode_steps=N) or pass max_episode_steps")
        dt = getattr(env.unwrapped, "dt", None)
        if dt is None and env.metadata.get("render_fps"):
            dt = 1.0 / float(env.metadata["render_fps"])
        return _Task(task, make_env, native, np.asarray(action.low, np.float64), np.asarray(action.high, np.float64),
                     int(limit), float(dt or 0.0))
    finally:
        env.close()


def _episode_limit(env: gym.Env) -> int | None:
    """The episode limit of an env's TimeLimit wrapper, else of its spec."""
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.wrappers.TimeLimit):
            return int(layer._max_episode_steps)
        layer = layer.env
    return env.spec.max_episode_steps if env.spec is not None else None


def _info(info: Mapping, success: bool | None = None) -> dict:
    """The wire info: the values that are a bool, an integer, a float or a string (others are dropped)."""
    wire: dict[str, Any] = {}
    for key, value in info.items():
        if not isinstance(key, str):
            continue
        if isinstance(value, np.generic) and value.shape == ():
            value = value.item()
        if isinstance(value, (bool, str)) or (isinstance(value, int) and -(1 << 63) <= value < (1 << 63)):
            wire[key] = value
        elif isinstance(value, float):
            wire[key] = value
    if success is not None:
        wire["is_success"] = bool(success)
    return wire


def _success(info: Mapping) -> bool:
    value = info.get("is_success", info.get("success", False))
    try:
        return bool(value)
    except Exception:
        return False


# --- one hosted instance --------------------------------------------------------------------------------

@dataclass
class _Job:
    run: Callable[[], Any]
    deliver: Callable[[Any], None]  # called with the reply dict or a WireError
    deadline: float
    # The caller's request number (0: none): a job with the number of the instance's last run job
    # gets that job's reply again, not run.
    request: int = 0


class _Instance:
    """An env instance, its episode state and the worker thread that runs its jobs in order."""

    def __init__(self, env_id: str, key: str, share: str, owner: str | None, task: _Task, options: dict,
                 layout: _Layout, env: gym.Env, server: EnvServer):
        self.env_id, self.key, self.share, self.owner, self.task = env_id, key, share, owner, task
        self.options, self.layout, self.env, self.server = options, layout, env, server
        self.resets = self.steps = self.errors = 0
        self.last_used = time.monotonic()
        self.owner_seen = self.last_used  # the grace counts from here
        self.owner_ever_seen = False
        self.crashed = False
        self.closed = False
        self.in_episode = False
        self.elapsed = 0
        self.frames: dict[str, list[np.ndarray]] = {}
        # The number of the last numbered job that ran, and its reply.
        self.last_request: tuple[int, Any] | None = None
        # The highest number run: a signed owner's numbers must rise (an older one is a replay).
        self.highest_request = 0
        self.jobs: queue.Queue[_Job | None] = queue.Queue(maxsize=QUEUE_PER_ENV)
        self.thread = threading.Thread(target=self._work, name=f"fowm-env-{env_id[:8]}", daemon=True)
        self.thread.start()

    # jobs

    def submit(self, job: _Job) -> None:
        try:
            self.jobs.put_nowait(job)
        except queue.Full:
            if self.key.startswith(SIGNER_PREFIX):  # refused, its number is used all the same
                self.highest_request = max(self.highest_request, job.request)
            raise WireError("busy", f"env {self.env_id} has {QUEUE_PER_ENV} jobs waiting: retry after earlier replies") from None

    def stop(self) -> None:
        """Closes the instance after the job it is running; queued jobs answer unknown_env."""
        self.closed = True
        while True:
            try:
                self.jobs.put(None, timeout=0.1)
                return
            except queue.Full:
                self._drain_one()

    def _drain_one(self) -> None:
        try:
            job = self.jobs.get_nowait()
        except queue.Empty:
            return
        if job is not None:
            job.deliver(WireError("unknown_env", f"env {self.env_id} was closed"))

    def _work(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                while not self.jobs.empty():
                    self._drain_one()
                try:
                    self.env.close()
                except Exception:
                    pass
                return
            if self.closed:
                job.deliver(WireError("unknown_env", f"env {self.env_id} was closed"))
                continue
            if job.request and self.last_request is not None and self.last_request[0] == job.request:
                job.deliver(self.last_request[1])  # a repeat: its first reply was lost
                continue
            if self.key.startswith(SIGNER_PREFIX) and job.request <= self.highest_request:
                job.deliver(_bad(f"request number {job.request} is not above env {self.env_id}'s last "
                                 f"({self.highest_request}): a replayed or reordered request"))
                continue
            if time.monotonic() > job.deadline:
                # Not run, but its number is used: it cannot be sent again later.
                self.highest_request = max(self.highest_request, job.request)
                job.deliver(WireError("timeout", "the request waited past its timeout_ms and was dropped"))
                continue
            self.last_used = time.monotonic()
            try:
                reply = job.run()
            except WireError as error:
                self.errors += 1
                reply = error
            except Exception as error:  # the env's own code failed: this instance is crashed
                self.errors += 1
                self.crashed = True
                reply = WireError("internal", f"the env raised {type(error).__name__}: {error}")
            if job.request:
                self.last_request = (job.request, reply)
                self.highest_request = max(self.highest_request, job.request)
            job.deliver(reply)

    # env operations (run on the worker)

    def _check_alive(self) -> None:
        if self.crashed:
            raise WireError("internal", f"env {self.env_id} crashed earlier: close it and make a new one")

    def _observation(self, obs: Any, first: bool) -> dict:
        frame = self.layout.frame(obs, self.env.render)
        k = self.layout.frame_stack
        for name, value in frame.items():
            stack = self.frames.setdefault(name, [])
            if first:
                stack[:] = [value] * k
            else:
                stack.append(value)
                del stack[:-k]
        return {name: array_to_wire(np.concatenate(stack) if k > 1 else stack[0]) for name, stack in self.frames.items()}

    def reset(self, seed: int | None) -> dict:
        self._check_alive()
        self.in_episode = False
        obs, info = self.env.reset(seed=seed)
        self.resets += 1
        self.elapsed = 0
        self.in_episode = True
        return {"obs": self._observation(obs, True), "info": _info(info)}

    def step(self, action: np.ndarray, autoreset: bool = False) -> dict:
        """One step; with `autoreset`, an ended episode is followed by a reset whose outcome is the
        reply's `reset`."""
        self._check_alive()
        if not self.in_episode:
            raise WireError("episode_over", "no episode in progress: call reset")
        action = np.clip(action.astype(np.float64), self.task.action_low, self.task.action_high)
        action = action.astype(self.env.action_space.dtype)
        total, terminated, truncated, succeeded = 0.0, False, False, False
        info: dict[str, Any] = {}
        for _ in range(self.options["action_repeat"]):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            succeeded |= _success(info)
            if terminated or truncated:
                break
        self.steps += 1
        self.server._count_step()
        self.elapsed += 1
        truncated = bool(truncated) or (not terminated and self.elapsed >= self.max_episode_steps)
        self.in_episode = not (terminated or truncated)
        reply = {"obs": self._observation(obs, False), "reward": total, "terminated": bool(terminated),
                 "truncated": bool(truncated), "info": _info(info, succeeded)}
        if autoreset and not self.in_episode:
            reply["reset"] = self.reset(None)
        return reply

    @property
    def max_episode_steps(self) -> int:
        return math.ceil(self.task.max_episode_steps / self.options["action_repeat"])

    def spec(self) -> dict:
        return {"task": self.task.task, "observation_space": self.layout.space(),
                "action_space": {"type": "box", "dtype": "float32", "shape": [len(self.task.action_low)],
                                 "low": [float(v) for v in self.task.action_low],
                                 "high": [float(v) for v in self.task.action_high]},
                "max_episode_steps": self.max_episode_steps,
                "step_seconds": self.task.step_seconds * self.options["action_repeat"]}

    def render(self, size: int) -> dict:
        self._check_alive()
        frame = self.env.render() if self.env.render_mode == "rgb_array" else None
        if frame is None:
            raise _bad(f"{self.task.task} has no camera to render: its env was not made with render_mode='rgb_array'")
        return {"rgb": array_to_wire(square_resize(np.asarray(frame), size))}

    def status(self) -> dict:
        return {"env_id": self.env_id, "task": self.task.task, "owner": self.owner, "resets": self.resets,
                "steps": self.steps, "errors": self.errors, "idle_s": time.monotonic() - self.last_used,
                "owner_seen_s": time.monotonic() - self.owner_seen if self.owner_ever_seen else None,
                "crashed": self.crashed}


# --- request checks --------------------------------------------------------------------------------------

def _fields(body: Any, allowed: set[str], what: str) -> dict:
    if body is None:
        return {}
    if not isinstance(body, dict):
        raise _bad(f"the {what} body must be a map, got {type(body).__name__}")
    unknown = sorted(str(k) for k in body if k not in allowed)
    if unknown:
        raise _bad(f"unknown field {unknown[0]!r} in the {what} request (fields: {', '.join(sorted(allowed)) or 'none'})")
    return body


def _uint(value: Any, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _bad(f"{name} must be an unsigned integer, got {value!r}")
    if not low <= value <= high:
        raise _bad(f"{name} = {value} is out of range {low}..={high}")
    return value


def _flag(body: dict, name: str) -> bool:
    value = body.get(name, False)
    if not isinstance(value, bool):
        raise _bad(f"{name} must be a bool, got {value!r}")
    return value


def _seed(body: dict) -> int | None:
    seed = body.get("seed")
    return None if seed is None else _uint(seed, "seed", 0, (1 << 64) - 1)


def _action(wire: Any, length: int) -> np.ndarray:
    if not isinstance(wire, dict) or set(wire) != {"dtype", "shape", "data"}:
        raise _bad("action must be an array {dtype, shape, data}")
    dtype = DTYPES.get(wire["dtype"])
    if dtype is None or not isinstance(wire["data"], bytes) or not isinstance(wire["shape"], list):
        raise _bad(f"action: unknown dtype {wire['dtype']!r} or malformed array")
    if not all(isinstance(n, int) and n >= 0 for n in wire["shape"]):
        raise _bad("action: shape must be a list of unsigned integers")
    if math.prod(wire["shape"]) * dtype.itemsize != len(wire["data"]):
        raise _bad(f"action: data holds {len(wire['data'])} bytes, shape {wire['shape']} needs "
                   f"{math.prod(wire['shape']) * dtype.itemsize}")
    if dtype.name == "uint8":
        raise WireError("invalid_action", "an action must be float32 or float64, got uint8")
    if len(wire["shape"]) != 1 or wire["shape"][0] != length:
        raise WireError("invalid_action", f"the action must be a vector of {length}, got shape {wire['shape']}")
    action = np.frombuffer(wire["data"], dtype=dtype)
    if not np.isfinite(action).all():
        raise WireError("invalid_action", "the action holds NaN or infinity")
    return action


@dataclass
class _Caller:
    """A query's caller attachment: its key or (signed) its signer and signature, its timeout and number."""
    key: str | None = None
    timeout_ms: int = 10_000
    request: int = 0
    signer: bytes | None = None
    signature: bytes | None = None

    def identity(self, key_expr: str, body: bytes) -> str:
        """Who sent it: the key, or "signer:HEX" once the signature of `key_expr`, `body` and the rest verifies."""
        if self.signer is None:
            assert self.key is not None
            return self.key
        assert self.signature is not None
        if not self.request:
            raise _bad("a signed request must carry a request number")
        if not signing.verify_request(self.signer, self.signature, key_expr, self.timeout_ms, self.request, body):
            raise _bad("the request's signature does not verify (altered, or signed for another key)")
        return SIGNER_PREFIX + self.signer.hex()


# Identities of signed callers: never a 32-hex-digit key.
SIGNER_PREFIX = "signer:"
# Shares of accounts (requests under by/ACCOUNT/): never an identity.
ACCOUNT_PREFIX = "account:"


def _holder(share: str) -> str:
    """Who holds a share, as an error message names them."""
    return f"account {share[len(ACCOUNT_PREFIX):]!r}" if share.startswith(ACCOUNT_PREFIX) else "this client"


CALLER_FIELDS = {"key", "timeout_ms", "request", "signer", "signature"}


def _caller(query) -> _Caller | None:
    """The caller a query's attachment names (None without one), checked field by field."""
    attachment = query.attachment
    if attachment is None:
        return None
    data = attachment.to_bytes()
    if len(data) > MAX_ATTACHMENT_BYTES:
        raise WireError("too_large", f"the caller attachment is {len(data)} bytes, over {MAX_ATTACHMENT_BYTES}")
    try:
        caller = msgpack.unpackb(data, raw=False)
    except Exception:
        raise _bad("the caller attachment is not MessagePack") from None
    if not isinstance(caller, dict) or "timeout_ms" not in caller or not set(caller) <= CALLER_FIELDS:
        raise _bad("the caller attachment must be a map {key or signer and signature, timeout_ms, request (optional)}")
    timeout_ms = _uint(caller["timeout_ms"], "timeout_ms", 0, (1 << 64) - 1)
    request = _uint(caller.get("request", 0), "request", 0, (1 << 64) - 1)
    if set(caller) & {"signer", "signature"}:
        signer, signature = caller.get("signer"), caller.get("signature")
        if "key" in caller or not isinstance(signer, bytes) or not isinstance(signature, bytes):
            raise _bad("the caller attachment carries either a key, or a signer and a signature")
        if len(signer) != 32 or len(signature) != 64:
            raise _bad("a signer is 32 bytes and a signature 64")
        return _Caller(None, timeout_ms, request, signer, signature)
    if not is_hex_id(caller.get("key")):
        raise _bad("the caller attachment's key must be 32 lowercase hex digits")
    return _Caller(caller["key"], timeout_ms, request)


# --- the server -------------------------------------------------------------------------------------------

@dataclass
class _Counters:
    requests: int = 0
    errors: int = 0
    steps: int = 0
    reaped: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class EnvServer:
    """Python gymnasium envs hosted under the fowm wire protocol (see the module's doc). Use
    `fowm.serve` to start one; `close()` (or leaving a `with` block) stops it."""

    def __init__(self, tasks: Mapping[str, Callable[[], gym.Env]], *, name: str | None = None, listen: str | None = None,
                 connect: str | None = None, namespace: str = DEFAULT_NAMESPACE, zenoh_config: str | None = None,
                 max_envs: int = 64, max_envs_per_client: int = 16, idle_timeout: float = 3600.0,
                 reap_grace: float = 5.0, max_episode_steps: int | None = None, insecure: bool = False,
                 memory_budget: int = MEMORY_BUDGET, client_memory_budget: int = CLIENT_MEMORY_BUDGET,
                 identity: bytes | None = None):
        import nacl.signing
        import zenoh

        if not tasks:
            raise ValueError("serve needs at least one task")
        self.keys = Keys(namespace)
        # Seals replies to signed requests (clients pin its public key): `identity`, a 32-byte seed, or a new one.
        self.identity = nacl.signing.SigningKey(identity) if identity is not None else nacl.signing.SigningKey.generate()
        self._freshness = signing.Freshness()
        self.name = check_chunk(name or f"{socket.gethostname()}-{os.getpid()}", "server name")
        self.tasks = {check_task(task): _probe(task, make_env, max_episode_steps) for task, make_env in tasks.items()}
        self.max_envs, self.max_envs_per_client = int(max_envs), int(max_envs_per_client)
        self.memory_budget, self.client_memory_budget = int(memory_budget), int(client_memory_budget)
        self.idle_timeout, self.reap_grace = float(idle_timeout), float(reap_grace)
        if listen is None and connect is None:
            listen = DEFAULT_LISTEN
        config = zenoh.Config.from_file(str(zenoh_config)) if zenoh_config else zenoh.Config()
        config.insert_json5("mode", '"client"' if connect and not listen else '"peer"')
        if listen:
            config.insert_json5("listen/endpoints", json.dumps([listen]))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps([connect]))
        config.insert_json5("scouting/multicast/enabled", "false")
        # Connections that never finish the handshake give their place back soon (fowm's listeners' settings).
        config.insert_json5("transport/unicast/accept_timeout", str(ACCEPT_TIMEOUT_MS))
        config.insert_json5("transport/unicast/accept_pending", str(ACCEPT_PENDING))
        # It only answers requests: zenoh refuses bigger messages before they are held.
        config.insert_json5("transport/link/rx/max_message_size", str(2 * MAX_REQUEST_BYTES + (64 << 10)))
        self.endpoint = listen or connect
        if not insecure:
            check_exposure(config)
        self._session = zenoh.open(config)
        self.zid = str(self._session.zid())
        holder = self._name_holder(f"{self.keys.namespace}/alive/{self.name}/*")
        if holder is not None:
            self._session.close()
            raise ValueError(f"a server named {self.name!r} already serves namespace {self.keys.namespace!r} (zenoh "
                             f"session {holder}): give this one another name, or stop that one")
        self._prefix = f"{self.keys.namespace}/srv/{self.name}/"
        self._started = time.monotonic()
        self._counters = _Counters()
        self._lock = threading.Lock()
        self._instances: dict[str, _Instance] = {}
        self._queued: dict[str, int] = {}
        self._makes: queue.Queue = queue.Queue(maxsize=64)
        self._stopping = threading.Event()
        self._threads = [threading.Thread(target=self._make_loop, name="fowm-serve-make", daemon=True),
                         threading.Thread(target=self._reap_loop, name="fowm-serve-reap", daemon=True)]
        for thread in self._threads:
            thread.start()
        self._queryable = self._session.declare_queryable(f"{self._prefix}**", self._on_query, complete=True)
        self._token = self._session.liveliness().declare_token(self.keys.alive(self.name, self.zid))

    def __repr__(self) -> str:
        return f"fowm.EnvServer(name={self.name!r}, endpoint={self.endpoint!r}, tasks={sorted(self.tasks)})"

    def __enter__(self) -> EnvServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stops answering, closes every instance and the zenoh session."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        self._token.undeclare()
        self._queryable.undeclare()
        with self._lock:
            instances, self._instances = list(self._instances.values()), {}
        for instance in instances:
            instance.stop()
        self._makes.put(None)
        for thread in self._threads:
            thread.join(timeout=5)
        self._session.close()

    def wait(self) -> None:
        """Blocks until `close()` is called, SIGINT (Ctrl-C) or SIGTERM; then closes."""
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: stop.set())
        try:
            while not (stop.wait(0.5) or self._stopping.is_set()):
                pass
        except KeyboardInterrupt:
            pass
        self.close()

    # counters

    def _count_step(self) -> None:
        with self._counters.lock:
            self._counters.steps += 1

    # queries

    def _name_holder(self, tokens: str) -> str | None:
        """The session id in the first liveliness token on `tokens` that answers within 1 s."""
        for reply in self._session.liveliness().get(tokens, timeout=1.0):
            if reply.ok is not None:
                return str(reply.ok.key_expr).rsplit("/", 1)[-1]
        return None

    def _on_query(self, query) -> None:
        replied = False
        signature: bytes | None = None  # a signed request's: its reply is sealed

        def reply(result: Any) -> None:
            nonlocal replied
            if replied:
                return
            replied = True
            with self._counters.lock:
                self._counters.requests += 1
                self._counters.errors += isinstance(result, WireError)
            try:
                payload = None if isinstance(result, WireError) else encode(result)
                if payload is not None and len(payload) > MAX_REPLY_BYTES:
                    result = WireError("too_large", f"the reply would be {len(payload)} bytes, over {MAX_REPLY_BYTES}")
                if isinstance(result, WireError):
                    error = result.body()
                    query.reply_err(error if signature is None else signing.sealed_error(self.identity, signature, error))
                elif signature is None or payload is None:
                    query.reply(query.key_expr, payload)
                else:
                    seal = msgpack.packb(signing.seal(self.identity, signature, True, payload))
                    query.reply(query.key_expr, payload, attachment=seal)
            finally:
                query.drop()

        try:
            caller = _caller(query)
            signature = caller.signature if caller is not None else None
            self._route(query, caller, reply)
        except WireError as error:
            reply(error)
        except Exception as error:  # a fault of this server: say so rather than stay silent
            reply(WireError("internal", f"{type(error).__name__}: {error}"))

    def _route(self, query, attachment: _Caller | None, reply: Callable[[Any], None]) -> None:
        if self._stopping.is_set():
            raise WireError("unavailable", "the server is shutting down")
        key = str(query.key_expr)
        op = key[len(self._prefix):] if key.startswith(self._prefix) else ""
        account = None
        if op.startswith("by/"):  # sent as a zenoh account: its quotas are the account's
            account, sep, op = op[len("by/"):].partition("/")
            if not sep or not op or not is_plain(account):
                raise _bad(f"{key[:80]!r} names no account and operation (by/ACCOUNT/OP)")
        payload = query.payload
        size = len(payload) if payload is not None else 0
        if size > MAX_REQUEST_BYTES:  # checked before anything is copied
            raise WireError("too_large", f"the request body is {size} bytes, over {MAX_REQUEST_BYTES}")
        data = payload.to_bytes() if payload is not None else b""
        caller = attachment.identity(key, data) if attachment is not None else None
        share = ACCOUNT_PREFIX + account if account is not None else caller
        timeout = min(attachment.timeout_ms if attachment else 10_000, MAX_TIMEOUT_MS) / 1000.0
        request = attachment.request if attachment else 0
        try:
            body = msgpack.unpackb(data, raw=False) if data else {}
        except Exception:
            raise _bad("the request body is not MessagePack") from None
        deadline = time.monotonic() + timeout
        if op == "info":
            _fields(body, set(), "info")
            reply({"server": self.name, "version": PROTOCOL_VERSION, "tasks": sorted(self.tasks)})
        elif op == "status":
            _fields(body, set(), "status")
            reply(self._status(caller))
        elif op == "make":
            body = _fields(body, {"task", "options", "owner"}, "make")
            key = self._need(caller, "make")
            if attachment is not None and attachment.signer is not None:
                refused = self._freshness.check(attachment.signer, request)
                if refused:
                    raise WireError(*refused)
            try:
                self._makes.put_nowait((key, share, body, reply))
            except queue.Full:
                raise WireError("busy", "too many make requests are waiting: retry") from None
        elif op == "batch":
            self._batch(self._need(caller, "batch"), _fields(body, {"items"}, "batch"), deadline, request, reply)
        elif op == "label":
            raise _bad("label needs the server's admin key, and this server has no robot envs")
        elif op.startswith("env/"):
            env_id, _, env_op = op[len("env/"):].partition("/")
            if not is_hex_id(env_id):
                raise _bad(f"env id {env_id[:40]!r} is not 32 lowercase hex digits")
            if env_op not in ("reset", "step", "spec", "render", "expert", "estop", "close"):
                raise _bad(f"no env operation {env_op[:40]!r} (reset, step, spec, render, expert, estop, close)")
            key = self._need(caller, env_op)
            instance = self._instance(key, env_id)
            self._env_request(instance, env_op, body, deadline, request, reply)
        else:
            raise _bad(f"no server operation {op[:40]!r} (info, status, make, batch, label, env/ID/OP)")

    @staticmethod
    def _need(caller: str | None, op: str) -> str:
        if caller is None:
            raise _bad(f"{op} needs the caller attachment {{key, timeout_ms}}")
        return caller

    def _instance(self, key: str, env_id: str) -> _Instance:
        with self._lock:
            instance = self._instances.get(env_id)
        if instance is None or instance.key != key or instance.closed:
            raise WireError("unknown_env", f"no env {env_id} of this client on this server")
        return instance

    def _env_request(self, instance: _Instance, op: str, body: Any, deadline: float, request: int,
                     reply: Callable[[Any], None]) -> None:
        if op == "close":
            _fields(body, set(), "close")
            self._close_instance(instance.env_id, reaped=False, then=lambda: reply({}))
            return
        if op == "reset":
            seed = _seed(_fields(body, {"seed"}, "reset"))
            run = lambda: instance.reset(seed)  # noqa: E731
        elif op == "step":
            body = _fields(body, {"action", "autoreset"}, "step")
            action = _action(body.get("action"), len(instance.task.action_low))
            autoreset = _flag(body, "autoreset")
            run = lambda: instance.step(action, autoreset)  # noqa: E731
        elif op == "spec":
            _fields(body, set(), "spec")
            run = instance.spec
        elif op == "render":
            size = _uint(_fields(body, {"size"}, "render").get("size", 84), "size", 1, MAX_IMAGE_SIZE)
            run = lambda: instance.render(size)  # noqa: E731
        else:  # expert, estop
            _fields(body, set(), op)
            raise _bad(f"{instance.task.task} has no scripted expert" if op == "expert" else
                       f"{instance.task.task} has no arm to stop")
        self._submit(instance, run, deadline, request, reply)

    def _submit(self, instance: _Instance, run: Callable[[], Any], deadline: float, request: int,
                deliver: Callable[[Any], None]) -> None:
        key = instance.share
        with self._lock:
            if self._queued.get(key, 0) >= QUEUED_PER_CLIENT:
                raise WireError("busy", f"{_holder(key)} has {QUEUED_PER_CLIENT} jobs queued or running: retry later")
            self._queued[key] = self._queued.get(key, 0) + 1

        def done(result: Any) -> None:
            with self._lock:
                self._queued[key] -= 1
            deliver(result)

        try:
            instance.submit(_Job(run, done, deadline, request))
        except WireError:
            with self._lock:
                self._queued[key] -= 1
            raise

    def _batch(self, key: str, body: dict, deadline: float, request: int, reply: Callable[[Any], None]) -> None:
        items = body.get("items")
        if not isinstance(items, list):
            raise _bad("batch needs items, a list")
        if len(items) > MAX_BATCH_ITEMS:
            raise _bad(f"a batch holds at most {MAX_BATCH_ITEMS} items, got {len(items)}")
        plans: list[tuple[str, Callable[[_Instance], Callable[[], Any]]]] = []
        seen = set()
        for number, item in enumerate(items):
            if not isinstance(item, dict):
                raise _bad(f"batch item {number} must be a map")
            op = item.get("op")
            allowed = {"env_id", "op", "seed"} if op == "reset" else {"env_id", "op", "action", "autoreset"}
            _fields(item, allowed, f"batch item {number}")
            raw_id = item.get("env_id")
            if not is_hex_id(raw_id):
                raise _bad(f"batch item {number}: env_id must be 32 lowercase hex digits")
            env_id = str(raw_id)
            if env_id in seen:
                raise _bad(f"batch item {number}: env {env_id} appears twice")
            seen.add(env_id)
            if op == "reset":
                seed = _seed(item)
                plans.append((env_id, functools.partial(_batch_reset, seed=seed)))
            elif op == "step":
                if "action" not in item:
                    raise _bad(f"batch item {number}: a step needs an action")
                wire, autoreset = item["action"], _flag(item, "autoreset")
                plans.append((env_id, functools.partial(_batch_step, wire=wire, autoreset=autoreset)))
            else:
                raise _bad(f"batch item {number}: op must be 'reset' or 'step', got {op!r}")
        with self._lock:
            held = [self._instances.get(env_id) for env_id, _ in plans]
        reply_bytes = sum(i.layout.observation_bytes() for i in held if i is not None and i.key == key)
        if reply_bytes + (64 << 10) > MAX_REPLY_BYTES:  # refused before any of it runs
            raise WireError("too_large", f"the reply to this batch would hold about {reply_bytes >> 20} MiB of "
                                         f"observations, more than this server's {MAX_REPLY_BYTES >> 20} MiB: split it")
        results: list[Any] = [None] * len(plans)
        remaining = [len(plans)]
        lock = threading.Lock()

        def finish(index: int, result: Any) -> None:
            results[index] = {"error": {"code": result.code, "message": result.message}} if isinstance(result, WireError) \
                else {"ok": result}
            with lock:
                remaining[0] -= 1
                last = remaining[0] == 0
            if last:
                reply({"results": results})

        if not plans:
            reply({"results": []})
            return
        for index, (env_id, plan) in enumerate(plans):
            deliver = lambda result, index=index: finish(index, result)  # noqa: E731
            try:
                instance = self._instance(key, env_id)
                self._submit(instance, plan(instance), deadline, request, deliver)
            except WireError as error:
                deliver(error)

    # make, status, close

    def _make_loop(self) -> None:
        while True:
            request = self._makes.get()
            if request is None:
                return
            key, share, body, reply = request
            try:
                reply(self._make(key, share, body))
            except WireError as error:
                reply(error)
            except Exception as error:
                reply(WireError("internal", f"making the env failed: {type(error).__name__}: {error}"))

    def _make(self, key: str, share: str, body: dict) -> dict:
        task_id = body.get("task")
        if not isinstance(task_id, str):
            raise _bad("make needs task, a string")
        task = self.tasks.get(task_id)
        if task is None:
            raise WireError("unknown_task", f"no task {task_id!r} on this server; it has {', '.join(sorted(self.tasks))}")
        options = _fields(body.get("options") or {}, MAKE_OPTIONS, "make options")
        if options.get("robot"):
            raise _bad("robot options are for the real/ tasks only")
        options = {
            "obs": options.get("obs", "state"),
            "image_size": _uint(options.get("image_size", 84), "image_size", 1, MAX_IMAGE_SIZE),
            "action_repeat": _uint(options.get("action_repeat", 1), "action_repeat", 1, MAX_ACTION_REPEAT),
            "frame_stack": _uint(options.get("frame_stack", 1), "frame_stack", 1, MAX_FRAME_STACK),
        }
        if options["obs"] not in OBS_MODES:
            raise _bad(f"obs = {options['obs']!r} is not one of {', '.join(OBS_MODES)}")
        owner = body.get("owner")
        if owner is not None and (not isinstance(owner, str) or not owner or set("*$#?/") & set(owner)):
            raise _bad("owner must be a plain key chunk (the client's zenoh session id)")
        layout = task.layout(options)
        if layout.observation_bytes() + (64 << 10) > MAX_REPLY_BYTES:
            raise WireError("too_large", f"an observation of {layout.observation_bytes()} bytes would not fit a reply")
        memory = env_memory(options)
        with self._lock:
            if len(self._instances) >= self.max_envs:
                raise WireError("too_many_envs", f"this server hosts its limit of {self.max_envs} envs")
            if sum(i.share == share for i in self._instances.values()) >= self.max_envs_per_client:
                raise WireError("too_many_envs", f"{_holder(share)} holds its limit of {self.max_envs_per_client} envs")
            used = sum(env_memory(i.options) for i in self._instances.values())
            mine = sum(env_memory(i.options) for i in self._instances.values() if i.share == share)
            for what, held, budget in (("this server", used, self.memory_budget),
                                       (_holder(share), mine, self.client_memory_budget)):
                if held + memory > budget:
                    raise WireError("too_large", f"an env with image_size {options['image_size']} and frame_stack "
                                                 f"{options['frame_stack']} needs about {-(-memory >> 20)} MiB; {what} has "
                                                 f"{(budget - held) >> 20} MiB left of its {budget >> 20} MiB: use "
                                                 "smaller images or stacks, or close envs")
        env = task.make_env()
        if options["obs"] != "state" and getattr(env, "render_mode", None) != "rgb_array":
            env.close()
            raise _bad(f"obs = {options['obs']!r} needs frames, but {task_id}'s env was not made with render_mode='rgb_array'")
        env_id = secrets.token_hex(16)
        instance = _Instance(env_id, key, share, owner, task, options, layout, env, self)
        with self._lock:
            self._instances[env_id] = instance
        return {"env_id": env_id, "spec": instance.spec()}

    def _status(self, caller: str | None) -> dict:
        with self._lock:
            instances = list(self._instances.values())
        with self._counters.lock:
            counters = (self._counters.requests, self._counters.errors, self._counters.steps, self._counters.reaped)
        return {"server": self.name, "version": PROTOCOL_VERSION, "uptime_s": time.monotonic() - self._started,
                "requests": counters[0], "errors": counters[1], "steps": counters[2], "reaped": counters[3],
                "hosted": len(instances), "max_envs": self.max_envs, "idle_timeout_s": self.idle_timeout,
                "envs": [i.status() for i in sorted(instances, key=lambda i: i.env_id) if caller is not None and i.key == caller]}

    def _close_instance(self, env_id: str, *, reaped: bool, then: Callable[[], None] | None = None) -> None:
        with self._lock:
            instance = self._instances.pop(env_id, None)
        if instance is None:
            return
        if reaped:
            with self._counters.lock:
                self._counters.reaped += 1
        instance.stop()
        if then is not None:
            def join_then(then: Callable[[], None] = then) -> None:
                instance.thread.join(timeout=30)
                then()

            threading.Thread(target=join_then, daemon=True).start()

    def _reap_loop(self) -> None:
        """Closes instances idle past the idle timeout, and those whose owner's client token has been
        gone for longer than the reap grace (a failed liveliness query closes nothing)."""
        while not self._stopping.wait(min(1.0, max(self.reap_grace / 2, 0.1))):
            now = time.monotonic()
            with self._lock:
                instances = list(self._instances.values())
            owners = {i.owner for i in instances if i.owner}
            present: set[str] | None = None
            if owners:
                try:
                    present = set()
                    for reply in self._session.liveliness().get(self.keys.client("*"), timeout=1.0):
                        if reply.ok is not None:
                            present.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
                except Exception:
                    present = None
            now = time.monotonic()
            for instance in instances:
                if present is not None and instance.owner:
                    if instance.owner in present:
                        instance.owner_seen, instance.owner_ever_seen = now, True
                    elif now - instance.owner_seen > self.reap_grace:
                        self._close_instance(instance.env_id, reaped=True)
                        continue
                if self.idle_timeout > 0 and now - instance.last_used > self.idle_timeout and instance.jobs.empty():
                    self._close_instance(instance.env_id, reaped=True)


def _batch_reset(instance: _Instance, seed: int | None) -> Callable[[], Any]:
    """A batch item's reset of `instance`, to run on its worker."""
    return lambda: instance.reset(seed)


def _batch_step(instance: _Instance, wire: Any, autoreset: bool) -> Callable[[], Any]:
    action = _action(wire, len(instance.task.action_low))
    return lambda: instance.step(action, autoreset)


def check_task(task: Any) -> str:
    if not isinstance(task, str) or not task or len(task) > 200:
        raise ValueError(f"a task id must be a non-empty string of at most 200 characters, got {task!r}")
    return task


def env_memory(options: Mapping[str, Any]) -> int:
    """The memory an env made with `options` holds, priced as the Rust server prices it: the base, its
    observation (its frame stack) and two frames more (the render buffer, the observation being encoded)."""
    frame = 3 * int(options["image_size"]) ** 2
    frames = 0 if options["obs"] == "state" else int(options["frame_stack"])
    rendered = 0 if options["obs"] == "state" else 2 * frame
    return BASE_ENV_BYTES + frame * frames + (64 << 10) + rendered


def is_local_endpoint(endpoint: str) -> bool:
    """Whether only this machine can reach `endpoint`: a Unix socket, or an IP transport on a loopback
    address (or `localhost`); as the Rust side's `fowm_client::is_local_endpoint`."""
    import ipaddress

    protocol, _, address = endpoint.partition("/")
    if protocol.startswith("unixsock"):
        return True
    host = address.split("#")[0].rpartition(":")[0] or address
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(config: Any) -> None:
    """Refuses (ValueError) to listen beyond loopback without access control in the zenoh config: any
    machine that reached the port could serve, drive and close envs. zenoh's defaults for a peer without
    endpoints of its own listen on every address."""
    def get(key: str) -> Any:
        try:
            return json.loads(config.get_json(key))
        except Exception:
            return None

    endpoints = get("listen/endpoints")
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(get("mode") or "peer", [])
    if get("mode") == "client":
        endpoints = []
    exposed = [e for e in endpoints or [] if not is_local_endpoint(e)]
    if exposed and get("access_control/enabled") is not True:
        raise ValueError(f"refusing to listen on {' '.join(exposed)} without access control: any machine that reaches "
                         "it could serve, drive and close envs (docs/server.md, \"Security model\"). Listen on loopback, "
                         "give a zenoh config with access_control enabled, or pass insecure=True (--insecure)")


def serve(envs: Callable[[], gym.Env] | Mapping[str, Callable[[], gym.Env]], *, task: str | None = None,
          name: str | None = None, listen: str | None = None, connect: str | None = None,
          namespace: str = DEFAULT_NAMESPACE, zenoh_config: str | None = None, **limits) -> EnvServer:
    """Starts hosting gymnasium envs and returns the running `EnvServer` (it serves from zenoh's
    threads: call `.wait()` to block, `.close()` to stop).

    `envs` is a function that makes one env (its task id is `task`, else `gym/` + the env's
    `spec.id`), or a mapping from task id to such a function. `listen` is an endpoint to listen on
    (default `tcp/127.0.0.1:7447` when `connect` is not given either); `connect` the endpoint of a
    zenoh router to join. `name` is the server's name (default HOSTNAME-PID). `limits`: `max_envs`
    (64), `max_envs_per_client` (16), `idle_timeout` (3600 s, 0: never), `reap_grace` (5 s),
    `max_episode_steps` (default: each env's own `spec.max_episode_steps`). Listening beyond loopback
    without access control in `zenoh_config` raises ValueError unless `insecure=True`.
    """
    if callable(envs) and not isinstance(envs, Mapping):
        if task is None:
            probe = envs()
            spec = getattr(probe, "spec", None)
            spec_id = spec.id if spec is not None else None
            probe.close()
            if spec_id is None:
                raise ValueError("the env has no spec.id to name its task: pass task=...")
            task = f"gym/{spec_id}"
        envs = {task: envs}
    elif task is not None:
        raise ValueError("task names the one env function; with a mapping, its keys are the task ids")
    return EnvServer(envs, name=name, listen=listen, connect=connect, namespace=namespace, zenoh_config=zenoh_config,
                     **limits)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fowm.servers.gym_server",
                                     description="Host gymnasium envs (by id) under the fowm wire protocol.")
    parser.add_argument("ids", nargs="+", help="gymnasium env ids, e.g. Pendulum-v1; served as tasks gym/ID")
    parser.add_argument("--listen", help=f"endpoint to listen on (default {DEFAULT_LISTEN} without --connect)")
    parser.add_argument("--connect", help="endpoint of a zenoh router to join")
    parser.add_argument("--name", help="server name (default HOSTNAME-PID)")
    parser.add_argument("--namespace", default=DEFAULT_NAMESPACE)
    parser.add_argument("--zenoh-config", help="a native zenoh config file (JSON5)")
    parser.add_argument("--max-episode-steps", type=int, help="episode limit (default: each env's own)")
    parser.add_argument("--max-envs", type=int, default=64)
    parser.add_argument("--insecure", action="store_true",
                        help="listen beyond loopback without access control (refused otherwise)")
    parser.add_argument("--identity-file", help="the key that seals replies to signed requests (clients pin it); "
                                                "created (mode 0600) if missing (default: a new key each run)")
    args = parser.parse_args(argv)
    tasks = {}
    for env_id in args.ids:
        try:
            gym.spec(env_id)
        except Exception as error:
            parser.error(f"unknown gymnasium env id {env_id!r}: {error}")
        tasks[f"gym/{env_id}"] = lambda env_id=env_id: gym.make(env_id, render_mode="rgb_array")
    try:
        identity = signing.read_or_create_identity(args.identity_file) if args.identity_file else None
        server = serve(tasks, name=args.name, listen=args.listen, connect=args.connect, namespace=args.namespace,
                       zenoh_config=args.zenoh_config, max_episode_steps=args.max_episode_steps, max_envs=args.max_envs,
                       insecure=args.insecure, identity=identity)
    except (ValueError, OSError) as error:
        print(f"fowm.servers.gym_server: error: {error}", file=sys.stderr)
        return 2
    print(f"serving {', '.join(sorted(server.tasks))} as {server.name} on {server.endpoint}, identity "
          f"{bytes(server.identity.verify_key).hex()}", flush=True)
    server.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
