"""fowm: gymnasium environments served by fowm-server over eclipse-zenoh.

    import fowm
    env = fowm.make("xarm/reach", connect="tcp/127.0.0.1:7447")
    obs, info = env.reset(seed=0)
"""

from .client import DEFAULT_ENDPOINT, Client
from .env import FowmEnv, make
from .local_server import LocalServer
from .errors import (
    BadRequest,
    EpisodeOver,
    FowmError,
    InternalError,
    InvalidAction,
    ServerError,
    Timeout,
    Unavailable,
    UnknownEnv,
    UnknownTask,
)

__all__ = [
    "BadRequest", "Client", "DEFAULT_ENDPOINT", "EpisodeOver", "FowmEnv", "FowmError", "InternalError",
    "InvalidAction", "LocalServer", "ServerError", "Timeout", "Unavailable", "UnknownEnv", "UnknownTask", "make",
]
__version__ = "0.1.0"
