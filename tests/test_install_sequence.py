"""README command (a)'s install, then command (b)'s, in one venv (issue 15, item 8).

(a) ``pip install .`` and a first run, which compiles numba kernels with ``cache=True``; then
(b) ``pip install -e .`` into the same venv. numba's cache files must not stay behind in
``site-packages/cans/<package>/__pycache__``: with ``cans`` a namespace package such leftover
folders shadowed the editable install (``ImportError: cannot import name 'Store' from
'cans.kvdb' (unknown location)``). The venv takes its dependencies from this interpreter's
site-packages through a ``.pth`` line (no downloads, and no editable finder of the test's own
environment), and the first run compiles one small kernel only, to keep the test bounded.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, env, timeout=420):
    out = subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert out.returncode == 0, (cmd, out.stdout[-2000:], out.stderr[-3000:])
    return out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_regular_then_editable_install_in_one_venv(tmp_path):
    src = tmp_path / "src"
    # a clean copy of the tree (what a fresh clone holds): the tracked files only
    files = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    for f in filter(None, files):
        rel = Path(f.decode())
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        (src / rel).write_bytes((ROOT / rel).read_bytes())
    venv = tmp_path / "venv"
    base = getattr(sys, "_base_executable", sys.executable)
    _run([base, "-m", "venv", str(venv)], tmp_path, None)
    py = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
    )  # fmt: skip
    (site / "_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env.pop("NUMBA_CACHE_DIR", None)
    env["CANS_NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")
    pip = [str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation"]
    # (a): a regular install and a first run that compiles (and caches) a kernel
    _run([*pip, "."], src, env)
    first = (
        "import numpy as np; from cans.kvdb import _kernels as K; "
        "K.open_bounds(np.zeros((1, 2)), np.ones((1, 2))); print(K.__file__)"
    )
    kernels = Path(_run([str(py), "-c", first], tmp_path, env).stdout.strip())
    assert site in kernels.parents  # the installed copy ran, not the source tree
    left = [p for p in (site / "cans").rglob("*") if p.suffix in (".nbi", ".nbc")]
    assert left == [], left
    assert list((tmp_path / "numba-cache").rglob("*.nbi")), "the kernel was not cached"
    # (b): the editable install into the same venv; then the library imports from anywhere
    _run([*pip, "-e", "."], src, env)
    check = (
        "from cans.kvdb import Store; import cans.kvdb as k; "
        "s = Store(['x']); s.add([[1.0]], None, 'prism'); print(k.__file__)"
    )
    out = _run([str(py), "-c", check], tmp_path, env)
    assert Path(out.stdout.strip()).parent == src / "kvdb"
    assert not (site / "cans" / "kvdb").exists()
