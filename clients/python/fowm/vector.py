"""`FowmVectorEnv`: a gymnasium VectorEnv of instances on one server, stepped in one round trip
per call (the server's `batch` query); `fowm.make_vec` creates one."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import errors
from .client import Client
from .env import (
    DEFAULT_RENDER_SIZE,
    RENDER_MODES,
    array_view,
    check_no_options,
    check_render_mode,
    check_seed,
    make_request,
    native_image_size,
    observation,
    observation_space,
    prepare,
)
from .protocol import array_from_wire, array_to_wire, check_env_id, space_from_wire


class FowmVectorEnv(gym.vector.VectorEnv):
    """`num_envs` instances of one task on one server, with gymnasium 1.x autoreset: next-step (the
    default: the step after an episode ends resets that sub-env, its action ignored, and reports
    reward 0, not terminated, not truncated, and the reset's observation and info) or same-step
    (`autoreset_mode="same_step"`: the ended sub-env resets within the step that ended it)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": list(RENDER_MODES), "render_fps": 12.5}

    def __init__(self, client: Client, task: str, num_envs: int, server: str | None = None, options: dict | None = None,
                 seed: int | None = None, render_mode: str | None = None, render_size: int = DEFAULT_RENDER_SIZE,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, channels_last: bool = False):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs!r}")
        autoreset_mode = _autoreset_mode(autoreset_mode)
        self._env_ids: list[str] = []
        self.render_mode = check_render_mode(render_mode)
        self.render_size = int(render_size)
        self._client = client
        self._server = server or client.any_server()
        make_key = client.keys.server_op(self._server, "make")
        try:
            for _ in range(int(num_envs)):
                reply = client.request(make_key, make_request(task, options, client))
                self._env_ids.append(check_env_id(reply["env_id"]))
        except BaseException:
            self.close()
            raise
        spec = reply["spec"]
        self.task = spec["task"]
        self.num_envs = len(self._env_ids)
        self.channels_last = bool(channels_last)
        self.single_observation_space = observation_space(spec["observation_space"], self.channels_last)
        self.single_action_space = space_from_wire(spec["action_space"])
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**self.metadata, "render_fps": 1.0 / float(spec["step_seconds"]),
                         "autoreset_mode": autoreset_mode}
        self.max_episode_steps = int(spec["max_episode_steps"])
        self._pending_seed = check_seed(seed)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        # Each sub-env's latest observation (wire form), for resets of some sub-envs only.
        self._last_obs: list[dict | None] = [None] * self.num_envs
        self._closed_ids = False
        self._pid = os.getpid()

    @property
    def env_ids(self) -> list[str]:
        """The instances' ids on the server (128-bit random handles, 32 hex digits each)."""
        return list(self._env_ids)

    @property
    def server(self) -> str:
        return self._server

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """Resets every sub-env, or with `options={"reset_mask": mask}` (a bool array of num_envs)
        only the masked ones; the others keep their current observation. No other option exists:
        any other key raises ValueError."""
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        check_no_options(options)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must be a bool array of shape ({self.num_envs},), got {mask.dtype} {mask.shape}")
            if not mask.all() and any(self._last_obs[i] is None for i in np.flatnonzero(~mask)):
                raise ValueError("reset_mask leaves out sub-envs that were never reset: reset them all first")
        if seed is None and self._pending_seed is not None:
            seed, self._pending_seed = self._pending_seed, None
        if seed is None or isinstance(seed, (int, np.integer)):
            super().reset(seed=None if seed is None else int(seed))
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} envs")
        chosen = [i for i in range(self.num_envs) if mask[i]]
        items = [{"env_id": self._env_ids[i], "op": "reset", "seed": check_seed(seeds[i])} for i in chosen]
        results = self._batch(items) if items else []
        infos: dict[str, Any] = {}
        for i, result in zip(chosen, results):
            self._autoreset[i] = False
            self._last_obs[i] = result["obs"]
            infos = self._add_info(infos, dict(result["info"]), i)
        return self._stack(self._observed()), infos

    def step(self, actions) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        same_step = self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        step = {"op": "step", "autoreset": True} if same_step else {"op": "step"}
        items = [
            {"env_id": env_id, "op": "reset"}
            if self._autoreset[i]
            else {"env_id": env_id, **step, "action": array_to_wire(actions[i])}
            for i, env_id in enumerate(self._env_ids)
        ]
        results = self._batch(items)
        rewards = np.array([float(r.get("reward", 0.0)) for r in results], dtype=np.float64)
        terminated = np.array([bool(r.get("terminated", False)) for r in results], dtype=bool)
        truncated = np.array([bool(r.get("truncated", False)) for r in results], dtype=bool)
        infos: dict[str, Any] = {}
        for i, result in enumerate(results):
            infos = self._add_info(infos, dict(result["info"]), i)
        ended = terminated | truncated
        self._last_obs = [r["obs"] for r in results]
        if same_step and ended.any():
            # Same-step autoreset: the server reset the ended sub-envs within their step item
            # (`autoreset`); their last observations and infos move to info["final_obs"] /
            # info["final_info"].
            final_obs = np.empty(self.num_envs, dtype=object)
            final_info = np.empty(self.num_envs, dtype=object)
            last = self._observed()
            for i in map(int, np.flatnonzero(ended)):
                final_obs[i] = observation(last[i], self.single_observation_space, self.channels_last)
                final_info[i] = dict(results[i]["info"])
                self._last_obs[i] = results[i]["reset"]["obs"]
            infos["final_obs"], infos["final_info"] = final_obs, final_info
            infos["_final_obs"] = infos["_final_info"] = ended.copy()
            self._autoreset[:] = False
        else:
            self._autoreset = ended
        return self._stack(self._observed()), rewards, terminated, truncated, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn("FowmVectorEnv.render() without a render_mode: pass render_mode='rgb_array' to fowm.make_vec")
            return None
        frames = []
        for env_id in self._env_ids:
            reply = self._client.request(self._client.keys.env_op(self._server, env_id, "render"), {"size": self.render_size})
            frames.append(np.moveaxis(array_from_wire(reply["rgb"]), 0, -1))
        return tuple(frames)

    def close_extras(self, **kwargs) -> None:
        """Releases every instance on the server."""
        ids, self._env_ids = self._env_ids, []
        for env_id in ids:
            try:
                self._client.request(self._client.keys.env_op(self._server, env_id, "close"), {})
            except errors.FowmError:
                pass  # already gone (idle-reaped, or the server stopped)

    def __enter__(self) -> FowmVectorEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        if getattr(self, "_pid", None) != os.getpid():
            return  # a forked child's copy: the instances are the parent's
        for env_id in getattr(self, "_env_ids", []):
            try:
                self._client.send(self._client.keys.env_op(self._server, env_id, "close"), {})
            except Exception:
                pass

    def _batch(self, items: list[dict]) -> list[dict]:
        replies: list[dict] = []
        for i, result in enumerate(self._client.batch(self._server, items)):
            if isinstance(result, errors.ServerError):
                raise type(result)(f"sub-env {i} (env {self._env_ids[i]}): {result.message}", code=result.code)
            replies.append(result)
        return replies

    def _observed(self) -> list[dict]:
        """Every sub-env's last observation (each has one once reset checked it)."""
        observed = [obs for obs in self._last_obs if obs is not None]
        assert len(observed) == self.num_envs, "a sub-env was never reset"
        return observed

    def _stack(self, wires: list[dict]) -> Any:
        """One batched observation (a copy: the sub-envs' arrays, read in place, are stacked)."""
        channels_last = self.channels_last
        if isinstance(self.single_observation_space, gym.spaces.Dict):
            singles = [{name: array_view(a, channels_last) for name, a in w.items()} for w in wires]
            return {key: np.stack([s[key] for s in singles]) for key in self.single_observation_space.spaces}
        return np.stack([_only_view(w, channels_last) for w in wires])


