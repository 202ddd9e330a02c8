"""Fixtures: a real fowm-server process on a free loopback port, in a namespace of its own."""

from __future__ import annotations

import subprocess

import pytest

from fowm import LocalServer
from fowm.servers.local_server import find_binary


@pytest.fixture(scope="module")
def server():
    with LocalServer() as proc:
        yield proc


@pytest.fixture
def fresh_server():
    with LocalServer() as proc:
        yield proc


@pytest.fixture(scope="session")
def reach(tmp_path_factory):
    """A small dataset of ours: 3 episodes of xarm/reach by the Rust collector (noisy scripted
    expert), rgb (32-pixel images) and state."""
    out = tmp_path_factory.mktemp("ours") / "reach"
    result = subprocess.run([str(find_binary("fowm-agent")), "collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.3",
                             "--episodes", "3", "--obs", "all", "--image-size", "32", "--seed", "3", "--out", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return out
