"""The read-only, zero-copy view of a shared store (issue 15, item 2): same answers as the
store, read in place, and never a torn answer while a writer process publishes."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.kvdb import SharedStoreWriter, Store, StoreView, attach
from cans.kvdb.errors import StoreError, UnknownIdError
from cans.kvdb.shm import cleanup_run, list_segments

M = ["x", "y", "z", "L"]

# generation g's table is a pure function of g (ids, values), so any answer can be checked
_EXPECTED = textwrap.dedent(
    """
    import numpy as np
    def expected(g, m=4):
        n = 20 + (g * 37) % 3000
        base = np.arange(n, dtype=np.int64)
        rng = np.random.default_rng(g)
        return {
            "ids": base * 3 + g,
            "kinds": ((base + g) % 2).astype(np.int8),
            "n_obs": base + 1,
            "last_seen": np.full(n, float(g)),
            "values": rng.uniform(0, 10, (n, m)),
            "sigmas": np.full((n, m), 0.5 * g),
            "next_id": np.array([3 * n + g], dtype=np.int64),
        }
    """
)
_ns: dict = {}
exec(_EXPECTED, _ns)
expected = _ns["expected"]


def _run_id() -> str:
    return f"v{os.getpid()}-{np.random.default_rng().integers(1 << 30)}"


def _truth(arrays, lo, hi):
    a = np.where(np.isnan(lo), -np.inf, lo)
    b = np.where(np.isnan(hi), np.inf, hi)
    v = arrays["values"]
    return arrays["ids"][np.all((v >= a) & (v <= b), axis=1)]


def test_view_answers_like_the_store_and_follows_generations():
    run = _run_id()
    rng = np.random.default_rng(71)
    s = Store(M)
    s.add(rng.uniform(0, 10, (500, 4)), None, ["prism"] * 250 + ["ellipsoid"] * 250)
    s.remove([3, 4, 100])
    try:
        with SharedStoreWriter(run, "dbutil", M) as w:
            view = attach(run)
            assert isinstance(view, StoreView) and view.metrics == tuple(M)
            with pytest.raises(StoreError, match="nothing published"):
                view.search(np.zeros(4), np.ones(4))
            w.publish(s)
            assert len(view) == len(s) and view.last_generation == 1
            for _ in range(50):
                c = rng.uniform(0, 10, 4)
                lo, hi = c - rng.uniform(0, 3, 4), c + rng.uniform(0, 3, 4)
                lo[rng.integers(0, 4)] = np.nan  # an open side
                assert view.search(lo, hi).tolist() == s.search(lo, hi).tolist()
            lo = rng.uniform(0, 5, (20, 4))
            hi = lo + 3
            assert [a.tolist() for a in view.search_many(lo, hi)] == [
                a.tolist() for a in s.search_many(lo, hi)
            ]
            assert view.search(np.full(4, np.nan), np.full(4, np.nan)).tolist() == s.ids().tolist()
            assert view.search_ranges({"x": (1, 2), "L": (None, 5)}).tolist() == (
                s.search_ranges({"x": (1, 2), "L": (None, 5)}).tolist()
            )
            ids = s.ids()[[0, 7, 42]]
            got, want = view.get(ids), s.get(ids)
            assert got.kinds == want.kinds and np.array_equal(got.values, want.values)
            assert np.array_equal(got.n_obs, want.n_obs)
            x = rng.uniform(0, 10, 4)
            assert view.nearest(x, None, ids) == s.nearest(x, None, ids)
            with pytest.raises(UnknownIdError):
                view.get([3])  # removed before publishing
            with pytest.raises(InputError, match="lo > hi"):
                view.search(np.ones(4), np.zeros(4))
            with pytest.raises(InputError, match="metric"):
                view.search_ranges({"nope": (0, 1)})
            # a bigger table goes to a new slot segment; the view follows
            s.add(rng.uniform(0, 10, (20000, 4)), None, "ellipsoid")
            w.publish(s)
            w.publish(s)
            c = np.full(4, 5.0)
            assert view.search(c - 1, c + 1).tolist() == s.search(c - 1, c + 1).tolist()
            assert view.last_generation == 3 and len(view) == len(s)
            w.publish_arrays(s.to_arrays(), index=False)
            with pytest.raises(StoreError, match="without an index"):
                view.search(c - 1, c + 1)
            view.close()
    finally:
        cleanup_run(run)
    assert list_segments(run) == []


_WRITER = _EXPECTED + textwrap.dedent(
    """
    import sys
    from cans.kvdb.shm import SharedStoreWriter
    w = SharedStoreWriter(sys.argv[1], "dbutil", ["x", "y", "z", "L"])
    w.publish_arrays(expected(1))
    print("ready", flush=True)
    for g in range(2, int(sys.argv[2]) + 1):
        w.publish_arrays(expected(g))
    print("done", flush=True)
    sys.stdin.readline()
    w.close()
    """
)


def test_view_never_answers_from_a_torn_table_while_a_writer_publishes():
    run = _run_id()
    final = 1500
    w = subprocess.Popen([sys.executable, "-c", _WRITER, run, str(final)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)  # fmt: skip
    rng = np.random.default_rng(72)
    views = []
    try:
        assert w.stdout.readline().strip() == "ready"
        view = attach(run)
        views.append(view)
        gens = set()
        checked = 0
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            c = rng.uniform(0, 10, 4)
            lo, hi = c - 1.0, c + 1.0
            lo[3] = hi[3] = np.nan
            if checked % 3 == 0:  # a batch from one generation
                many = view.search_many(np.vstack([lo, lo - 1]), np.vstack([hi, hi + 1]))
                exp = expected(view.last_generation)
                assert many[0].tolist() == _truth(exp, lo, hi).tolist()
                assert many[1].tolist() == _truth(exp, lo - 1, hi + 1).tolist()
            else:
                got = view.search(lo, hi)
                assert got.tolist() == _truth(expected(view.last_generation), lo, hi).tolist()
            gens.add(view.last_generation)
            checked += 1
            if view.last_generation == final:
                break
        assert view.last_generation == final, "the writer did not finish in time"
        assert len(gens) >= 20 and checked >= 100
        view.close()
        w.stdin.write("bye\n")
        w.stdin.flush()
        w.wait(timeout=30)
    finally:
        for v in views:
            v.close()
        if w.poll() is None:
            w.kill()
            w.wait(timeout=30)
        for f in (w.stdin, w.stdout):
            f.close()
        cleanup_run(run)
