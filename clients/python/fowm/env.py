"""`FowmEnv`: a gymnasium.Env whose episodes run on a fowm server; `fowm.make` creates one."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np

from . import errors
from ._wire import OBS_MODES
from .client import DEFAULT_TIMEOUT, Client, shared_client
from .protocol import DEFAULT_NAMESPACE, DTYPES, array_body_head, array_from_wire, check_env_id, encode, space_from_wire

_MAX_SEED = 2**64
_F32 = DTYPES["float32"]
RENDER_MODES = ("rgb_array",)
DEFAULT_RENDER_SIZE = 224


class FowmEnv(gym.Env[Any, np.ndarray]):
    """An env instance hosted by a fowm server. Use `fowm.make` to create one.

    Observations are writable numpy arrays (copies of the received bytes); images are 3×H×W, or
    H×W×3 with `channels_last=True` (what gymnasium's image wrappers, e.g. ResizeObservation,
    expect). `render()` (with `render_mode="rgb_array"`) returns the camera frame as an H×W×3 uint8
    array of `render_size`.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 12.5}

    def __init__(self, client: Client, task: str, server: str | None = None, seed: int | None = None,
                 options: dict | None = None, render_mode: str | None = None, render_size: int = DEFAULT_RENDER_SIZE,
                 channels_last: bool = False):
        super().__init__()
        self._closed = True
        self.render_mode = check_render_mode(render_mode)
        self.render_size = int(render_size)
        self._client = client
        self._server = server or client.any_server()
        reply = client.request(client.keys.server_op(self._server, "make"), make_request(task, options, client))
        self.env_id = check_env_id(reply["env_id"])  # a 128-bit random handle, 32 hex digits
        self._closed = False
        # What it was made with (obs, image_size, action_repeat, frame_stack, robot).
        self.make_options = dict(options or {})
        self.spec_wire = reply["spec"]
        self.task = self.spec_wire["task"]
        self.channels_last = bool(channels_last)
        self.observation_space = observation_space(self.spec_wire["observation_space"], self.channels_last)
        self.action_space = space_from_wire(self.spec_wire["action_space"])
        self.max_episode_steps = int(self.spec_wire["max_episode_steps"])
        self.metadata = {**self.metadata, "render_fps": 1.0 / float(self.spec_wire["step_seconds"])}
        ops = ("reset", "step", "render", "estop", "close")
        self._keys = {op: client.keys.env_op(self._server, self.env_id, op) for op in ops}
        # The episode's requests, prepared once: key parsed, attachment encoded.
        self._step_route = client.route(self._keys["step"])
        self._reset_route = client.route(self._keys["reset"])
        self._decode_obs = observation_decoder(self.observation_space, self.channels_last)
        # The encoded step body before the action's bytes, by action length.
        self._action_heads: dict[int, bytes] = {}
        self._pending_seed = check_seed(seed)
        self._pid = os.getpid()

    @property
    def server(self) -> str:
        return self._server

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """Starts an episode (gymnasium semantics). fowm envs take no reset options: a non-empty
        `options` raises ValueError naming them, rather than being ignored."""
        check_no_options(options)
        seed = check_seed(seed)
        super().reset(seed=seed)
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        reply = self._client.call(self._reset_route, encode({"seed": seed}))
        return self._decode_obs(reply["obs"]), dict(reply["info"])

    def step(self, action) -> tuple[Any, float, bool, bool, dict]:
        # {"action": array_to_wire(the action as a float32 vector)}, its head encoded once.
        action = np.asarray(action, dtype=_F32)
        head = self._action_heads.get(action.size)
        if head is None:
            head = self._action_heads[action.size] = array_body_head("action", "float32", (action.size,))
        reply = self._client.call(self._step_route, head + action.tobytes())
        return (
            self._decode_obs(reply["obs"]),
            float(reply["reward"]),
            bool(reply["terminated"]),
            bool(reply["truncated"]),
            dict(reply["info"]),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("FowmEnv.render() without a render_mode: pass render_mode='rgb_array' to fowm.make")
            return None
        reply = self._client.request(self._keys["render"], {"size": self.render_size})
        return np.moveaxis(array_from_wire(reply["rgb"]), 0, -1)

    def emergency_stop(self) -> None:
        """Stops a robot's arm at once and ends the episode (`reset` runs it again); envs without an
        arm raise `BadRequest`."""
        self._client.request(self._keys["estop"], {})

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            try:
                self._client.request(self._keys["close"], {})
            except errors.UnknownEnv:
                pass  # the server already closed it (idle, or restarted)
            except errors.Unavailable:
                # The reply was lost (docs/server.md, "Known limits"): closing again either closes
                # it or finds it closed by the first request.
                try:
                    self._client.request(self._keys["close"], {})
                except errors.UnknownEnv:
                    pass

    def __del__(self):
        # A collected env releases its server instance without waiting for the reply (not from a
        # forked child, which inherited the object but not its session).
        if not getattr(self, "_closed", True) and getattr(self, "_pid", None) == os.getpid():
            self._closed = True
            try:
                self._client.send(self._keys["close"], {})
            except Exception:
                pass


# The make options of the real robot tasks (`options.robot` on the wire).
ROBOT_OPTIONS = {"controller", "camera", "reward", "side_channel"}


def native_image_size(task: str) -> int:
    """The image side a task observes by default: 224 for the real robot, 84 in simulation."""
    return 224 if task.startswith("real/") else 84


def make_request(task: str, options: dict | None, client: Client) -> dict:
    """The body of a `make` query from `client`, which owns the instance."""
    return {"task": task, "options": options or {}, "owner": client.id}


def _is_image(shape: tuple, dtype) -> bool:
    return len(shape) == 3 and np.dtype(dtype) == np.uint8


def observation_space(wire: dict, channels_last: bool = False) -> gym.Space:
    """The observation space of a wire spec; with `channels_last`, images are H×W×C."""
    space = space_from_wire(wire)

    def last(box: gym.Space) -> gym.Space:
        if isinstance(box, gym.spaces.Box) and _is_image(box.shape, box.dtype):
            return gym.spaces.Box(np.moveaxis(box.low, 0, -1), np.moveaxis(box.high, 0, -1), dtype=box.dtype)
        return box

    if not channels_last:
        return space
    if isinstance(space, gym.spaces.Dict):
        return gym.spaces.Dict({name: last(sub) for name, sub in space.spaces.items()})
    return last(space)


def array_view(wire: dict, channels_last: bool = False) -> np.ndarray:
    """A read-only view of a wire array's bytes (H×W×C for an image with `channels_last`)."""
    dtype = DTYPES.get(str(wire.get("dtype")))
    if dtype is None:
        raise ValueError(f"unknown array dtype {wire.get('dtype')!r}")
    array = np.frombuffer(wire["data"], dtype=dtype).reshape(wire["shape"])
    if channels_last and array.ndim == 3 and dtype is _UINT8:
        return np.moveaxis(array, 0, -1)
    return array


def _writable(wire: dict, channels_last: bool) -> np.ndarray:
    """A writable copy of a wire array (H×W×C for an image with `channels_last`)."""
    return np.array(array_view(wire, channels_last))


_UINT8 = DTYPES["uint8"]


def observation_decoder(space: gym.Space, channels_last: bool = False):
    """`observation(wire, space, channels_last)` as a function of the wire form alone, with the
    space's kind looked at once: what an env calls on every reply."""
    if isinstance(space, gym.spaces.Dict):
        return lambda wire: {name: _writable(a, channels_last) for name, a in wire.items()}

    def only(wire: dict) -> np.ndarray:
        (a,) = wire.values()
        dtype = DTYPES.get(a.get("dtype"))
        if dtype is None:
            raise ValueError(f"unknown array dtype {a.get('dtype')!r}")
        array = _frombuffer(a["data"], dtype=dtype).reshape(a["shape"])
        if channels_last and array.ndim == 3 and dtype is _UINT8:
            array = np.moveaxis(array, 0, -1)
        return _copy(array)

    return only


_frombuffer = np.frombuffer
_copy = np.array


def observation(wire: dict, space: gym.Space, channels_last: bool = False) -> Any:
    """An observation's arrays, writable copies of the received bytes (wrappers and agents may
    write into them): a dict for a Dict space, else the one array. With `channels_last`, images
    are H×W×C."""
    return observation_decoder(space, channels_last)(wire)


def check_no_options(options: dict | None) -> None:
    if options:
        raise ValueError(f"fowm envs take no reset options, got {sorted(options)}")


def check_seed(seed: int | None) -> int | None:
    if seed is None:
        return None
    seed = int(seed)
    if not 0 <= seed < _MAX_SEED:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return seed


def check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
    return render_mode


def prepare(
    *,
    obs: str = "state",
    image_size: int = 84,
    robot: dict | None = None,
    action_repeat: int = 1,
    frame_stack: int = 1,
    connect: str | None = None,
    namespace: str = DEFAULT_NAMESPACE,
    timeout: float = DEFAULT_TIMEOUT,
    zenoh_config: str | None = None,
) -> tuple[Client, dict]:
    """The shared client and the `make` options that `fowm.make` and `fowm.make_vec` arguments
    describe. `connect=None` means the default local server (see `fowm.servers.embedded`)."""
    if obs not in OBS_MODES:
        raise ValueError(f"obs must be 'state', 'rgb' or 'all', got {obs!r}")
    options = {"obs": obs, "image_size": int(image_size), "action_repeat": int(action_repeat), "frame_stack": int(frame_stack)}
    if robot:
        unknown = set(robot) - ROBOT_OPTIONS
        if unknown:
            raise ValueError(f"unknown robot options {sorted(unknown)}; robot options are {sorted(ROBOT_OPTIONS)}")
        options["robot"] = {k: str(v) for k, v in robot.items() if v is not None}
    if connect is None:
        from .servers.embedded import default_server

        connect, namespace = default_server()
    return shared_client(connect, namespace, timeout, zenoh_config), options


def make(
    task: str,
    *,
    seed: int | None = None,
    render_mode: str | None = None,
    render_size: int = DEFAULT_RENDER_SIZE,
    server: str | None = None,
    channels_last: bool = False,
    **kwargs,
) -> FowmEnv:
    """A gymnasium.Env of `task` (e.g. "xarm/reach") on a fowm server.

    Keyword arguments: `obs` is "state" (default; the task's state vector), "rgb" (a
    3×image_size×image_size uint8 image) or "all" (a Dict of both: rgb and the 4-float robot state);
    `image_size` (84; 224 for the `real/` tasks, the paper's real-robot images); `robot` (the
    `real/` tasks: a dict of `controller`, `camera`, `reward`, `side_channel`, see
    docs/real-robot.md); `action_repeat` (1) applies each action that many times; `frame_stack` (1)
    stacks the last frames along the first axis. `seed` seeds the first reset that is called
    without one. `connect` is the server's (or a router's) endpoint; `None` uses the server this
    process starts for itself (on a private Unix socket, in a namespace of its own; see
    `fowm.servers.embedded`). `namespace` ("fowm"; ignored with `connect=None`);
    `server` picks a server by name when several share the namespace; `timeout` (10 s) bounds
    every request; `zenoh_config` is a zenoh config file (e.g. with credentials). `render_mode`
    "rgb_array" makes `render()` return frames of `render_size`. `channels_last` gives images as
    H×W×3 (gymnasium's image wrappers' layout) instead of 3×H×W.
    """
    kwargs.setdefault("image_size", native_image_size(task))
    client, options = prepare(**kwargs)
    env = FowmEnv(client, task, server=server, seed=seed, options=options, render_mode=render_mode, render_size=render_size,
                  channels_last=channels_last)
    # The spec gymnasium.make gives its envs (it sets its own over this one): check_env and wrappers read it, and
    # gymnasium.make(env.spec) makes the same env again.
    from .registration import gym_id
    made_with = {"task": task, "seed": seed, "server": server, "render_size": render_size, "channels_last": channels_last}
    env.spec = gym.envs.registration.EnvSpec(id=gym_id(task), entry_point="fowm.env:make", kwargs={**made_with, **kwargs},
                                             max_episode_steps=env.max_episode_steps)
    return env


# gymnasium.make reads the entry point's metadata to wrap render modes it lacks (rgb_array_list
# through RenderCollection, human through HumanRendering).
make.metadata = FowmEnv.metadata  # type: ignore[attr-defined]  # a function attribute gymnasium reads
