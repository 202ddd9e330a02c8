"""Fixtures: a real fowm-server process on a free loopback port, in a namespace of its own."""

from __future__ import annotations

import pytest

from fowm import LocalServer


@pytest.fixture(scope="module")
def server():
    with LocalServer() as proc:
        yield proc


@pytest.fixture
def fresh_server():
    with LocalServer() as proc:
        yield proc
