"""The embedded default server: what `connect=None` means.

`fowm.make(task)` without `connect` always starts a fowm-server of this process's own (once, shared
by every env made this way) and stops it when the process exits. It never uses whatever answers on
the shared well-known endpoint tcp/127.0.0.1:7447: any local user could listen there first and pose
as the server.

The embedded server listens on a Unix socket (zenoh endpoint `unixsock-stream/DIR/fowm.sock`) in a
fresh private directory made by `tempfile.mkdtemp()` (mode 0700: only this user can reach the
socket), in a random namespace of its own; stopping it deletes that directory. On a platform
without Unix sockets it falls back to a random free loopback tcp port (which other local users
can reach) and warns so.

Fork-safe: a forked child (e.g. a `gymnasium.vector.AsyncVectorEnv` worker) uses its parent's
embedded server, which stays the parent's: the child never stops it or deletes its directory.
"""

from __future__ import annotations

import atexit
import os
import secrets
import threading
import warnings

from .local_server import LocalServer, unix_sockets_supported

_lock = threading.Lock()
_embedded: LocalServer | None = None
# The process that started `_embedded` (a forked child only borrows it).
_embedded_pid: int | None = None
_atexit_registered = False


def _after_fork_in_child() -> None:
    global _lock
    _lock = threading.Lock()  # the parent may have held it while forking


os.register_at_fork(after_in_child=_after_fork_in_child)


def default_server() -> tuple[str, str]:
    """The (endpoint, namespace) of this process's embedded server, starting it if needed."""
    global _embedded, _embedded_pid, _atexit_registered
    with _lock:
        if _embedded is not None and _embedded_pid != os.getpid():
            return _embedded.endpoint, _embedded.namespace  # the parent's, still serving it
        if _embedded is not None and _embedded.running:
            return _embedded.endpoint, _embedded.namespace
        if _embedded is not None:
            _embedded.stop()  # it died: remove its socket directory before starting another
        namespace = f"embedded/{secrets.token_hex(8)}"
        if unix_sockets_supported():
            _embedded = LocalServer(namespace=namespace, unix_socket=True)
        else:
            warnings.warn(
                "this platform has no Unix sockets: the embedded fowm-server listens on a random loopback tcp port, "
                "which other local users can reach", RuntimeWarning, stacklevel=3,
            )
            _embedded = LocalServer(namespace=namespace)
        _embedded_pid = os.getpid()
        if not _atexit_registered:
            atexit.register(stop_embedded)
            _atexit_registered = True
        return _embedded.endpoint, _embedded.namespace


def embedded_server() -> LocalServer | None:
    """The server this process started for `connect=None`, if it did."""
    return _embedded


def stop_embedded() -> None:
    """Stops the embedded server now and deletes its socket directory (it is also stopped at exit)."""
    global _embedded
    with _lock:
        if _embedded is not None and _embedded_pid == os.getpid():
            _embedded.stop()
            _embedded = None
