"""`LocalServer`: a fowm-server child process on this machine, started and stopped from Python."""

from __future__ import annotations

import collections
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

READY_TIMEOUT = 60.0
PORT_TRIES = 5

T = TypeVar("T")

# The binaries the server wheel (`fowm-server`, server/wheel) installs.
SERVER_WHEEL_BINARIES = ("fowm-server", "fowm-data")


def find_binary(name: str) -> Path:
    """A fowm binary (`fowm-server`, `fowm-data`, `fowm-agent`): $FOWM_SERVER_BIN (etc.), else the
    repository's release build, else the server wheel's (`pip install fowm-server`: fowm-server and
    fowm-data), else PATH."""
    variable = name.upper().replace("-", "_") + "_BIN"
    explicit = os.environ.get(variable)
    if explicit:
        return Path(explicit)
    repo_build = Path(__file__).resolve().parents[4] / "target" / "release" / name
    if repo_build.exists():
        return repo_build
    if name in SERVER_WHEEL_BINARIES:
        try:
            import fowm_server  # the server wheel, when installed

            return fowm_server.binary(name)
        except (ImportError, FileNotFoundError):
            pass
    on_path = shutil.which(name)
    if on_path:
        return Path(on_path)
    if name in SERVER_WHEEL_BINARIES:
        raise FileNotFoundError(
            f"{name} not found: install the server wheel (`pip install fowm-server`, the wheel `make wheels` "
            f"builds in the repository: target/wheels/fowm_server-*.whl), set {variable} or put it on PATH"
        )
    raise FileNotFoundError(
        f"{name} not found: set {variable}, put it on PATH, or build it (`make build` in the repository; the "
        f"agent has no wheel)"
    )


def find_server_binary() -> Path:
    """The fowm-server binary (see `find_binary`)."""
    return find_binary("fowm-server")


def free_loopback_endpoint() -> str:
    """A tcp endpoint on 127.0.0.1 whose port was free a moment ago (another process may take it
    first: listeners go through `on_a_free_port`)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def on_a_free_port(start: Callable[[str], T]) -> tuple[str, T]:
    """Runs `start` on a free loopback endpoint, and again on another while it fails because the
    port was taken in between (an error saying "Address already in use"); returns the endpoint and
    what `start` returned. Any other error is raised as it is."""
    for _ in range(PORT_TRIES):
        endpoint = free_loopback_endpoint()
        try:
            return endpoint, start(endpoint)
        except Exception as e:
            if "Address already in use" not in str(e):
                raise
    raise RuntimeError(f"{PORT_TRIES} free ports in a row were taken before they could be bound")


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


def spawn_ready(command: list[str], endpoint: str, environment: dict[str, str] | None = None,
                ready_line: str = " ready ", rest_of_stdout: bool = False) -> subprocess.Popen:
    """Starts `command --listen ENDPOINT` (fowm-server, `fowm-agent serve`, the gym server) and waits
    for a stdout line that contains `ready_line`; its stderr is passed on to ours. The rest of its stdout
    is read and dropped, or with `rest_of_stdout` left for the caller to read. Raises RuntimeError with the end of its stderr if
    it exits first."""
    what = f"{Path(command[0]).name} at {endpoint}"
    proc = subprocess.Popen([*command, "--listen", endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=environment)
    ready, ended = threading.Event(), threading.Event()
    tail: collections.deque[str] = collections.deque(maxlen=40)

    def watch_stdout():
        for line in proc.stdout:
            if ready_line in line:
                ready.set()
                if rest_of_stdout:
                    return
        ended.set()

    def pass_on_stderr():
        for line in proc.stderr:
            sys.stderr.write(line)
            tail.append(line)

    threading.Thread(target=watch_stdout, daemon=True).start()
    stderr_thread = threading.Thread(target=pass_on_stderr, daemon=True)
    stderr_thread.start()
    deadline = time.monotonic() + READY_TIMEOUT
    while not ready.wait(0.05):
        if ended.is_set() and not ready.is_set():
            status = proc.wait()
            stderr_thread.join(5)
            raise RuntimeError(f"{what} exited ({status}) before it was ready:\n" + "".join(tail))
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError(f"{what} did not become ready within {READY_TIMEOUT:g} s")
    return proc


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
        self.namespace = namespace or f"local/{uuid.uuid4().hex[:12]}"
        self.name = name or f"local-{uuid.uuid4().hex[:8]}"
        command = [str(binary), "--namespace", self.namespace, "--name", self.name, *(args or [])]
        environment = {**os.environ, "FOWM_LOG": os.environ.get("FOWM_LOG", log)}
        try:
            if endpoint is None:
                self.endpoint, self.proc = on_a_free_port(lambda e: spawn_ready(command, e, environment))
            else:
                self.endpoint, self.proc = endpoint, spawn_ready(command, endpoint, environment)
        except BaseException:
            self._remove_socket_dir()
            raise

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
    the twin takes the controller's own ports (502, 30001, 30002) and the side channel's 30010.
    The twin writes the robot config that serves it (its controller, side channel and token) to
    `robot_config`, a file only this user can read: a server given it (`LocalServer(args=
    ["--robot-config", twin.robot_config])`) drives this twin. `args` are more `fowm-server twin` flags.
    """

    def __init__(self, scene: str = "reach", speed: float = 1.0, free_ports: bool = True,
                 binary: Path | None = None, args: list[str] | None = None):
        import re

        binary = binary or find_server_binary()
        ports = ["--port", "0", "--report-port", "0", "--rich-port", "0", "--side-port", "0"] if free_ports else []
        self._dir = tempfile.mkdtemp(prefix="fowm-twin-")
        self.robot_config = os.path.join(self._dir, "twin.toml")
        self.proc = subprocess.Popen(
            [str(binary), "twin", "--scene", scene, "--speed", str(speed), *ports,
             "--robot-config-out", self.robot_config, *(args or [])],
            stdout=subprocess.PIPE, text=True,
        )
        assert self.proc.stdout is not None  # stdout=PIPE
        line = self.proc.stdout.readline()
        found = re.findall(r":(\d+)", line)
        token = re.search(r"token ([0-9a-f]+)", line)
        if " ready " not in line or len(found) != 4 or token is None:
            self.stop()
            raise RuntimeError(f"fowm-server twin did not start: {line.strip() or 'no output'}")
        self.command_port, self.report_port, self.rich_port, self.side_port = map(int, found)
        self.token = token.group(1)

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
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> LocalTwin:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
