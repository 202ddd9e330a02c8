"""Exceptions: one per server error code, plus timeouts and unreachable servers."""

from __future__ import annotations

import builtins


class FowmError(Exception):
    """Base class of every fowm error."""


class ServerError(FowmError):
    """An error reply from a server: `code` is the wire code, `message` the server's words."""

    code = "internal"

    def __init__(self, message: str, code: str | None = None):
        super().__init__(f"{code or self.code}: {message}")
        self.message = message
        if code is not None:
            self.code = code


class BadRequest(ServerError):
    code = "bad_request"


class UnknownTask(ServerError):
    code = "unknown_task"


class UnknownEnv(ServerError):
    code = "unknown_env"


class InvalidAction(ServerError):
    code = "invalid_action"


class EpisodeOver(ServerError):
    code = "episode_over"


class TooManyEnvs(ServerError):
    code = "too_many_envs"


class TooLarge(ServerError):
    code = "too_large"


class Busy(ServerError):
    """The env's queue, or this client's share of the server's queued work, is full: retry later."""

    code = "busy"


class SimulationUnstable(ServerError):
    """The physics diverged: the episode ended; reset the env."""

    code = "simulation_unstable"


class RobotError(ServerError):
    """The robot's controller failed, its connection broke, or a safety stop ended the episode: the
    arm is stopped; reset the env."""

    code = "robot_error"


class InternalError(ServerError):
    code = "internal"


class Timeout(FowmError, builtins.TimeoutError):
    """No reply came within the timeout."""


class Unavailable(FowmError, ConnectionError):
    """No server is reachable, or the transport failed."""


class ServerTimeout(ServerError, Timeout):
    """The server dropped work still queued when the request's timeout had passed."""

    code = "timeout"


class ServerUnavailable(ServerError, Unavailable):
    """The server is shutting down."""

    code = "unavailable"


_BY_CODE = {
    cls.code: cls
    for cls in (
        BadRequest, UnknownTask, UnknownEnv, InvalidAction, EpisodeOver, TooManyEnvs, TooLarge, Busy, SimulationUnstable,
        RobotError, InternalError, ServerTimeout, ServerUnavailable,
    )
}


def error_from_reply(body: object) -> ServerError:
    """The exception for an error reply body {code, message}."""
    if not isinstance(body, dict) or "code" not in body:
        return InternalError(f"undecodable error reply: {body!r}")
    code, message = str(body["code"]), str(body.get("message", ""))
    cls = _BY_CODE.get(code, ServerError)
    return cls(message, code=code)