def _only_view(wire: dict, channels_last: bool) -> np.ndarray:
    (a,) = wire.values()
    return array_view(a, channels_last)


def _autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """gymnasium's AutoresetMode from itself, its value ("SameStep") or its name ("same_step")."""
    chosen: AutoresetMode | None
    if isinstance(mode, AutoresetMode):
        chosen = mode
    else:
        by_name = {m.name.lower(): m for m in AutoresetMode}
        chosen = by_name.get(str(mode).lower()) or next((m for m in AutoresetMode if m.value == mode), None)
    if chosen not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        raise ValueError(f"autoreset_mode must be next_step or same_step, got {mode!r}")
    return chosen


def make_vec(
    task: str,
    num_envs: int,
    *,
    seed: int | None = None,
    render_mode: str | None = None,
    render_size: int = DEFAULT_RENDER_SIZE,
    server: str | None = None,
    max_episode_steps: int | None = None,
    autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    channels_last: bool = False,
    **kwargs,
) -> FowmVectorEnv:
    """A gymnasium VectorEnv of `num_envs` instances of `task` on one server; the keyword arguments
    are those of `fowm.make`. `reset(seed=s)` seeds sub-env i with s + i. `max_episode_steps`
    (what `gymnasium.make_vec` passes from the registration) may not be below the envs' own limit:
    the sub-envs truncate their episodes themselves. `autoreset_mode` is gymnasium's: next_step
    (the default) or same_step (ended sub-envs reset in the same step, their last observations in
    info["final_obs"])."""
    kwargs.setdefault("image_size", native_image_size(task))
    client, options = prepare(**kwargs)
    envs = FowmVectorEnv(client, task, num_envs, server=server, options=options, seed=seed, render_mode=render_mode,
                         render_size=render_size, autoreset_mode=autoreset_mode, channels_last=channels_last)
    own = envs.max_episode_steps
    if max_episode_steps is not None and int(max_episode_steps) < own:
        envs.close()
        raise ValueError(
            f"max_episode_steps={max_episode_steps} is below {task}'s own limit of {own}: vector envs truncate at the "
            "envs' limit; use gymnasium.make (its TimeLimit) for shorter episodes"
        )
    return envs
