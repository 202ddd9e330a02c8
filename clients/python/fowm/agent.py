"""`fowm.AgentClient`: a Python program that owns the robot loop asks a running agent service
(`fowm-agent serve`) for actions and reports what happened, while the agent keeps learning."""

from __future__ import annotations

from typing import Any

import numpy as np

from .client import DEFAULT_TIMEOUT, Client
from .env import FowmEnv, make
from .protocol import DEFAULT_NAMESPACE, array_from_wire, array_to_wire

DEFAULT_AGENT_ENDPOINT = "tcp/127.0.0.1:7448"

# The make options an agent's loop must share with its training (`status()["env"]`).
CONTRACT = ("obs", "image_size", "action_repeat", "frame_stack")


def _trained_options(status: dict) -> dict:
    """The make options of `status()["env"]` that the loop's env must share."""
    return {name: status["env"][name] for name in CONTRACT}


def obs_to_wire(obs: Any) -> dict:
    """An observation as the wire carries it: a dict of arrays stays one; a single array is `rgb`
    if it is a uint8 image, else `state`."""
    if isinstance(obs, dict):
        return {name: array_to_wire(np.asarray(value)) for name, value in obs.items()}
    array = np.asarray(obs)
    name = "rgb" if array.dtype == np.uint8 and array.ndim == 3 else "state"
    if name == "state":
        array = array.astype(np.float32, copy=False)
    return {name: array_to_wire(array)}


class AgentClient:
    """A connection to the agent service `name` (`fowm-agent serve --name NAME`), reached at
    `connect`. The agent keeps one episode and planner state per client: what this client observes
    goes into its own episodes. `observe` and `save` need the agent's learner: `signing_key`, the seed
    of the secret key file whose public key is the agent's `--learner-key-file`
    (`fowm.client.read_signing_key`), or `key`, the 32 hex digits of a secret learner key file; `act`
    and `status` need none."""

    def __init__(self, connect: str = DEFAULT_AGENT_ENDPOINT, *, name: str = "agent", namespace: str = DEFAULT_NAMESPACE,
                 timeout: float = DEFAULT_TIMEOUT, zenoh_config: str | None = None, key: str | None = None,
                 signing_key: bytes | None = None):
        self._client = Client(connect, namespace, timeout, zenoh_config, key=key, signing_key=signing_key)
        self.name = name

    def _request(self, op: str, body: dict) -> Any:
        return self._client.request(self._client.keys.agent_op(self.name, op), body)

    def act(self, obs: Any, *, t0: bool = False, eval: bool = False) -> np.ndarray:
        """The agent's action for `obs` (float32). `t0` marks an episode's first step; `eval` acts
        without exploration noise."""
        # `owner`: this client's session, so that the agent forgets its state once it is gone.
        body = {"obs": obs_to_wire(obs), "t0": bool(t0), "eval": bool(eval), "owner": self._client.id}
        reply = self._request("act", body)
        return np.array(array_from_wire(reply["action"]), dtype=np.float32)

    def observe(self, *, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool, truncated: bool,
                success: bool = False) -> dict:
        """Reports one transition of this client's episode (the episode ends with `terminated` or
        `truncated`); returns the agent's step and episode totals."""
        body = {
            "obs": obs_to_wire(obs),
            "action": array_to_wire(np.asarray(action, dtype=np.float32).reshape(-1)),
            "reward": float(reward),
            "next_obs": obs_to_wire(next_obs),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "success": bool(success),
        }
        return dict(self._request("observe", body))

    def status(self) -> dict:
        """Steps, episodes, updates, pending updates (how far learning lags the data), the recent
        success rate and the last losses; and the loop's contract: `task`, `env` (the make options
        it was trained with: obs, image_size, action_repeat, frame_stack), `observations` (each
        field's dtype and shape) and `max_episode_steps`."""
        return dict(self._request("status", {}))

    def make_env(self, **kwargs) -> FowmEnv:
        """An env of the agent's task made as the agent was trained (its observation mode, image size,
        action repeat and frame stack): the env its loop must step. `kwargs` go to `fowm.make`
        (`connect`, `seed`, `robot`, ...); one that contradicts the agent's options is a ValueError."""
        status = self.status()
        trained = _trained_options(status)
        contradicted = {name: value for name, value in kwargs.items() if name in trained and value != trained[name]}
        if contradicted:
            raise ValueError(f"the agent was trained with {trained}; {contradicted} would step it at another setting")
        return make(status["task"], **{**kwargs, **trained})

    def check_env(self, env: Any) -> None:
        """Raises ValueError when `env` (a `fowm.make` env, wrapped or not) is not the agent's task made
        with the options the agent was trained with: acting in it would run at another control rate or
        see other observations."""
        status = self.status()
        made = getattr(env.unwrapped, "make_options", None)
        task = getattr(env.unwrapped, "task", None)
        if made is None or task is None:
            raise ValueError(f"{env!r} is not a fowm env: make it with AgentClient.make_env")
        trained = _trained_options(status)
        here = {name: made.get(name) for name in CONTRACT}
        if task != status["task"] or here != trained:
            raise ValueError(f"the agent was trained on {status['task']} with {trained}; this env is {task} with "
                             f"{here}: make it with AgentClient.make_env")

    def save(self) -> str:
        """Has a learning agent write a new checkpoint now (`served-UPDATES.safetensors` in its run
        folder, beside the one it was started from, which it keeps); returns its path. An agent that
        does not learn writes nothing and returns the checkpoint it serves."""
        return str(self._request("save", {})["path"])

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> AgentClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
