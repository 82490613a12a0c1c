"""The fixtures the realtime tests share (a free loopback endpoint, a watcher session).

``realtime_harness`` is in ``tests/support``, which ``tests/conftest.py`` puts on ``sys.path``.
"""

from __future__ import annotations

import pytest
from realtime_harness import Watcher, free_port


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
