"""`FowmVectorEnv`: a gymnasium VectorEnv of instances on one server, stepped in one round trip
per call (the server's `batch` query); `fowm.make_vec` creates one."""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import errors
from .client import Client
from .env import (
    DEFAULT_RENDER_SIZE, RENDER_MODES, check_no_options, check_render_mode, check_seed, make_request, native_image_size,
    observation, prepare,
)
from .protocol import array_from_wire, array_to_wire, check_env_id, space_from_wire


class FowmVectorEnv(gym.vector.VectorEnv):
    """`num_envs` instances of one task on one server, with gymnasium 1.x next-step autoreset: the
    step after an episode ends resets that sub-env (its action is ignored) and reports reward 0,
    not terminated, not truncated, and the reset's observation and info."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": list(RENDER_MODES), "render_fps": 12.5}

    def __init__(self, client: Client, task: str, num_envs: int, server: str | None = None, options: dict | None = None,
                 seed: int | None = None, render_mode: str | None = None, render_size: int = DEFAULT_RENDER_SIZE):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs!r}")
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
        self.single_observation_space = space_from_wire(spec["observation_space"])
        self.single_action_space = space_from_wire(spec["action_space"])
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**self.metadata, "render_fps": 1.0 / float(spec["step_seconds"])}
        self.max_episode_steps = int(spec["max_episode_steps"])
        self._pending_seed = check_seed(seed)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._closed_ids = False

    @property
    def env_ids(self) -> list[str]:
        """The instances' ids on the server (128-bit random handles, 32 hex digits each)."""
        return list(self._env_ids)

    @property
    def server(self) -> str:
        return self._server

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None) -> tuple[Any, dict]:
        check_no_options(options)
        if seed is None and self._pending_seed is not None:
            seed, self._pending_seed = self._pending_seed, None
        if seed is None or isinstance(seed, (int, np.integer)):
            super().reset(seed=None if seed is None else int(seed))
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} envs")
        items = [{"env_id": env_id, "op": "reset", "seed": check_seed(s)} for env_id, s in zip(self._env_ids, seeds)]
        results = self._batch(items)
        self._autoreset[:] = False
        infos: dict[str, Any] = {}
        for i, result in enumerate(results):
            infos = self._add_info(infos, dict(result["info"]), i)
        return self._stack([result["obs"] for result in results]), infos

    def step(self, actions) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        items = [
            {"env_id": env_id, "op": "reset"} if self._autoreset[i] else {"env_id": env_id, "op": "step", "action": array_to_wire(actions[i])}
            for i, env_id in enumerate(self._env_ids)
        ]
        results = self._batch(items)
        rewards = np.array([float(r.get("reward", 0.0)) for r in results], dtype=np.float64)
        terminated = np.array([bool(r.get("terminated", False)) for r in results], dtype=bool)
        truncated = np.array([bool(r.get("truncated", False)) for r in results], dtype=bool)
        infos: dict[str, Any] = {}
        for i, result in enumerate(results):
            infos = self._add_info(infos, dict(result["info"]), i)
        self._autoreset = terminated | truncated
        return self._stack([r["obs"] for r in results]), rewards, terminated, truncated, infos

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

    def __enter__(self) -> "FowmVectorEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        for env_id in getattr(self, "_env_ids", []):
            try:
                self._client.send(self._client.keys.env_op(self._server, env_id, "close"), {})
            except Exception:
                pass

    def _batch(self, items: list[dict]) -> list[dict]:
        results = self._client.batch(self._server, items)
        for i, result in enumerate(results):
            if isinstance(result, errors.ServerError):
                raise type(result)(f"sub-env {i} (env {self._env_ids[i]}): {result.message}", code=result.code)
        return results

    def _stack(self, wires: list[dict]) -> Any:
        """One batched observation (a copy: the sub-envs' arrays are stacked)."""
        singles = [observation(w, self.single_observation_space) for w in wires]
        if isinstance(self.single_observation_space, gym.spaces.Dict):
            return {key: np.stack([s[key] for s in singles]) for key in self.single_observation_space.spaces}
        return np.stack(singles)


def make_vec(
    task: str,
    num_envs: int,
    *,
    seed: int | None = None,
    render_mode: str | None = None,
    render_size: int = DEFAULT_RENDER_SIZE,
    server: str | None = None,
    max_episode_steps: int | None = None,
    **kwargs,
) -> FowmVectorEnv:
    """A gymnasium VectorEnv of `num_envs` instances of `task` on one server; the keyword arguments
    are those of `fowm.make`. `reset(seed=s)` seeds sub-env i with s + i. `max_episode_steps`
    (what `gymnasium.make_vec` passes from the registration) may not be below the envs' own limit:
    the sub-envs truncate their episodes themselves."""
    kwargs.setdefault("image_size", native_image_size(task))
    client, options = prepare(**kwargs)
    envs = FowmVectorEnv(client, task, num_envs, server=server, options=options, seed=seed, render_mode=render_mode,
                         render_size=render_size)
    own = envs.max_episode_steps
    if max_episode_steps is not None and int(max_episode_steps) < own:
        envs.close()
        raise ValueError(
            f"max_episode_steps={max_episode_steps} is below {task}'s own limit of {own}: vector envs truncate at the "
            "envs' limit; use gymnasium.make (its TimeLimit) for shorter episodes"
        )
    return envs
