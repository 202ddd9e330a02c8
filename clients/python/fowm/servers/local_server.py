"""`LocalServer`: a fowm-server child process on this machine, started and stopped from Python."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import threading
import uuid
from pathlib import Path

READY_TIMEOUT = 60.0


def find_binary(name: str) -> Path:
    """A fowm binary (`fowm-server`, `fowm-agent`): $FOWM_SERVER_BIN / $FOWM_AGENT_BIN, else the
    repository's release build, else PATH."""
    variable = name.upper().replace("-", "_") + "_BIN"
    explicit = os.environ.get(variable)
    if explicit:
        return Path(explicit)
    repo_build = Path(__file__).resolve().parents[4] / "target" / "release" / name
    if repo_build.exists():
        return repo_build
    on_path = shutil.which(name)
    if on_path:
        return Path(on_path)
    raise FileNotFoundError(
        f"{name} not found: set {variable}, put it on PATH, or build it (`make build` in the repository)"
    )


def find_server_binary() -> Path:
    """The fowm-server binary (see `find_binary`)."""
    return find_binary("fowm-server")


def free_loopback_endpoint() -> str:
    """A tcp endpoint on 127.0.0.1 whose port was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def unix_sockets_supported() -> bool:
    """Whether this platform has Unix domain sockets (zenoh's `unixsock-stream` transport)."""
    return hasattr(socket, "AF_UNIX") and os.name == "posix"


def private_socket_dir() -> str:
    """A fresh directory only this user can enter (mode 0700), for a server's Unix socket."""
    path = tempfile.mkdtemp(prefix="fowm-")
    if len(path) > 80:  # a socket path must fit sun_path (about 104 bytes)
        os.rmdir(path)
        path = tempfile.mkdtemp(prefix="fowm-", dir="/tmp")
    os.chmod(path, 0o700)
    return path


class LocalServer:
    """Runs fowm-server as a child process until `stop()` (or the end of a `with` block).

    With no arguments it listens on a free loopback port in a fresh namespace of its own; with
    `unix_socket=True` (and no `endpoint`) it listens instead on a Unix socket
    (`unixsock-stream/DIR/fowm.sock`) in a fresh private directory (mode 0700, so only this user can
    connect), which `stop()` deletes. `args` are more fowm-server flags (e.g. `["--max-envs", "4"]`).
    """

    def __init__(self, endpoint: str | None = None, namespace: str | None = None, name: str | None = None,
                 binary: Path | None = None, log: str = "warn", args: list[str] | None = None,
                 unix_socket: bool = False):
        binary = binary or find_server_binary()
        self.socket_dir: str | None = None
        if endpoint is None and unix_socket:
            self.socket_dir = private_socket_dir()
            endpoint = f"unixsock-stream/{os.path.join(self.socket_dir, 'fowm.sock')}"
        self.endpoint = endpoint or free_loopback_endpoint()
        self.namespace = namespace or f"local/{uuid.uuid4().hex[:12]}"
        self.name = name or f"local-{uuid.uuid4().hex[:8]}"
        try:
            self.proc = subprocess.Popen(
                [str(binary), "--listen", self.endpoint, "--namespace", self.namespace, "--name", self.name, *(args or [])],
                stdout=subprocess.PIPE,
                text=True,
                env={**os.environ, "FOWM_LOG": os.environ.get("FOWM_LOG", log)},
            )
        except BaseException:
            self._remove_socket_dir()
            raise
        ready = threading.Event()

        def watch_stdout():
            for line in self.proc.stdout:
                if " ready " in line:
                    ready.set()

        threading.Thread(target=watch_stdout, daemon=True).start()
        if not ready.wait(READY_TIMEOUT):
            self.stop()
            raise RuntimeError(f"fowm-server at {self.endpoint} did not become ready within {READY_TIMEOUT:g} s")

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, kill: bool = False) -> None:
        """Stops the server: SIGTERM (a clean shutdown) or, with `kill`, SIGKILL."""
        if self.running:
            self.proc.kill() if kill else self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._remove_socket_dir()

    def _remove_socket_dir(self) -> None:
        if self.socket_dir is not None:
            shutil.rmtree(self.socket_dir, ignore_errors=True)

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class LocalTwin:
    """Runs `fowm-server twin` (the xArm controller twin) as a child process until `stop()`.

    With `free_ports=True` (the default) every port is a free one, read back from the twin's ready
    line into `command_port`, `report_port`, `rich_port` and `side_port`; with `free_ports=False`
    the twin takes the controller's own ports (502, 30001, 30002) and the side channel's 30010, where
    the `real/xarm7-*` tasks look for it by default. `args` are more `fowm-server twin` flags.
    """

    def __init__(self, scene: str = "reach", speed: float = 1.0, free_ports: bool = True,
                 binary: Path | None = None, args: list[str] | None = None):
        import re

        binary = binary or find_server_binary()
        ports = ["--port", "0", "--report-port", "0", "--rich-port", "0", "--side-port", "0"] if free_ports else []
        self.proc = subprocess.Popen(
            [str(binary), "twin", "--scene", scene, "--speed", str(speed), *ports, *(args or [])],
            stdout=subprocess.PIPE, text=True,
        )
        assert self.proc.stdout is not None  # stdout=PIPE
        line = self.proc.stdout.readline()
        found = re.findall(r":(\d+)", line)
        if " ready " not in line or len(found) != 4:
            self.stop()
            raise RuntimeError(f"fowm-server twin did not start: {line.strip() or 'no output'}")
        self.command_port, self.report_port, self.rich_port, self.side_port = map(int, found)

    @property
    def controller(self) -> str:
        """The `controller` make option that reaches this twin."""
        return f"127.0.0.1:{self.command_port}"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> LocalTwin:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
