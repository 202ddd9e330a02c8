"""`FowmEnv`: a gymnasium.Env whose episodes run on a fowm server."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from .client import DEFAULT_ENDPOINT, DEFAULT_TIMEOUT, Client, shared_client
from .protocol import DEFAULT_NAMESPACE, array_from_wire, array_to_wire, space_from_wire

_MAX_SEED = 2**64


class FowmEnv(gym.Env):
    """An env instance hosted by a fowm server. Use `fowm.make` to create one."""

    metadata = {"render_modes": []}

    def __init__(self, client: Client, task: str, server: str | None = None, seed: int | None = None,
                 options: dict | None = None):
        super().__init__()
        self._client = client
        self._server = server or client.any_server()
        reply = client.request(client.keys.server_op(self._server, "make"), {"task": task, "options": options or {}})
        self.env_id = int(reply["env_id"])
        self._closed = False
        self.spec_wire = reply["spec"]
        self.task = self.spec_wire["task"]
        self.observation_space = space_from_wire(self.spec_wire["observation_space"])
        self.action_space = space_from_wire(self.spec_wire["action_space"])
        self.max_episode_steps = int(self.spec_wire["max_episode_steps"])
        self._keys = {op: client.keys.env_op(self._server, self.env_id, op) for op in ("reset", "step", "close")}
        self._pending_seed = _check_seed(seed)

    @property
    def server(self) -> str:
        return self._server

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        seed = _check_seed(seed)
        super().reset(seed=seed)
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        reply = self._client.request(self._keys["reset"], {"seed": seed})
        return self._observation(reply["obs"]), dict(reply["info"])

    def step(self, action) -> tuple[Any, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        reply = self._client.request(self._keys["step"], {"action": array_to_wire(action)})
        return (
            self._observation(reply["obs"]),
            float(reply["reward"]),
            bool(reply["terminated"]),
            bool(reply["truncated"]),
            dict(reply["info"]),
        )

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            self._client.request(self._keys["close"], {})

    def __del__(self):
        # A collected env releases its server instance without waiting for the reply.
        if not getattr(self, "_closed", True):
            self._closed = True
            try:
                self._client.send(self._keys["close"], {})
            except Exception:
                pass

    def _observation(self, wire: dict) -> Any:
        arrays = {name: array_from_wire(a) for name, a in wire.items()}
        if isinstance(self.observation_space, gym.spaces.Dict):
            return arrays
        (only,) = arrays.values()
        return only


def _check_seed(seed: int | None) -> int | None:
    if seed is None:
        return None
    seed = int(seed)
    if not 0 <= seed < _MAX_SEED:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return seed


def make(
    task: str,
    *,
    obs: str = "state",
    image_size: int = 84,
    action_repeat: int = 1,
    frame_stack: int = 1,
    connect: str | None = None,
    seed: int | None = None,
    namespace: str = DEFAULT_NAMESPACE,
    server: str | None = None,
    timeout: float = DEFAULT_TIMEOUT,
) -> FowmEnv:
    """A gymnasium.Env of `task` (e.g. "xarm/reach") on the fowm server at `connect`.

    `obs` is "state" (the task's state vector), "rgb" (a 3×image_size×image_size uint8 image) or
    "all" (a Dict of both: rgb and the 4-float robot state); `action_repeat` applies each action that
    many times; `frame_stack` stacks the last frames along the first axis. `seed` seeds the first
    reset that is called without one; `server` picks a server by name when several share the
    namespace; `timeout` (seconds) bounds every request.
    """
    if obs not in ("state", "rgb", "all"):
        raise ValueError(f"obs must be 'state', 'rgb' or 'all', got {obs!r}")
    options = {"obs": obs, "image_size": int(image_size), "action_repeat": int(action_repeat), "frame_stack": int(frame_stack)}
    client = shared_client(connect or DEFAULT_ENDPOINT, namespace, timeout)
    return FowmEnv(client, task, server=server, seed=seed, options=options)
