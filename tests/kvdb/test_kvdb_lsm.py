"""The log-structured dynamic part of the indices (issue 15, item 5): level-0 buckets, sorted
runs merged geometrically, the fold into the static part, N-D free slots; every answer
checked against brute force while it churns."""

import numpy as np
import pytest

from cans.config.kvdb import KvdbConfig
from cans.kvdb import Store
from cans.kvdb.kvector import KVector
from cans.kvdb.ndindex import NDIndex

METRICS = ["x", "y", "z", "L", "u", "v"]


def _workload(rng, n):
    return np.column_stack(
        [
            rng.uniform(0, 20, n),
            rng.uniform(0, 20, n),
            rng.uniform(0, 3, n),
            rng.uniform(0, 100, n),
            rng.uniform(-100, 100, n),
            rng.uniform(-100, 100, n),
        ]
    )


def _truth(vals: dict, a: float, b: float) -> list[int]:
    return sorted(r for r, v in vals.items() if a <= v <= b)


@pytest.mark.parametrize("key_dtype", [np.float64, np.float32])
def test_kvector_runs_merge_geometrically_and_stay_exact(key_dtype):
    rng = np.random.default_rng(51)
    y = rng.uniform(0, 100, 2000)
    vals = dict(enumerate(y.tolist()))
    kv = KVector(
        y,
        allowance_threshold=0.5,
        key_dtype=key_dtype,
        source=lambda r: np.array([vals[int(i)] for i in r]),
    )
    nxt = y.size
    folds = 0
    for step in range(120):
        # clustered batches (a robot mapping one place at a time), some beyond the extremes
        centre = rng.uniform(-10, 110)
        v = centre + rng.normal(0, 2, 40)
        rows = np.arange(nxt, nxt + 40)
        nxt += 40
        folds += kv.insert(v, rows)
        vals.update(zip(rows.tolist(), v.tolist(), strict=True))
        gone = rng.choice(sorted(vals), 5, replace=False)
        kv.delete([vals[g] for g in gone], gone)
        for g in gone:
            del vals[g]
        sizes = np.diff(kv.doff)
        # at most 6 runs, each at least half the next newer one, and together smaller than
        # the static part
        assert sizes.shape[0] <= 6 and np.all(2 * sizes[:-1] >= sizes[1:])
        assert sizes.sum() < kv.n_old
        assert len(kv) == len(vals)
        for _ in range(3):
            a, b = np.sort(rng.uniform(-20, 120, 2))
            assert kv.search(a, b).tolist() == _truth(vals, a, b), step
    assert folds >= 1 and kv.n_dynamic_inserts > 0
    lv, lr = kv.live()
    assert np.all(np.diff(lv) >= 0) and sorted(lr.tolist()) == sorted(vals)
    kv.rebuild()
    assert kv.nd == 0 and kv.n_runs == 0 and len(kv) == len(vals)


def test_nd_index_takes_inserts_into_free_slots_then_chains():
    rng = np.random.default_rng(52)
    pts = rng.uniform(0, 10, (500, 2))
    nd = NDIndex(pts, load=1.0, allowance_threshold=1.0)
    n_cells = nd.n_cells
    assert nd.srows.shape[0] == 500 + 3 * n_cells  # three free slots per cell
    # 600 more points inside the box: most go to free slots, a few are chained
    more = np.clip(rng.uniform(0, 10, (600, 2)), pts.min(axis=0), pts.max(axis=0))
    assert nd.insert(more, np.arange(500, 1100, dtype=np.int32)) is False
    assert 0 < nd.n_ovf < 100 and nd.allowance == nd.n_ovf / 499
    every = np.vstack([pts, more])
    for _ in range(50):
        c = rng.uniform(0, 10, 2)
        lo, hi = c - 1.5, c + 1.5
        flat, _ = nd.search_many(every, np.array([0, 1]), lo[None], hi[None], np.zeros(1, np.int64))
        want = np.flatnonzero(np.all((every >= lo) & (every <= hi), axis=1))
        assert np.array_equal(np.sort(flat), want)
    # a deleted point frees its slot, which the next insert of that cell takes
    nd.delete(np.ascontiguousarray(pts[:1]), np.array([0], dtype=np.int32))
    n_ovf = nd.n_ovf
    assert nd.insert(np.ascontiguousarray(pts[:1]), np.array([2000], dtype=np.int32)) is False
    assert nd.n_ovf == n_ovf and len(nd) == 1100


