"""The wheel installs the root folders as cans.<folder> and nothing else at the top level."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("config", "imaging", "kvdb", "slam", "planning", "agents")


@pytest.mark.timeout(300)
def test_wheel_layout(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = tmp_path.glob("cans-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"cans", next(t for t in tops if t.endswith(".dist-info"))}, tops
    for pkg in PACKAGES:
        assert f"cans/{pkg}/__init__.py" in names
        # every sub-package of the tree is listed in pyproject.toml and so lands in the wheel
        for init in (ROOT / pkg).rglob("__init__.py"):
            rel = init.relative_to(ROOT).as_posix()
            assert f"cans/{rel}" in names, f"{rel} is missing from the wheel (pyproject packages)"
    assert "cans/__init__.py" not in names  # cans is a namespace package
    assert not any(n.startswith("cans/tests") for n in names)
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert "cans = cans.agents.cli:main" in text
