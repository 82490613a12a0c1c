"""Shared test fixtures: paths to the recordings in ../shared/data and small helpers.

The test harness (``tests/support``: the realtime harness and its dummy agents) is put on
``sys.path`` here: pytest runs with ``--import-mode=importlib``, which adds no test folder, and
agent processes started by the tests find the dummies through ``PYTHONPATH``
(``realtime_harness.env``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUPPORT = str(ROOT / "tests" / "support")
if SUPPORT not in sys.path:
    sys.path.insert(0, SUPPORT)
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real recordings beside the project (skips when it is absent)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _no_cans_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests never see the developer's CANS_* environment."""
    for name in list(os.environ):
        if name.startswith("CANS_"):
            monkeypatch.delenv(name)


def check_no_zenoh_segments_mapped() -> None:
    """Raise ``AssertionError`` naming the Zenoh segments this process maps, after removing
    them (a mapped segment may be unlinked: the mapping stays valid until the process ends)."""
    from cans.agents.runtime.segments import remove_held_only_by, zenoh_segments_of

    mine = sorted(zenoh_segments_of([os.getpid()]))
    if mine:
        remove_held_only_by(mine, [os.getpid()])
        raise AssertionError(
            f"the test process maps Zenoh segments {mine} (removed now): a test opened a "
            "Zenoh session with shared memory on in this process, whose segments would "
            "outlive the run; open it with shared_memory=False"
        )


@pytest.fixture(scope="session", autouse=True)
def _no_zenoh_segments_left_by_this_process():
    """Zenoh sessions opened in the test process itself use no shared memory, and the session
    fails if this process maps a Zenoh segment (``/dev/shm/<n>.zenoh``) when it ends.

    Zenoh leaves the segments of a session with shared memory in ``/dev/shm`` when its process
    ends, and nothing of a test run would remove them (an agent's are removed by its
    supervisor, a bench peer's by the bench). So sessions opened here default to
    ``shared_memory=False`` (:data:`cans.agents.runtime.bus.SHARED_MEMORY_DEFAULT`; agent
    processes the tests start keep it on), and a segment this process maps at the end, its
    own or a peer's, is a leak: :func:`check_no_zenoh_segments_mapped` removes it and the
    session errors, naming it. Each xdist worker checks itself.
    """
    from cans.agents.runtime import bus

    saved = bus.SHARED_MEMORY_DEFAULT
    bus.SHARED_MEMORY_DEFAULT = False
    try:
        yield
    finally:
        bus.SHARED_MEMORY_DEFAULT = saved
        for b in list(bus._OPEN_BUSES):  # a bus a test forgot: closed now, as at exit
            b.close()
        check_no_zenoh_segments_mapped()
