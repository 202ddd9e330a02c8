"""Start a local fowm-server for a script and stop it at exit (shared by the demo and benchmarks)."""

from __future__ import annotations

import atexit
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SERVER_BINARY = ROOT / "target" / "release" / "fowm-server"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(namespace: str = "fowm") -> str:
    """Starts fowm-server on a free loopback port; returns its endpoint once it is ready."""
    if not SERVER_BINARY.exists():
        sys.exit(f"{SERVER_BINARY} is missing: run `make build` first")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(SERVER_BINARY), "--listen", endpoint, "--namespace", namespace],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "FOWM_LOG": os.environ.get("FOWM_LOG", "warn")},
    )
    atexit.register(lambda: (proc.terminate(), proc.wait()))
    ready = threading.Event()

    def watch():
        for line in proc.stdout:
            if " ready " in line:
                print(line.strip(), flush=True)
                ready.set()

    threading.Thread(target=watch, daemon=True).start()
    if not ready.wait(60):
        sys.exit("fowm-server did not start within 60 s")
    return endpoint
