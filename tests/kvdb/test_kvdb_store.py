"""The Store: public API, exactness against brute force, bad input leaves it unchanged."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from cans.config.errors import CansError, InputError
from cans.config.kvdb import KvdbConfig
from cans.kvdb.errors import UnknownIdError, UnknownMetricError
from cans.kvdb.store import Store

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


def _truth(values: dict[int, np.ndarray], lo, hi) -> list[int]:
    lo = np.where(np.isnan(lo), -np.inf, lo)
    hi = np.where(np.isnan(hi), np.inf, hi)
    return sorted(i for i, v in values.items() if np.all(v >= lo) and np.all(v <= hi))


def test_add_get_search_nearest_roundtrip():
    s = Store(METRICS)
    rng = np.random.default_rng(0)
    v = _workload(rng, 50)
    ids = s.add(v, None, ["ellipsoid"] * 25 + ["prism"] * 25, n_obs=np.arange(1, 51), last_seen=2.5)
    assert ids.tolist() == list(range(50)) and len(s) == 50
    r = s.get([3, 30])
    assert r.kinds == ("ellipsoid", "prism") and np.array_equal(r.values, v[[3, 30]])
    assert r.n_obs.tolist() == [4, 31] and r.last_seen.tolist() == [2.5, 2.5]
    # default uncertainties are the configured database ones (Table V.1)
    assert r.sigmas[0].tolist() == [0.1, 0.1, 0.1, 130.0, 130.0, 130.0]
    c = v[7]
    half = np.array([0.1, 0.1, 0.1, 20, 20, 20])
    got = s.search(c - half, c + half)
    assert 7 in got and got.tolist() == _truth(dict(enumerate(v)), c - half, c + half)
    assert s.nearest(c + 1e-3, np.ones(6), got) == 7
    # NaN values are ignored by nearest, weights scale the metrics
    q = np.full(6, np.nan)
    q[0] = v[1, 0]
    assert s.nearest(q, np.ones(6), [1, 2]) == 1
    # ids are never reused
    s.remove([49])
    assert s.add(v[:1], None, "prism").tolist() == [50]
    with pytest.raises(UnknownIdError, match="49"):
        s.get([49])


def test_search_many_matches_search_and_stats_count_queries():
    rng = np.random.default_rng(1)
    s = Store(METRICS)
    v = _workload(rng, 3000)
    s.add(v, None, "ellipsoid")
    c = v[rng.integers(0, 3000, 100)] + rng.normal(0, 0.02, (100, 6))
    half = np.array([0.1, 0.1, 0.1, 20, 20, 20])
    lo, hi = c - half, c + half
    lo[:10, :3] = np.nan  # colour-only queries: a 1-D index answers
    hi[10:20, 3:] = np.nan
    res = s.search_many(lo, hi)
    lo_, hi_ = np.where(np.isnan(lo), -np.inf, lo), np.where(np.isnan(hi), np.inf, hi)
    for i in range(100):
        inside = np.all((v >= lo_[i]) & (v <= hi_[i]), axis=1)
        assert res[i].tolist() == np.flatnonzero(inside).tolist()
    flat, off = s.search_many_flat(lo, hi)
    assert np.array_equal(np.concatenate(res), flat) and off[-1] == flat.size
    assert s.stats.queries.get("nd", 0) >= 80
    assert sum(v for k, v in s.stats.queries.items() if k != "nd") >= 10


def test_dynamic_inserts_and_rebuild_counters():
    rng = np.random.default_rng(2)
    cfg = KvdbConfig(allowance_threshold=0.1, nd_metrics=["x", "y", "z"])
    s = Store(METRICS, cfg)
    s.add(_workload(rng, 2000), None, "ellipsoid")
    base = dict(s.stats.static_rebuilds)
    for _ in range(5):
        b = _workload(rng, 20)
        b[:, :] = np.clip(b, [0.5, 0.5, 0.2, 5, -90, -90], [19.5, 19.5, 2.8, 95, 90, 90])
        s.add(b, None, "prism")
    # 100 rows into 2000: inserts go to the dynamic parts and never count in A
    assert s.stats.static_rebuilds == base
    assert s.stats.dynamic_inserts["x"] == 100 and s.stats.dynamic_inserts["nd"] == 100
    assert all(a == 0 for k, a in s.allowance().items() if k != "nd")
    # removals do count: 250 of ~2100 static entries pass A = 0.1, and the next insert into
    # each 1-D index rebuilds it (the N-D index frees the slots, which later points reuse)
    s.remove(s.ids()[:250])
    assert all(0.12 < a < 0.13 for k, a in s.allowance().items() if k != "nd")
    assert s.stats.static_rebuilds == base
    b = np.clip(_workload(rng, 20), [0.5, 0.5, 0.2, 5, -90, -90], [19.5, 19.5, 2.8, 95, 90, 90])
    s.add(b, None, "prism")
    assert all(s.stats.static_rebuilds[k] == base[k] + (k != "nd") for k in base)
    assert all(a == 0 for a in s.allowance().values())


def test_moves_that_pass_the_allowance_rebuild_each_changed_index_once():
    rng = np.random.default_rng(21)
    cfg = KvdbConfig(allowance_threshold=0.1, nd_metrics=["x", "y", "z"])
    s = Store(METRICS, cfg)
    ids = s.add(_workload(rng, 400), None, "ellipsoid")
    s.remove(ids[::7])  # dead rows: the rebuilt indices must leave them out
    s.rebuild(compact=False)  # fold those deletes (A back to 0), keep the dead rows
    model = {int(i): v for i, v in zip(s.ids(), s.get(s.ids()).values, strict=True)}
    base = dict(s.stats.static_rebuilds)
    # 5 moves inside the extremes: 10 changes into ~342 entries, dynamic
    small = s.ids()[:5]
    v = np.clip(s.get(small).values + 0.01, [0.5, 0.5, 0.2, 5, -90, -90], [19, 19, 2.8, 95, 90, 90])
    v[:, 3] = s.get(small).values[:, 3]  # metric L unchanged: its index untouched
    s.update(small, v)
    model.update({int(i): row for i, row in zip(small, v, strict=True)})
    assert s.stats.static_rebuilds == base and s.stats.dynamic_inserts["x"] == 5
    # 30 moves: 60 changes pass A = 0.1 -> one static build of every changed index
    big = s.ids()[10:40]
    v = _workload(rng, 30)
    v[:, 3] = s.get(big).values[:, 3]
    s.update(big, v)
    model.update({int(i): row for i, row in zip(big, v, strict=True)})
    want = {k: base[k] + (0 if k == "L" else 1) for k in base}
    assert s.stats.static_rebuilds == want
    assert s.allowance()["x"] == 0 and s.stats.dynamic_inserts.get("L", 0) == 0
    for _ in range(40):
        c = rng.uniform([0, 0, 0, 0, -100, -100], [20, 20, 3, 100, 100, 100])
        lo, hi = c - [3, 3, 1, 30, 60, 60], c + [3, 3, 1, 30, 60, 60]
        assert s.search(lo, hi).tolist() == _truth(model, lo, hi)
        for j in range(6):  # every 1-D index on its own
            lj, hj = np.full(6, np.nan), np.full(6, np.nan)
            lj[j], hj[j] = lo[j], hi[j]
            assert s.search(lj, hj).tolist() == _truth(model, lj, hj)


def test_bad_input_raises_a_cans_error_and_changes_nothing():
    rng = np.random.default_rng(3)
    s = Store(METRICS)
    v = _workload(rng, 20)
    s.add(v, None, "ellipsoid")
    before = s.rows()
    bad_values = v[:2].copy()
    bad_values[1, 3] = np.nan
    inf_values = v[:2].copy()
    inf_values[0, 0] = np.inf
    cases = [
        (lambda: s.add(bad_values, None, "ellipsoid"), InputError, "finite"),
        (lambda: s.add(inf_values, None, "ellipsoid"), InputError, "finite"),
        (lambda: s.add(v[:2, :5], None, "ellipsoid"), InputError, r"shape \(\*, 6\)"),
        (lambda: s.add(v[:2], None, ["ellipsoid", "cube"]), InputError, "cube"),
        (lambda: s.add(v[:2], None, ["ellipsoid"]), InputError, "2 kinds"),
        (lambda: s.add(v[:2], -np.ones((2, 6)), "prism"), InputError, ">= 0"),
        (lambda: s.add(v[:2].astype(str), None, "prism"), InputError, "dtype"),
        (lambda: s.update([0, 1], bad_values), InputError, "finite"),
        (lambda: s.update([0, 99], v[:2]), UnknownIdError, "99"),
        (lambda: s.update([0, 0], v[:2]), InputError, "duplicate"),
        (lambda: s.update([0.5], v[:1]), InputError, "integer"),
        (lambda: s.remove([5, 123]), UnknownIdError, "123"),
        (lambda: s.search(np.zeros(6), -np.ones(6)), InputError, "lo > hi for metric 'x'"),
        (lambda: s.search(np.zeros(5), np.ones(5)), InputError, "shape"),
        (lambda: s.search_many(np.zeros((2, 6)), np.ones((3, 6))), InputError, "shape"),
        (lambda: s.nearest(v[0], np.ones(6), []), InputError, "at least one"),
        (lambda: s.nearest(v[0], -np.ones(6), [1]), InputError, ">= 0"),
        (lambda: s.column("w"), UnknownMetricError, "'w'"),
        (lambda: s.rebuild(["w"]), UnknownMetricError, "'w'"),
        (lambda: Store(["x", "x"]), InputError, "duplicate"),
        (lambda: Store(["x y"]), InputError, "identifier"),
        (lambda: Store([]), InputError, "at least one"),
    ]
    for fn, exc, match in cases:
        with pytest.raises(exc, match=match):
            fn()
        assert issubclass(exc, CansError)
    after = s.rows()
    assert np.array_equal(before.values, after.values) and np.array_equal(before.ids, after.ids)
    assert len(s) == 20 and s.next_id == 20
    assert s.search(np.full(6, np.nan), np.full(6, np.nan)).tolist() == list(range(20))


def test_remove_everything_and_compaction_keep_ids():
    rng = np.random.default_rng(4)
    s = Store(METRICS)
    s.add(_workload(rng, 100), None, "ellipsoid")
    s.remove(np.arange(0, 100, 2))
    s.rebuild()  # compacts the table
    assert s.stats.compactions == 1 and len(s) == 50
    assert s.ids().tolist() == list(range(1, 100, 2))
    s.remove(s.ids())
    assert len(s) == 0 and s.search(np.full(6, np.nan), np.full(6, np.nan)).size == 0
    assert s.add(_workload(rng, 1), None, "prism").tolist() == [100]


def test_deferred_upkeep_takes_a_batch_in_one_step_per_index():
    rng = np.random.default_rng(22)
    cfg = KvdbConfig(allowance_threshold=0.1, nd_metrics=["x", "y", "z"])
    s = Store(METRICS, cfg)
    s.add(_workload(rng, 600), None, "ellipsoid")
    model = {int(i): v for i, v in zip(s.ids(), s.get(s.ids()).values, strict=True)}
    inner = np.clip(_workload(rng, 8), [1, 1, 0.2, 5, -90, -90], [19, 19, 2.8, 95, 90, 90])

    def check():
        for _ in range(30):
            c = rng.uniform([0, 0, 0, 0, -100, -100], [20, 20, 3, 100, 100, 100])
            lo, hi = c - [4, 4, 1, 30, 60, 60], c + [4, 4, 1, 30, 60, 60]
            assert s.search(lo, hi).tolist() == _truth(model, lo, hi)

    # a small batch (4 moves, 8 adds, 3 removals: 19 changes into 600) stays dynamic, and the
    # table sees every change at once while the indices wait
    base = dict(s.stats.static_rebuilds)
    with s.deferred():
        ids = s.add(inner, None, "prism")
        model.update({int(i): v for i, v in zip(ids, inner, strict=True)})
        mv = s.ids()[:4]
        v = np.clip(s.get(mv).values + 0.05, 1, 19)
        s.update(mv, v)
        model.update({int(i): r for i, r in zip(mv, v, strict=True)})
        s.update(ids[:2], inner[:2] + 0.1)  # rows added in the same block, moved again
        model.update({int(i): r for i, r in zip(ids[:2], inner[:2] + 0.1, strict=True)})
        s.remove([int(ids[2]), 10, 11])  # one added in the block, two older
        for i in (int(ids[2]), 10, 11):
            del model[i]
        assert np.array_equal(s.get(mv).values, v) and len(s) == len(model)
        assert s.stats.dynamic_inserts.get("x", 0) == 0  # nothing applied yet
    assert s.stats.static_rebuilds == base
    assert s.stats.dynamic_inserts["x"] == 4 + 7 and s.stats.dynamic_inserts["nd"] == 4 + 7
    check()
    # a big batch: one static build per index, however many calls made it
    with s.deferred():
        for k in range(6):
            mv = s.ids()[20 + 10 * k : 30 + 10 * k]
            v = _workload(rng, 10)
            s.update(mv, v)
            model.update({int(i): r for i, r in zip(mv, v, strict=True)})
        with s.deferred():  # nested: applied when the outer block ends
            s.remove(s.ids()[100:103])
        for i in list(model)[100:103]:
            del model[i]
        assert s.stats.static_rebuilds == base
        check()  # a search inside the block brings the indices up to date first
        s.remove(s.ids()[200:202])
        for i in list(model)[200:202]:
            del model[i]
    # the 1-D indices: 63 removals from ~600 static entries pass A = 0.1; the N-D index takes
    # the moves into free slots of their cells (its A counts chained points only)
    assert all(s.stats.static_rebuilds[k] == base[k] + (k != "nd") for k in base)
    check()


coords = st.floats(0, 10, allow_nan=False, width=32)


class StoreMachine(RuleBasedStateMachine):
    """Any sequence of add / update / remove / rebuild keeps search equal to brute force."""

    def __init__(self):
        super().__init__()
        cfg = KvdbConfig(allowance_threshold=0.3, nd_metrics=["x", "y"], nd_load=2.0)
        self.store = Store(["x", "y", "c"], cfg)
        self.model: dict[int, np.ndarray] = {}
        self.deferrals = contextlib.ExitStack()
        self.depth = 0

    @precondition(lambda self: self.depth < 2)
    @rule()
    def begin_deferred(self):
        self.deferrals.enter_context(self.store.deferred())
        self.depth += 1

    @precondition(lambda self: self.depth > 0)
    @rule()
    def end_deferred(self):
        self.deferrals.close()  # leaves every open block (the indices catch up)
        self.depth = 0
        assert not self.store._pend_old and not self.store._pend_new

    def teardown(self):
        self.deferrals.close()

    @rule(rows=st.lists(st.tuples(coords, coords, coords), min_size=1, max_size=6))
    def add(self, rows):
        v = np.round(np.array(rows, dtype=float), 1)  # rounding makes ties common
        ids = self.store.add(v, None, "ellipsoid")
        for i, row in zip(ids.tolist(), v, strict=True):
            self.model[i] = row

    @precondition(lambda self: self.model)
    @rule(data=st.data())
    def update(self, data):
        keys = sorted(self.model)
        pick = data.draw(st.lists(st.sampled_from(keys), min_size=1, max_size=4, unique=True))
        v = np.round(
            np.array(data.draw(st.lists(st.tuples(coords, coords, coords), min_size=len(pick),
                                        max_size=len(pick))), dtype=float), 1
        )  # fmt: skip
        keep = data.draw(st.booleans())
        if keep:  # some columns unchanged
            v[:, 0] = [self.model[i][0] for i in pick]
        self.store.update(pick, v)
        for i, row in zip(pick, v, strict=True):
            self.model[i] = row

    @precondition(lambda self: self.model)
    @rule(data=st.data())
    def remove(self, data):
        keys = sorted(self.model)
        pick = data.draw(st.lists(st.sampled_from(keys), min_size=1, max_size=3, unique=True))
        self.store.remove(pick)
        for i in pick:
            del self.model[i]

    @rule(compact=st.booleans(), from_table=st.booleans())
    def rebuild(self, compact, from_table):
        self.store.rebuild(compact=compact, from_table=from_table)

    @rule()
    def resort(self):
        self.store.resort()

    @rule(
        c=st.tuples(coords, coords, coords),
        w=st.tuples(st.floats(0, 4), st.floats(0, 4), st.floats(0, 12)),
        open_side=st.sampled_from(
            [None, (0, "lo"), (1, "hi"), (2, "lo"), (2, "hi"), (0, "only"), (2, "only"), "all"]
        ),
    )
    def search(self, c, w, open_side):
        c = np.round(np.array(c), 1)
        lo = c - np.array(w)
        hi = c + np.array(w)
        if open_side == "all":
            lo[:] = hi[:] = np.nan
        elif open_side is not None:
            j, side = open_side
            if side == "only":  # every other metric unbounded
                keep = np.arange(3) == j
                lo[~keep] = hi[~keep] = np.nan
            else:
                (lo if side == "lo" else hi)[j] = np.nan
        want = _truth(self.model, lo, hi)
        # the index path (scan_work 0) and the direct scan of small tables, one box and a
        # batch of two
        cfg = self.store.config
        for work in (0, 10**9):
            self.store.config = cfg.model_copy(update={"scan_work": work})
            assert self.store.search(lo, hi).tolist() == want
            rows, n_match = self.store.search_rows(lo, hi, limit=2)
            assert rows.ids.tolist() == want[:2] and n_match == len(want)
            flat, off = self.store.search_many_flat(np.stack([lo, lo]), np.stack([hi, hi]))
            assert flat.tolist() == want + want and off.tolist() == [0, len(want), 2 * len(want)]
        self.store.config = cfg
        assert self.store.brute_force(lo, hi).tolist() == want

    @invariant()
    def sizes_agree(self):
        assert len(self.store) == len(self.model)
        assert self.store.ids().tolist() == sorted(self.model)


StoreMachine.TestCase.settings = settings(
    max_examples=60,
    stateful_step_count=30,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
TestStoreMachine = StoreMachine.TestCase


def test_float32_keys_threads_and_float64_keys_give_identical_results():
    rng = np.random.default_rng(8)
    v = np.round(rng.uniform(0, 2, (60000, 3)), 3)  # many ties and values on the bounds
    stores = [
        Store(["x", "y", "c"], KvdbConfig(nd_metrics=["x", "y"], float32_keys=f, build_threads=t))
        for f, t in ((False, 1), (True, 1), (True, 0))
    ]
    for s in stores:
        s.add(v, None, "ellipsoid")
        s.remove(np.arange(0, 60000, 7))
        s.update(np.arange(1, 600, 7), v[:86] + 0.001)
    c = np.round(v[rng.integers(0, 60000, 200)], 3)
    w = np.array([0.01, 0.01, 2.0])
    lo, hi = c - w, c + w
    lo[:50, :2] = np.nan  # colour-only: 1-D k-vectors
    ref = stores[0].search_many_flat(lo, hi)
    for s in stores[1:]:
        got = s.search_many_flat(lo, hi)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])
    assert stores[1]._kv[0].ys.dtype == np.float32 and stores[1]._nd.svals.dtype == np.float32
    # and the reference equals a brute-force scan
    for i in range(0, 200, 20):
        assert (
            stores[0].search(lo[i], hi[i]).tolist() == stores[0].brute_force(lo[i], hi[i]).tolist()
        )


def test_values_at_the_build_extremes_stay_dynamic_with_float32_keys():
    rng = np.random.default_rng(9)
    v = _workload(rng, 5000)
    s = Store(METRICS)
    s.add(v, None, "ellipsoid")
    base = dict(s.stats.static_rebuilds)
    edge = np.vstack([v.max(axis=0), v.min(axis=0)])  # exactly the build's y_max and y_min
    s.add(edge, None, "prism")
    assert s.stats.static_rebuilds == base
    assert s.search(edge[0], edge[0]).tolist() == [5000]
    above = v.max(axis=0) + 1.0
    s.add(above[None], None, "prism")  # beyond the grid's box: the N-D index rebuilds
    # (a 1-D index puts it in its last level-0 bucket, which holds everything above y_max)
    assert all(s.stats.static_rebuilds[k] == base[k] + (k == "nd") for k in base)


def test_nearest_many_equals_nearest_per_query():
    rng = np.random.default_rng(10)
    s = Store(METRICS)
    v = np.round(_workload(rng, 2000), 0)  # rounding makes distance ties
    s.add(v, None, "ellipsoid")
    obs = v[rng.integers(0, 2000, 60)] + rng.normal(0, 0.05, (60, 6))
    obs[::5, 3] = np.nan
    lo, hi = (
        obs - np.array([1.0, 1.0, 1.0, 30, 30, 30]),
        obs + np.array([1.0, 1.0, 1.0, 30, 30, 30]),
    )
    lo[::5, 3] = hi[::5, 3] = np.nan
    flat, off = s.search_many_flat(lo, hi)
    w = rng.uniform(0.5, 2.0, (60, 6))
    got = s.nearest_many(obs, w, flat, off)
    for i in range(60):
        cand = flat[off[i] : off[i + 1]]
        assert got[i] == (s.nearest(obs[i], w[i], cand) if cand.size else -1)
    assert (got >= 0).sum() > 30
    with pytest.raises(InputError, match="offsets"):
        s.nearest_many(obs, None, flat, off[:-1])
    with pytest.raises(UnknownIdError):
        s.nearest_many(obs[:1], None, np.array([99999]), np.array([0, 1]))


def test_search_by_metric_names_and_from_config():
    s = Store.from_config(KvdbConfig(metrics=["x", "y", "L"]))
    s.add([[1.0, 2.0, 50.0], [3.0, 2.0, 10.0], [1.5, 9.0, 55.0]], None, "prism")
    assert s.search_ranges({"x": (0.5, 2.0)}).tolist() == [0, 2]
    assert s.search_ranges({"x": (None, 2.0), "L": (52.0, None)}).tolist() == [2]
    with pytest.raises(UnknownMetricError, match="'w'"):
        s.search_ranges({"w": (0, 1)})
    with pytest.raises(InputError, match="expected \\(lo, hi\\)"):
        s.search_ranges({"x": 3})
    with pytest.raises(InputError, match="lo > hi"):
        s.search_ranges({"x": (2, 1)})


def test_extreme_finite_values_are_stored_and_found_exactly():
    s = Store(["x", "y", "z", "L"])
    v = np.array(
        [
            [1e300, 0.0, 1.0, 5.0],
            [-1e300, 1.0, 2.0, 6.0],
            [3.5e38, 2.0, 1e-300, 7.0],
            [0.0, 3.0, 0.0, -1e307],
        ]
    )
    s.add(v, None, "prism")
    boxes = [
        ([1e299, -1, 0, 0], [np.inf, 1, 2, 10]),
        ([-np.inf, -1, -1, -np.inf], [0, 5, 5, 10]),
        ([3e38, 1, 0, 0], [4e38, 3, 1e-299, 8]),
        ([np.nan] * 4, [np.nan] * 4),
    ]
    for lo, hi in boxes:
        assert s.search(lo, hi).tolist() == s.brute_force(lo, hi).tolist()
    assert s.search(*boxes[0]).tolist() == [0]
