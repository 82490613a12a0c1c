"""Make the realtime test helpers (``realtime_dummies``, ``realtime_harness``) importable, and
the fixtures the realtime tests share (a free loopback endpoint, a watcher session).

pytest runs with ``--import-mode=importlib``, which puts no test folder on ``sys.path``; the
agent processes import the dummy agents through ``PYTHONPATH`` (``realtime_harness.env``).
"""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import pytest  # noqa: E402
from realtime_harness import Watcher, free_port  # noqa: E402


@pytest.fixture
def endpoint() -> str:
    """A free loopback endpoint for a supervisor's router."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def watcher():
    """A Zenoh session listening on its own loopback port (supervisors connect to it)."""
    w = Watcher(f"tcp/127.0.0.1:{free_port()}")
    yield w
    w.close()
