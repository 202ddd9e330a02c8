"""fowm-server and fowm-data as installed by the server wheel: the binaries live in this package's
`bin/` folder (their run-time path finds the mujoco wheel's library beside this package), and the
`fowm-server` / `fowm-data` commands run them."""

from __future__ import annotations

import os
import sys
from pathlib import Path

BIN = Path(__file__).resolve().parent / "bin"


def binary(name: str) -> Path:
    """The installed binary `name` ("fowm-server" or "fowm-data")."""
    path = BIN / name
    if not path.is_file():
        raise FileNotFoundError(f"{path}: this fowm-server wheel holds no {name}")
    return path


def _run(name: str) -> None:
    os.execv(binary(name), [name, *sys.argv[1:]])


def fowm_server() -> None:
    _run("fowm-server")


def fowm_data() -> None:
    _run("fowm-data")
