"""The 1-D k-vector (eqs. 4.1-4.4, 4.11-4.14) and the N-D index against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.kvdb import _kernels as K
from cans.kvdb.kvector import KVector
from cans.kvdb.ndindex import NDIndex


def _truth(vals: dict[int, float], a: float, b: float) -> np.ndarray:
    return np.array(sorted(r for r, v in vals.items() if a <= v <= b), dtype=np.int64)


def test_line_coefficients_and_kvector_follow_eqs_4_11_to_4_13():
    y = np.array([4.0, 1.0, 7.0, 2.5, 9.0, 3.0])
    kv = KVector(y, zeta=1e-6)
    n = y.size
    zeta = 1e-6 * 9.0  # relative to max(range, |y|, 1)
    assert kv.m == pytest.approx((9.0 - 1.0 + 2 * zeta) / (n - 1))
    assert kv.q == pytest.approx(1.0 - kv.m - zeta)
    # k(i) counts sorted values <= z(i) = m i + q; k(1) = 0 and k(n) = n
    z = kv.m * np.arange(1, n + 1) + kv.q
    assert kv.k.tolist() == [int((np.sort(y) <= zi).sum()) for zi in z]
    assert kv.k[0] == 0 and kv.k[-1] == n
    assert np.array_equal(kv.ys, np.sort(y))
    assert np.array_equal(y[kv.rows], kv.ys)


def test_thesis_figure_iv5_example_search():
    # a search of [7, 11] returns exactly the values inside, boundaries included
    y = np.array([3.0, 7.0, 11.0, 12.0, 6.9, 9.0, 11.0000001])
    kv = KVector(y)
    assert sorted(kv.search(7.0, 11.0).tolist()) == [1, 2, 5]
    s, e = kv.bounds(7.0, 11.0)
    assert kv.ys[s:e].tolist() == [7.0, 9.0, 11.0]


@pytest.mark.parametrize("dist", ["uniform", "clustered", "ties", "tiny"])
def test_static_search_equals_brute_force(dist):
    rng = np.random.default_rng(3)
    n = {"uniform": 500, "clustered": 500, "ties": 400, "tiny": 2}[dist]
    if dist == "uniform":
        y = rng.uniform(-10, 10, n)
    elif dist == "clustered":
        y = np.concatenate([rng.normal(0, 1e-6, n // 2), rng.normal(5, 3, n - n // 2)])
    elif dist == "ties":
        y = rng.integers(0, 5, n).astype(float)
    else:
        y = np.array([1.0, 1.0])
    kv = KVector(y)
    vals = dict(enumerate(y))
    probes = np.concatenate([y, rng.uniform(y.min() - 1, y.max() + 1, 50), [y.min(), y.max()]])
    for _ in range(200):
        a, b = np.sort(rng.choice(probes, 2))
        assert np.array_equal(np.sort(kv.search(a, b)), _truth(vals, a, b))
    assert np.array_equal(np.sort(kv.search(np.nan, np.nan)), np.arange(n))
    assert kv.search(y.max() + 1, np.nan).size == 0


def test_dynamic_insert_delete_move_stay_exact_and_count_rebuilds():
    rng = np.random.default_rng(4)
    y = rng.uniform(0, 100, 1000)
    kv = KVector(y, allowance_threshold=0.05)
    vals = dict(enumerate(y))
    nxt = y.size
    rebuilt = 0
    for step in range(60):
        v = rng.uniform(1, 99, 10)
        rows = np.arange(nxt, nxt + 10)
        nxt += 10
        rebuilt += kv.insert(v, rows)
        vals.update(zip(rows.tolist(), v.tolist(), strict=True))
        gone = rng.choice(sorted(vals), 3, replace=False)
        kv.delete([vals[g] for g in gone], gone)
        for g in gone:
            del vals[g]
        mv = rng.choice(sorted(vals), 2, replace=False)
        nv = rng.uniform(1, 99, 2)
        rebuilt += kv.move([vals[r] for r in mv], nv, mv)
        vals.update(zip(mv.tolist(), nv.tolist(), strict=True))
        a, b = np.sort(rng.uniform(0, 100, 2))
        assert np.array_equal(np.sort(kv.search(a, b)), _truth(vals, a, b)), step
        assert len(kv) == len(vals)
        assert kv.allowance < 0.05 + 20 / 999
    # 60 steps of 5 removals from the static part (3 deletes, the old side of 2 moves; the 12
    # inserts never touch the static k-vector and do not count) into ~1000 rows with
    # A_THRESH = 0.05: a rebuild about every 10 steps
    assert 3 <= rebuilt <= 10
    assert kv.n_dynamic_inserts > 0
    lv, lr = kv.live()
    assert np.all(np.diff(lv) >= 0) and sorted(lr.tolist()) == sorted(vals)


def test_insert_outside_extremes_stays_dynamic_and_exact():
    # a value outside [y_min, y_max] goes to the end bucket of level 0 (its own range), so
    # it needs no static build; searches still find it
    kv = KVector(np.linspace(0, 1, 100), allowance_threshold=0.5)
    assert kv.insert([0.5], [100]) is False
    assert kv.insert([1.5, -2.0], [101, 102]) is False
    assert kv.nd == 3 and kv.n_static_builds == 1
    assert kv.search(1.2, 2.0).tolist() == [101]
    assert kv.search(-3.0, -1.0).tolist() == [102]
    assert kv.search(0.49, 0.51).tolist() == [49, 50, 100]
    kv.rebuild()
    assert kv.y_max == 1.5 and kv.y_min == -2.0 and kv.nd == 0 and kv.n_static_builds == 2
    assert kv.allowance_threshold == 0.5
    kv0 = KVector(np.linspace(0, 1, 100), allowance_threshold=0.0)
    assert kv0.insert([0.5], [100]) is True  # A_THRESH = 0: always static


def test_bad_input_raises_and_leaves_the_index_unchanged():
    kv = KVector([1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="finite"):
        KVector([1.0, np.nan])
    with pytest.raises(InputError, match="a <= b"):
        kv.search(2.0, 1.0)
    with pytest.raises(InputError, match="shape"):
        kv.insert([1.0, 2.0], [5])
    with pytest.raises(InputError, match="finite"):
        kv.insert([np.inf], [5])
    with pytest.raises(InputError, match="not in the index"):
        kv.delete([2.0], [7])
    assert len(kv) == 3 and sorted(kv.search(np.nan, np.nan).tolist()) == [0, 1, 2]


def test_bucket_sort_pairs_sorts_and_carries_rows():
    rng = np.random.default_rng(5)
    for y in (rng.uniform(0, 1, 3000), np.round(rng.normal(0, 1, 3000), 1), np.full(10, 2.0)):
        r = np.arange(y.size, dtype=np.int32)
        ys, rs = K.bucket_sort_pairs(y, r)
        assert np.array_equal(ys, np.sort(y)) and np.array_equal(y[rs], ys)


def test_nd_index_search_and_dynamic_ops_equal_brute_force():
    rng = np.random.default_rng(6)
    n = 800
    pts = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 20, n), rng.uniform(0, 3, n)])
    extra = rng.uniform(0, 100, n)
    table = np.column_stack([pts, extra])
    nd = NDIndex(pts, load=1.0, allowance_threshold=0.2)
    dims = np.arange(3, dtype=np.int64)
    alive = np.ones(n, bool)
    for step in range(30):
        # move 5 points, delete 3, insert 4 (appended rows)
        mv = rng.choice(np.flatnonzero(alive), 5, replace=False).astype(np.int32)
        new = np.column_stack([rng.uniform(0, 20, 5), rng.uniform(0, 20, 5), rng.uniform(0, 3, 5)])
        nd.move(np.ascontiguousarray(table[mv, :3]), new, mv)
        table[mv, :3] = new
        dl = rng.choice(np.flatnonzero(alive), 3, replace=False).astype(np.int32)
        nd.delete(np.ascontiguousarray(table[dl, :3]), dl)
        alive[dl] = False
        add = np.column_stack(
            [
                rng.uniform(0, 20, 4),
                rng.uniform(0, 20, 4),
                rng.uniform(0, 3, 4),
                rng.uniform(0, 100, 4),
            ]
        )
        rows = np.arange(table.shape[0], table.shape[0] + 4, dtype=np.int32)
        table = np.vstack([table, add])
        alive = np.concatenate([alive, np.ones(4, bool)])
        nd.insert(np.ascontiguousarray(add[:, :3]), rows)
        c = table[rng.choice(np.flatnonzero(alive), 20)]
        lo = c - np.array([1.0, 1.0, 0.5, 30.0])
        hi = c + np.array([1.0, 1.0, 0.5, 30.0])
        lo[0, 2] = -np.inf  # unbounded sides
        hi[1, :] = np.inf
        flat, counts = nd.search_many(table, dims, lo, hi, np.arange(20, dtype=np.int64))
        off = np.concatenate([[0], np.cumsum(counts)])
        for qi in range(20):
            inside = alive & np.all((table >= lo[qi]) & (table <= hi[qi]), axis=1)
            assert flat[off[qi] : off[qi + 1]].tolist() == np.flatnonzero(inside).tolist(), step
        assert len(nd) == alive.sum()
    assert nd.n_static_builds >= 2 and nd.n_dynamic_inserts > 0


def test_float32_keys_with_exact_source_equal_brute_force():
    rng = np.random.default_rng(7)
    # values whose float32 roundings collide and straddle the query bounds
    y = np.concatenate(
        [np.round(rng.uniform(0, 1, 300), 2), 0.1 + np.arange(20) * 1e-12, [3e38, -4e39, 5e300]]
    )
    table = y.copy()
    kv = KVector(y, key_dtype=np.float32, source=lambda rows: table[rows])
    assert kv.ys.dtype == np.float32 and np.all(np.diff(kv.ys) >= 0)
    vals = dict(enumerate(y))
    probes = np.concatenate([y, [0.1, 0.1 + 5e-12, 1e39, np.inf, -np.inf]])
    for _ in range(300):
        a, b = np.sort(rng.choice(probes, 2))
        assert np.array_equal(np.sort(kv.search(a, b)), _truth(vals, a, b)), (a, b)
    kv.delete(y[:5], np.arange(5))
    for i in range(5):
        del vals[i]
    assert np.array_equal(np.sort(kv.search(-np.inf, np.inf)), _truth(vals, -np.inf, np.inf))
    with pytest.raises(InputError, match="source"):
        KVector(y, key_dtype=np.float32).search(0.0, 1.0)


def test_extreme_value_ranges_stay_exact():
    # a range wider than float64 can hold (m overflows): the bracket check still makes it exact
    y = np.array([1e308, -1e308, 0.0, 5.0, -7.0, 1e308])
    kv = KVector(y)
    vals = dict(enumerate(y))
    for a, b in [(-np.inf, 0.0), (0.0, 1e308), (-1e308, -1e308), (4.0, 6.0), (-8.0, 8.0)]:
        assert np.array_equal(np.sort(kv.search(a, b)), _truth(vals, a, b)), (a, b)


@pytest.mark.parametrize(
    "pts",
    [
        np.array([[1e308, 0.0], [-1e308, 1.0], [0.0, 0.5], [5.0, 0.25]]),  # extent overflows
        np.array([[1e-200, 1e-200], [2e-200, 3e-200], [0.0, 0.0], [1.5e-200, 0.0]]),  # tiny
        np.array([[1e200, 1e-200], [-1e200, 0.0], [0.0, 1e-200], [3.0, 5e-201]]),  # both
    ],
)
def test_nd_index_extreme_extents_stay_exact(pts):
    nd = NDIndex(pts)
    assert 1 <= nd.n_cells <= 4 * len(pts) + 16
    dims = np.arange(2, dtype=np.int64)
    for i in range(len(pts)):
        lo = pts[i][None] - np.abs(pts[i][None]) * 0.5
        hi = pts[i][None] + np.abs(pts[i][None]) * 0.5
        flat, _ = nd.search_many(pts, dims, lo, hi, np.zeros(1, np.int64))
        inside = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        assert flat.tolist() == inside.tolist()
