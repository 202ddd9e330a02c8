"""Fixtures: a real fowm-server process on a free loopback port, in a namespace of its own."""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SERVER_BINARY = Path(os.environ.get("FOWM_SERVER_BIN", ROOT / "target" / "release" / "fowm-server"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    def __init__(self):
        if not SERVER_BINARY.exists():
            raise RuntimeError(f"{SERVER_BINARY} is missing: run `cargo build --release --workspace` first")
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.namespace = f"pytest/{uuid.uuid4().hex[:12]}"
        self.name = f"py{free_port()}"
        self.proc = subprocess.Popen(
            [str(SERVER_BINARY), "--listen", self.endpoint, "--namespace", self.namespace, "--name", self.name],
            stdout=subprocess.PIPE,
            text=True,
        )
        ready = threading.Event()

        def watch():
            for line in self.proc.stdout:
                if " ready " in line:
                    ready.set()

        threading.Thread(target=watch, daemon=True).start()
        if not ready.wait(60):
            self.stop()
            raise RuntimeError("fowm-server did not print its ready line within 60 s")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def server():
    proc = ServerProcess()
    yield proc
    proc.stop()


@pytest.fixture
def fresh_server():
    proc = ServerProcess()
    yield proc
    proc.stop()