def test_store_sustained_inserts_removals_and_moves_equal_brute_force():
    rng = np.random.default_rng(53)
    s = Store(METRICS, KvdbConfig(allowance_threshold=0.2))
    v0 = _workload(rng, 3000)
    s.add(v0, None, "ellipsoid")
    model = {int(i): r for i, r in zip(s.ids(), v0, strict=True)}
    mins, maxs = v0.min(axis=0), v0.max(axis=0)
    for step in range(40):
        b = np.clip(_workload(rng, 400), mins, maxs)
        ids = s.add(b, None, "prism")
        model.update({int(i): r for i, r in zip(ids, b, strict=True)})
        gone = rng.choice(sorted(model), 20, replace=False)
        s.remove(gone)
        for g in gone:
            del model[int(g)]
        mv = rng.choice(sorted(model), 10, replace=False)
        nv = np.clip(s.get(mv).values + rng.normal(0, 0.5, (10, 6)), mins, maxs)
        s.update(mv, nv)
        model.update({int(i): r for i, r in zip(mv, nv, strict=True)})
        every = np.array(list(model.values()))
        keys = np.array(list(model))
        # association boxes (N-D index), colour-only boxes (a 1-D index), and wide boxes
        c = every[rng.integers(0, every.shape[0], 30)]
        half = np.array([0.3, 0.3, 0.3, 20, 20, 20])
        lo, hi = c - half, c + half
        lo[10:20, :3] = np.nan
        hi[10:20, :3] = np.nan
        lo[20:, 3:] = np.nan
        hi[20:, 3:] = np.nan
        lo[20:, :3] -= 2.0
        got = s.search_many(lo, hi)
        for i in range(30):
            a = np.where(np.isnan(lo[i]), -np.inf, lo[i])
            z = np.where(np.isnan(hi[i]), np.inf, hi[i])
            want = np.sort(keys[np.all((every >= a) & (every <= z), axis=1)])
            assert np.array_equal(got[i], want), (step, i)
    assert s.stats.total_dynamic_inserts > 0
    assert max(kv.n_runs for kv in s._kv) >= 1 or s.stats.total_static_rebuilds > 12
    s.rebuild()  # compaction renumbers rows held in buckets and runs
    every = np.array(list(model.values()))
    keys = np.array(list(model))
    c = every[:20]
    got = s.search_many(c - 0.5, c + 0.5)
    for i in range(20):
        want = np.sort(keys[np.all(np.abs(every - c[i]) <= 0.5, axis=1)])
        assert np.array_equal(got[i], want)


def test_compaction_with_rows_in_buckets_and_runs():
    rng = np.random.default_rng(54)
    s = Store(METRICS)
    v = _workload(rng, 1000)
    s.add(v, None, "ellipsoid")
    model = {int(i): r for i, r in zip(s.ids(), v, strict=True)}
    # 100 rows of one colour fill one level-0 bucket of L (32 slots) three times over: runs;
    # then 50 more rows stay in the buckets
    b1 = np.clip(_workload(rng, 100), v.min(0), v.max(0))
    b1[:, 3] = rng.uniform(50.0, 50.05, 100)
    for b in (b1, np.clip(_workload(rng, 50), v.min(0), v.max(0))):
        ids = s.add(b, None, "prism")
        model.update({int(i): r for i, r in zip(ids, b, strict=True)})
    kx = s._kv[3]
    assert kx.n_runs >= 1 and kx.n_l0 > 0
    gone = rng.choice(sorted(model), 400, replace=False)
    s.remove(gone)
    for g in gone:
        del model[int(g)]
    s._compact()  # renumbers every row held by the static part, the runs and the buckets
    every = np.array(list(model.values()))
    keys = np.array(list(model))
    for j, (a, b) in enumerate([(10, 30), (40, 41), (0, 100)]):
        lo = np.full(6, np.nan)
        hi = np.full(6, np.nan)
        lo[3], hi[3] = a, b
        want = keys[(every[:, 3] >= a) & (every[:, 3] <= b)]
        assert np.array_equal(s.search(lo, hi), want), j


