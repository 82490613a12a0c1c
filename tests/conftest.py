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
