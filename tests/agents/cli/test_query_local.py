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
