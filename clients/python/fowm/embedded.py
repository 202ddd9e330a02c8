"""The embedded default server: what `connect=None` means.

`fowm.make(task)` without `connect` uses a fowm-server on the default local endpoint
(tcp/127.0.0.1:7447, namespace `fowm`) when one answers there. Otherwise it starts a fowm-server
for this process, on a free loopback port in a namespace of its own, shares it among every env
made this way, and stops it when the process exits.
"""

from __future__ import annotations

import atexit
import threading

from . import errors
from .client import DEFAULT_ENDPOINT, Client
from .local_server import LocalServer
from .protocol import DEFAULT_NAMESPACE

_lock = threading.Lock()
_embedded: LocalServer | None = None


def default_server(namespace: str = DEFAULT_NAMESPACE, timeout: float = 1.0) -> tuple[str, str]:
    """The (endpoint, namespace) of the default server, starting the embedded one if needed."""
    global _embedded
    with _lock:
        if _embedded is not None and _embedded.running:
            return _embedded.endpoint, _embedded.namespace
        if _answers(DEFAULT_ENDPOINT, namespace, min(timeout, 1.0)):
            return DEFAULT_ENDPOINT, namespace
        _embedded = LocalServer()
        atexit.register(stop_embedded)
        return _embedded.endpoint, _embedded.namespace


def embedded_server() -> LocalServer | None:
    """The server this process started for `connect=None`, if it did."""
    return _embedded


def stop_embedded() -> None:
    """Stops the embedded server now (it is also stopped at exit)."""
    global _embedded
    with _lock:
        if _embedded is not None:
            _embedded.stop()
            _embedded = None


def _answers(endpoint: str, namespace: str, timeout: float) -> bool:
    try:
        probe = Client(endpoint, namespace, timeout)
    except errors.Unavailable:
        return False
    try:
        return bool(probe.servers())
    finally:
        probe.close()
