"""The first-run kernel compilation in two processes (issue 15 item 7)."""

from __future__ import annotations

import io
import os
import subprocess
import sys

import pytest

from cans.agents.runtime.prewarm import SENTINELS, kernels_cold, prewarm
from cans.config import InputError, load_config


def test_prewarm_runs_the_child_and_says_so(tmp_path) -> None:
    buf = io.StringIO()
    dt = prewarm(load_config(env={}), stream=buf, force=True)
    lines = buf.getvalue().splitlines()
    assert dt is not None and dt > 0
    assert lines[0].startswith("cans: compiling numba kernels in 2 processes")
    assert lines[-1].startswith("cans: kernels compiled in") and len(lines) == 2  # no failure
    assert kernels_cold() is False  # every sentinel is cached now
    assert prewarm(load_config(env={}), stream=buf) is None  # warm: nothing to do


def test_an_empty_numba_cache_is_cold(tmp_path) -> None:
    code = "from cans.agents.runtime.prewarm import kernels_cold; print(kernels_cold())"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    assert out.stdout.strip() == "True"
    assert len(SENTINELS) >= 4


def test_prewarm_checks_its_config() -> None:
    with pytest.raises(InputError, match="CansConfig"):
        prewarm({"imaging": {}})
