"""stable-baselines3: fowm vector envs as an SB3 `VecEnv`, stepped in one batched round trip.

    from stable_baselines3 import SAC
    from fowm.sb3 import make_sb3_vec
    envs = make_sb3_vec("xarm/reach", 8)           # 8 instances on one server
    SAC("MlpPolicy", envs).learn(10_000)

Needs `stable-baselines3` (not a dependency of fowm). SB3's conventions hold: ended sub-envs reset
within the step that ended them, their last observation in `infos[i]["terminal_observation"]`, and
`infos[i]["TimeLimit.truncated"]` says the episode was cut by the time limit, not terminated.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from .vector import FowmVectorEnv, make_vec

# Keys of the gymnasium vector info that are not per-sub-env step info.
_VECTOR_ONLY = {"final_obs", "final_info"}


class Sb3VecEnv(VecEnv):
    """An SB3 VecEnv over a `FowmVectorEnv` made with `autoreset_mode="same_step"` (see
    `make_sb3_vec`): `step_async` sends nothing, `step_wait` makes the one batched step."""

    def __init__(self, envs: FowmVectorEnv):
        if envs.metadata["autoreset_mode"] != AutoresetMode.SAME_STEP:
            raise ValueError("Sb3VecEnv needs a FowmVectorEnv made with autoreset_mode='same_step' (use make_sb3_vec)")
        self.envs = envs
        self.render_mode = envs.render_mode
        super().__init__(envs.num_envs, envs.single_observation_space, envs.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> Any:
        seeds = [None if s is None else int(s) for s in self._seeds]
        seed: Any = None if all(s is None for s in seeds) else seeds
        obs, infos = self.envs.reset(seed=seed)
        self.reset_infos = self._split_info(infos)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait without step_async")
        actions, self._actions = self._actions, None
        obs, rewards, terminated, truncated, infos = self.envs.step(actions)
        per_env = self._split_info(infos)
        dones = terminated | truncated
        for i in np.flatnonzero(dones):
            final = dict(infos["final_info"][i])
            final["terminal_observation"] = infos["final_obs"][i]
            final["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            per_env[i] = final
        return obs, rewards.astype(np.float32), dones, per_env

    def close(self) -> None:
        self.envs.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.envs.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.envs, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"the sub-envs run on a server: their attribute {attr_name!r} cannot be set from here")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        raise AttributeError(f"the sub-envs run on a server: their method {method_name!r} cannot be called from here")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _split_info(self, infos: dict) -> list[dict]:
        """gymnasium's vector info (arrays and `_key` masks) as SB3's list of per-env dicts."""
        per_env: list[dict] = [{} for _ in range(self.num_envs)]
        for key, values in infos.items():
            if key.startswith("_") or key in _VECTOR_ONLY:
                continue
            mask = infos.get(f"_{key}", np.ones(self.num_envs, dtype=bool))
            for i in np.flatnonzero(mask):
                value = values[i]
                per_env[i][key] = value.item() if isinstance(value, np.generic) else value
        return per_env


def make_sb3_vec(task: str, num_envs: int, **kwargs) -> Sb3VecEnv:
    """An SB3 VecEnv of `num_envs` instances of `task` on one server; keyword arguments are those
    of `fowm.make_vec` (autoreset is SB3's: same-step)."""
    if "autoreset_mode" in kwargs:
        raise ValueError("make_sb3_vec sets autoreset_mode itself (SB3 resets ended sub-envs in the same step)")
    return Sb3VecEnv(make_vec(task, num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs))
