"""`cans query --local RUN_ID`: the range query answered from this host's shared store
(cans.kvdb.attach), with the same output as over Zenoh."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from cans.kvdb import SharedStoreWriter, Store
from cans.kvdb.shm import cleanup_run, shared_stores

M = ["x", "y", "z", "a", "b", "c", "L"]


def _cans(*argv):
    return subprocess.run(
        [sys.executable, "-m", "cans.agents.cli", "query", *argv],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


def test_query_local_reads_the_shared_store():
    run = f"ql{os.getpid()}"
    rng = np.random.default_rng(81)
    s = Store(M)
    s.add(rng.uniform(0, 4, (300, 7)), None, ["prism"] * 100 + ["ellipsoid"] * 200)
    try:
        with SharedStoreWriter(run, "dbutil", M) as w:
            w.publish(s)
            assert run in shared_stores()
            out = _cans("--local", run, "--range", "x=1:2", "--range", "L=:3", "--json")
            assert out.returncode == 0, out.stderr
            rep = json.loads(out.stdout)
            want = s.search_ranges({"x": (1, 2), "L": (None, 3)})
            assert [f["id"] for f in rep["features"]] == want.tolist()
            assert rep["truncated"] is False
            f = rep["features"][0]
            row = s.get([f["id"]])
            assert f["centroid"] == row.values[0, :3].tolist() and f["kind"] == row.kinds[0]
            out = _cans("--local", run, "--range", "x=1:2", "--kind", "prism", "--limit", "3")
            assert out.returncode == 0, out.stderr
            assert out.stdout.splitlines()[0] == "3 features (truncated)"
    finally:
        cleanup_run(run)
    out = _cans("--local", run, "--range", "x=1:2")
    assert out.returncode == 2 and "no shared store" in out.stderr


def test_query_local_class_selects_areas_of_that_class():
    from cans.config.metrics import STORE_DEFAULT

    m = list(STORE_DEFAULT)
    jc = m.index("area_class")
    run = f"qa{os.getpid()}"
    rng = np.random.default_rng(5)
    v = rng.uniform(0, 4, (40, len(m)))
    v[:, jc] = np.r_[np.zeros(10), np.full(10, 2.0), np.zeros(10), np.full(10, -1.0)]
    s = Store(m)
    s.add(v, None, ["area"] * 30 + ["prism"] * 10)
    try:
        with SharedStoreWriter(run, "dbutil", m) as w:
            w.publish(s)
            out = _cans("--local", run, "--class", "flat", "--range", "x=1:3", "--json")
            assert out.returncode == 0, out.stderr
            got = [f["id"] for f in json.loads(out.stdout)["features"]]
            want = [i for i in range(40) if v[i, jc] == 0 and 1 <= v[i, 0] <= 3]
            assert got == want and want  # flat areas only (code 0), in the range
            out = _cans("--local", run, "--class", "steep", "--kind", "area", "--json")
            assert [f["id"] for f in json.loads(out.stdout)["features"]] == list(range(10, 20))
            for argv, msg in (
                (["--class", "wet"], "unknown area class 'wet'"),
                (["--class", "flat", "--kind", "prism"], "only areas have a class"),
                (["--class", "flat", "--range", "area_class=0:0"], "give one of them"),
            ):
                bad = _cans("--local", run, *argv)
                assert bad.returncode == 2 and msg in bad.stderr, bad.stderr
                assert bad.stderr.count("\n") == 1
    finally:
        cleanup_run(run)
