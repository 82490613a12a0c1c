"""Read-only access to a map: map.sqlite snapshots, foreign tables and the public range rows."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from cans.config.errors import DataError, InputError
from cans.kvdb.errors import StoreError
from cans.kvdb.persist import is_store_file, load_sqlite_store, read_feature_rows
from cans.kvdb.query import range_rows
from cans.kvdb.store import KINDS, Store

M = ["x", "y", "z", "b", "B"]


def _store_file(tmp_path, n=40, seed=0):
    rng = np.random.default_rng(seed)
    p = tmp_path / "map.sqlite"
    with Store.open(p, M) as s:
        kinds = ["ellipsoid" if k % 3 else "prism" for k in range(n)]
        ids = s.add(rng.uniform(0, 10, (n, len(M))), None, kinds, n_obs=np.arange(1, n + 1))
        s.remove(ids[:3])
        s.commit()
        expect = s.rows()
    return p, expect


def test_snapshot_equals_the_committed_store_and_leaves_the_file_alone(tmp_path):
    p, expect = _store_file(tmp_path)
    before = p.read_bytes()
    snap = load_sqlite_store(p)
    got = snap.rows()
    assert list(snap.metrics) == M
    assert np.array_equal(got.ids, expect.ids) and list(got.kinds) == list(expect.kinds)
    assert np.array_equal(got.values, expect.values) and np.array_equal(got.n_obs, expect.n_obs)
    assert p.read_bytes() == before
    assert is_store_file(p)


def test_snapshot_errors_name_the_file(tmp_path):
    with pytest.raises(StoreError, match="no map file"):
        load_sqlite_store(tmp_path / "absent.sqlite")
    (tmp_path / "empty.sqlite").write_bytes(b"")
    with pytest.raises(StoreError, match="empty.sqlite"):
        load_sqlite_store(tmp_path / "empty.sqlite")
    (tmp_path / "junk.sqlite").write_bytes(b"not a database" * 50)
    with pytest.raises(StoreError, match="junk.sqlite"):
        load_sqlite_store(tmp_path / "junk.sqlite")
    assert not is_store_file(tmp_path / "junk.sqlite")
    assert not is_store_file(tmp_path / "absent.sqlite")


def test_foreign_feature_tables_are_read_row_by_row(tmp_path):
    p = tmp_path / "thesis.sqlite"
    con = sqlite3.connect(p)
    con.execute("CREATE TABLE features (id INTEGER PRIMARY KEY, kind INTEGER, x REAL, y REAL)")
    con.executemany(
        "INSERT INTO features VALUES (?, ?, ?, ?)", [(7, 1, 1.0, 2.0), (3, 0, 3.0, 4.0)]
    )
    con.commit()
    con.close()
    assert read_feature_rows(p, ["x", "y"]) == [(3, 0, 3.0, 4.0), (7, 1, 1.0, 2.0)]
    assert not is_store_file(p)  # no cans_meta: not a CANS store
    with pytest.raises(DataError, match=r"lacks columns \['z'\]"):
        read_feature_rows(p, ["x", "z"])
    con = sqlite3.connect(tmp_path / "other.sqlite")
    con.execute("CREATE TABLE t (a)")
    con.close()
    with pytest.raises(DataError, match="no table 'features'"):
        read_feature_rows(tmp_path / "other.sqlite", ["x"])


@pytest.mark.parametrize("seed", range(4))
def test_range_rows_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 300
    vals = rng.uniform(0, 10, (n, len(M)))
    kinds = [KINDS[k] for k in rng.integers(0, 2, n)]
    store = Store(M)
    ids = store.add(vals, None, kinds)
    for _ in range(20):
        lo = np.full((1, len(M)), -np.inf)
        hi = np.full((1, len(M)), np.inf)
        cols = np.sort(rng.choice(len(M), rng.integers(1, 4), replace=False)).astype(np.int64)
        a = rng.uniform(0, 8, len(cols))
        lo[0, cols], hi[0, cols] = a, a + rng.uniform(0.5, 6, len(cols))
        code = int(rng.integers(-1, 2))
        inside = np.all((vals >= lo) & (vals <= hi), axis=1)
        if code >= 0:
            inside &= np.array([k == KINDS[code] for k in kinds])
        want = ids[inside]
        limit = int(rng.integers(0, 40))
        got = range_rows(store, lo, hi, cols, code, limit)
        assert got.n_match == len(want)
        assert np.array_equal(got.ids, np.sort(want)[:limit])
        assert np.array_equal(got.values, vals[np.searchsorted(ids, got.ids)])
        assert all(
            k == kinds[i] for k, i in zip(got.kinds, np.searchsorted(ids, got.ids), strict=True)
        )
        assert [KINDS[c] for c in got.kind_codes] == list(got.kinds)


def test_range_rows_refuses_bad_arrays():
    store = Store(M)
    store.add(np.zeros((2, len(M))), None, "ellipsoid")
    lo, hi, cols = np.zeros((1, len(M))), np.ones((1, len(M))), np.array([0], np.int64)
    with pytest.raises(InputError, match=r"lo: expected float64 \(1, 5\)"):
        range_rows(store, lo[:, :3], hi, cols, -1, 5)
    with pytest.raises(InputError, match="bounded"):
        range_rows(store, lo, hi, [0], -1, 5)
    with pytest.raises(InputError, match="kind_code"):
        range_rows(store, lo, hi, cols, 3, 5)
    with pytest.raises(InputError, match="limit"):
        range_rows(store, lo, hi, cols, -1, -1)


def test_reference_blocks_agree_with_numpy():
    from cans.kvdb.reference import build_kvector, scan_boxes, sort_metric

    rng = np.random.default_rng(5)
    y = rng.normal(0, 1, 500)
    ys, rows = sort_metric(y, np.arange(500, dtype=np.int32))
    assert np.array_equal(ys, np.sort(y)) and np.array_equal(y[rows], ys)
    m = (ys[-1] - ys[0] + 2e-9) / 499
    q = ys[0] - m - 1e-9
    k = build_kvector(ys, m, q)
    assert np.array_equal(k, [np.sum(ys <= m * i + q) for i in range(1, 501)])
    vals = rng.uniform(0, 1, (300, 3))
    lo, hi = rng.uniform(0, 0.5, (4, 3)), rng.uniform(0.5, 1, (4, 3))
    flat, counts = scan_boxes(vals, lo, hi)
    want = [np.flatnonzero(np.all((vals >= lo[i]) & (vals <= hi[i]), axis=1)) for i in range(4)]
    assert np.array_equal(counts, [len(w) for w in want])
    assert np.array_equal(flat, np.concatenate(want))
    with pytest.raises(ValueError, match="ascending"):
        build_kvector(y, m, q)
    with pytest.raises(ValueError, match="rows"):
        sort_metric(y, np.arange(500))
