"""fowm: gymnasium environments served by fowm-server over eclipse-zenoh.

    import fowm
    env = fowm.make("xarm/reach")            # on a server started for this process (a private Unix socket)
    obs, info = env.reset(seed=0)
    envs = fowm.make_vec("xarm/push", 8)     # 8 instances stepped in one round trip
    env = gymnasium.make("fowm/XarmPushSphereBright-v0", obs="rgb")
    server = fowm.serve(lambda: gymnasium.make("Pendulum-v1"), listen="tcp/127.0.0.1:7447")  # any gymnasium env, served
"""

from .agent import AgentClient
from .client import DEFAULT_ENDPOINT, DEFAULT_TIMEOUT, Client
from .env import FowmEnv, make
from .errors import (
    BadRequest,
    Busy,
    EpisodeOver,
    FowmError,
    InternalError,
    InvalidAction,
    RobotError,
    ServerError,
    SimulationUnstable,
    Timeout,
    TooLarge,
    TooManyEnvs,
    Unavailable,
    UnknownEnv,
    UnknownTask,
)
from .registration import TASKS, gym_id, register_all
from .servers.local_server import LocalServer, LocalTwin
from .vector import FowmVectorEnv, make_vec

register_all()


def __getattr__(name: str):
    # fowm.serve and fowm.EnvServer load fowm.servers.gym_server on first use (so that `python -m
    # fowm.servers.gym_server` runs a module the package has not imported yet).
    if name in ("serve", "EnvServer"):
        from .servers import gym_server

        return getattr(gym_server, name)
    raise AttributeError(f"module 'fowm' has no attribute {name!r}")


__all__ = [
    "AgentClient",
    "BadRequest",
    "Busy",
    "Client",
    "DEFAULT_ENDPOINT",
    "DEFAULT_TIMEOUT",
    "EnvServer",
    "EpisodeOver",
    "FowmEnv",
    "FowmError",
    "FowmVectorEnv",
    "InternalError",
    "InvalidAction",
    "LocalServer",
    "LocalTwin",
    "RobotError",
    "ServerError",
    "SimulationUnstable",
    "TASKS",
    "Timeout",
    "TooLarge",
    "TooManyEnvs",
    "Unavailable",
    "UnknownEnv",
    "UnknownTask",
    "gym_id",
    "make",
    "make_vec",
    "serve",
]
__version__ = "0.1.0"