@pytest.mark.parametrize("key_dtype", [np.float64, np.float32])
def test_level0_flush_is_a_stable_sort_dropping_tombstones(key_dtype):
    # the rank sort of each bucket against numpy's stable sort: ties (many equal keys) keep
    # their insertion order, tombstones (row -1) are dropped, the buckets are emptied
    from cans.kvdb import _kernels as K
    from cans.kvdb.kvector import _SLOT

    rng = np.random.default_rng(55)
    nb, cap = 64, 32
    slots = np.empty(nb * cap, dtype=_SLOT[np.dtype(key_dtype).name])
    bkeys, brows = slots["k"], slots["r"]
    bcnt = np.zeros(nb, dtype=np.int32)
    y = np.round(rng.uniform(0, 1, 1500), 2)  # about 100 distinct keys: many ties
    rows = np.arange(y.shape[0], dtype=np.int32)
    stop = int(K.l0_insert(bkeys, brows, bcnt, 0.0, float(nb), y, rows, 0, key_dtype == np.float32))
    assert 0 < stop <= y.shape[0] and bcnt.sum() == stop
    used = (np.arange(nb * cap) % cap) < np.repeat(bcnt, cap)
    dead = rng.choice(np.flatnonzero(used), 40, replace=False)
    gone = set(brows[dead].tolist())
    brows[dead] = -1
    dys = np.empty(stop, dtype=key_dtype)
    drows = np.empty(stop, dtype=np.int32)
    end = int(K.l0_flush(bkeys, brows, bcnt, dys, drows, 0))
    keep = np.array([r for r in range(stop) if r not in gone], dtype=np.int64)
    keys = y[keep].astype(key_dtype)
    order = np.argsort(keys, kind="stable")
    assert end == keep.shape[0] and not bcnt.any()
    assert np.array_equal(dys[:end], keys[order])
    assert np.array_equal(drows[:end], keep[order])


def test_nd_insert_outside_the_box_rebuilds_and_reads_store_rows_by_column():
    rng = np.random.default_rng(56)
    pts = rng.uniform(0, 10, (400, 2))
    nd = NDIndex(pts, load=1.0, allowance_threshold=1.0)
    # rows of a (b, 4) table whose columns 3 and 1 are the point coordinates
    table = rng.uniform(0, 10, (50, 4))
    table[:, 3] = np.clip(table[:, 3], pts[:, 0].min(), pts[:, 0].max())
    table[:, 1] = np.clip(table[:, 1], pts[:, 1].min(), pts[:, 1].max())
    dims = np.array([3, 1], dtype=np.int64)
    assert nd.insert(table, np.arange(400, 450, dtype=np.int32), dims) is False
    assert nd.n_static_builds == 1 and len(nd) == 450
    # one point beyond the box: nothing goes in by the dynamic path, the index is rebuilt
    far = table[:3].copy()
    far[1, 3] = 11.0
    assert nd.insert(far, np.arange(450, 453, dtype=np.int32), dims) is True
    assert nd.n_static_builds == 2 and len(nd) == 453 and nd.n_ovf == 0
    every = np.vstack([pts, table[:, [3, 1]], far[:, [3, 1]]])
    for _ in range(30):
        c = rng.uniform(0, 11, 2)
        lo, hi = c - 2.0, c + 2.0
        flat, _ = nd.search_many(every, np.array([0, 1]), lo[None], hi[None], np.zeros(1, np.int64))
        want = np.flatnonzero(np.all((every >= lo) & (every <= hi), axis=1))
        assert np.array_equal(np.sort(flat), want)
