"""`fowm.AgentClient`: a Python program that owns the robot loop asks a running agent service
(`fowm-agent serve`) for actions and reports what happened, while the agent keeps learning."""

from __future__ import annotations

from typing import Any

import numpy as np

from .client import DEFAULT_TIMEOUT, Client
from .protocol import DEFAULT_NAMESPACE, array_from_wire, array_to_wire

DEFAULT_AGENT_ENDPOINT = "tcp/127.0.0.1:7448"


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
        success rate and the last losses."""
        return dict(self._request("status", {}))

    def save(self) -> str:
        """Has the agent write a checkpoint now (into its own run folder); returns its path."""
        return str(self._request("save", {})["path"])

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> AgentClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
