"""``Store.search_rows`` (and the query agent's unchecked ``Store._query_rows``) return exactly
what ``Store.get(Store.search(lo, hi))`` returns, filtered by kind and cut at the limit: on
random stores with both kinds, removed rows, dynamic (not yet rebuilt) inserts and moves, an
open ``deferred`` batch, float32 and float64 keys, the direct scan of small tables, empty
stores and empty answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.kvdb import _kernels as K
from cans.kvdb.store import KINDS, Rows, Store

METRICS = list(KvdbConfig().metrics)  # the 16 default metrics, x y z first
M = len(METRICS)


def _expected(store: Store, lo, hi, kind, limit) -> tuple[Rows, int]:
    """The reference: search, then get, then the kind filter and the limit by hand."""
    ids = store.search(lo, hi)
    rows = store.get(ids)
    keep = [i for i, k in enumerate(rows.kinds) if kind is None or k == kind]
    n_match = len(keep)
    keep = keep[: len(keep) if limit is None else limit]
    return store.get(ids[keep]), n_match


def _assert_rows_equal(got: Rows, want: Rows) -> None:
    assert got.ids.dtype == np.int64 and got.n_obs.dtype == np.int64
    assert got.values.dtype == np.float64 and got.values.shape == want.values.shape
    np.testing.assert_array_equal(got.ids, want.ids)
    assert got.kinds == want.kinds and type(got.kinds) is tuple
    np.testing.assert_array_equal(got.values, want.values)
    np.testing.assert_array_equal(got.sigmas, want.sigmas)
    np.testing.assert_array_equal(got.n_obs, want.n_obs)
    np.testing.assert_array_equal(got.last_seen, want.last_seen)


def _check(store: Store, lo, hi, kind, limit) -> int:
    """search_rows and _query_rows against the reference; returns the answer's size."""
    want, n_want = _expected(store, lo, hi, kind, limit)
    got, n_got = store.search_rows(lo, hi, kind=kind, limit=limit)
    assert n_got == n_want
    _assert_rows_equal(got, want)
    # the unchecked path, on the bounds in the form the query agent builds
    los = np.where(np.isnan(lo), -np.inf, lo)[None, :]
    his = np.where(np.isnan(hi), np.inf, hi)[None, :]
    bounded = np.flatnonzero(np.isfinite(los[0]) | np.isfinite(his[0])).astype(np.int64)
    code = -1 if kind is None else KINDS.index(kind)
    lim = np.iinfo(np.int64).max if limit is None else limit
    rows, ids, kinds, values, n_obs, n_match = store._query_rows(los, his, bounded, code, lim)
    assert n_match == n_want and type(kinds) is list
    np.testing.assert_array_equal(ids, want.ids)
    assert tuple(kinds) == want.kinds
    np.testing.assert_array_equal(values, want.values)
    np.testing.assert_array_equal(n_obs, want.n_obs)
    np.testing.assert_array_equal(store._ids[rows], want.ids)
    for a in (ids, n_obs, values):
        assert a.flags.c_contiguous
    return len(want)


def _box(rng: np.random.Generator, store: Store, form: int):
    """A box around a stored row (or anywhere): x y z, one metric, one side, nothing bounded,
    colour only, or a far-away box that matches nothing."""
    vals = store.rows().values
    c = vals[rng.integers(vals.shape[0])] if vals.shape[0] else rng.uniform(0, 5, M)
    w = rng.uniform(0.05, 2.0, M)
    lo, hi = c - w, c + w
    if form == 0:  # the association box: x y z bounded, the rest NaN
        lo[3:] = hi[3:] = np.nan
    elif form == 1:  # one metric
        j = rng.integers(M)
        keep = np.arange(M) == j
        lo[~keep] = hi[~keep] = np.nan
    elif form == 2:  # one side of one metric, x bounded on the other
        lo[:] = hi[:] = np.nan
        j = rng.integers(M)
        (lo if rng.integers(2) else hi)[j] = c[j]
        hi[0] = c[0] + 1.0
    elif form == 3:  # nothing bounded: every live row
        lo[:] = hi[:] = np.nan
    elif form == 4:  # the bench query: x and y
        lo[2:] = hi[2:] = np.nan
    elif form == 5:  # far away: no row
        lo[:] = hi[:] = np.nan
        lo[0], hi[0] = 1e6, 1e6 + 1
    return lo, hi


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.sampled_from([0, 1, 7, 60, 400]),
    removed=st.floats(0.0, 0.95),
    n_dynamic=st.integers(0, 30),
    float32_keys=st.booleans(),
    scan_work=st.sampled_from([0, 10**9]),
    open_batch=st.booleans(),
)
def test_search_rows_equals_search_then_get(
    seed, n, removed, n_dynamic, float32_keys, scan_work, open_batch
):
    rng = np.random.default_rng(seed)
    cfg = KvdbConfig(float32_keys=float32_keys, scan_work=scan_work, allowance_threshold=0.5)
    store = Store(METRICS, cfg)
    kinds_all = rng.choice(KINDS, size=n + n_dynamic).tolist()
    if rng.integers(3) == 0:  # sometimes one kind only (the reply's shortcut)
        kinds_all = [KINDS[rng.integers(2)]] * len(kinds_all)

    def table(k):
        return rng.uniform(0, 5, (k, M)).round(1)  # ties and boundary hits

    if n:
        store.add(table(n), None, kinds_all[:n], n_obs=rng.integers(1, 50, n))
        store.rebuild()
        dead = rng.choice(store.ids(), size=int(removed * n), replace=False)
        store.remove(dead)  # tombstones in every index
    if n_dynamic:
        # after the static build: dynamic parts (1-D side lists, N-D overflow chains)
        store.add(table(n_dynamic), None, kinds_all[n:], last_seen=rng.uniform(0, 9, n_dynamic))
        if len(store):
            live = store.ids()
            moved = rng.choice(live, size=min(len(live), 5), replace=False)
            store.update(moved, table(moved.shape[0]))  # moves, maybe rebuilding some index
    with store.deferred():
        if open_batch and len(store):  # pending changes: the search must flush them first
            store.update(store.ids()[:3], table(min(3, len(store))))
            store.add(table(2), None, "prism")
        sizes = []
        for form in range(6):
            lo, hi = _box(rng, store, form)
            for kind, limit in ((None, None), ("prism", None), ("ellipsoid", 3), (None, 0)):
                sizes.append(_check(store, lo, hi, kind, limit))
    assert sizes[-4:] == [0, 0, 0, 0]  # the far box


def test_search_rows_on_the_bench_store_uses_each_index_and_matches():
    """Both compiled paths (N-D and 1-D) and the limit, on a 2000-row store like the bench's."""
    rng = np.random.default_rng(5)
    store = Store(METRICS)
    store.add(rng.uniform(-5, 5, (2000, M)), None, rng.choice(KINDS, 2000).tolist())
    store.remove(rng.choice(store.ids(), 100, replace=False))
    store.add(rng.uniform(-5, 5, (50, M)), None, "prism")  # dynamic entries
    before = dict(store.stats.queries)
    total = 0
    for i in range(40):
        c = (i % 17) * 0.5 - 4.0
        lo = np.full(M, np.nan)
        hi = np.full(M, np.nan)
        if i % 2:
            lo[:2], hi[:2] = (c, -1.0), (c + 1.0, 1.0)  # the bench query
        else:
            lo[:3], hi[:3] = (c, c, c), (c + 0.3, c + 0.3, c + 0.3)  # a small x y z box
        for kind in (None, "ellipsoid", "prism"):
            total += _check(store, lo, hi, kind, None)
            _check(store, lo, hi, kind, 5)
    used = {k for k, v in store.stats.queries.items() if v > before.get(k, 0)}
    assert {"nd", "x"} <= used  # both kinds of index answered
    assert total > 1000


def test_search_rows_validates_its_input():
    store = Store(["x", "y"])
    store.add([[0.0, 1.0], [2.0, 3.0]], None, ["ellipsoid", "prism"])
    lo, hi = np.array([-1.0, np.nan]), np.array([5.0, np.nan])
    rows, n = store.search_rows(lo, hi)
    assert rows.ids.tolist() == [0, 1] and rows.kinds == ("ellipsoid", "prism") and n == 2
    rows, n = store.search_rows(lo, hi, kind="prism", limit=0)
    assert len(rows) == 0 and n == 1
    cases = [
        (dict(lo=[0.0], hi=[1.0, 2.0]), "shape"),
        (dict(lo=[2.0, np.nan], hi=[1.0, np.nan]), "lo > hi"),
        (dict(lo=lo, hi=hi, kind="cube"), "kind"),
        (dict(lo=lo, hi=hi, kind=1), "kind"),
        (dict(lo=lo, hi=hi, limit=-1), "limit"),
        (dict(lo=lo, hi=hi, limit=2.5), "limit"),
        (dict(lo=lo, hi=hi, limit=True), "limit"),
    ]
    for kw, text in cases:
        a, b = kw.pop("lo"), kw.pop("hi")
        with pytest.raises(InputError, match=text):
            store.search_rows(a, b, **kw)


def test_gather_rows_kernel_against_numpy():
    rng = np.random.default_rng(2)
    n, m = 50, 4
    kinds = rng.integers(0, 2, n).astype(np.int8)
    ids = np.arange(100, 100 + n, dtype=np.int64)
    vals = rng.normal(size=(n, m))
    n_obs = rng.integers(1, 9, n).astype(np.int64)
    rows = np.sort(rng.choice(n, 20, replace=False)).astype(np.int32)
    for code in (-1, 0, 1):
        for limit in (0, 3, 100):
            v, cols, n_match, n_prism = K.gather_rows(rows, kinds, code, limit, ids, vals, n_obs)
            keep = rows if code < 0 else rows[kinds[rows] == code]
            assert n_match == keep.shape[0]
            keep = keep[:limit]
            np.testing.assert_array_equal(v, vals[keep])
            np.testing.assert_array_equal(
                cols, np.stack([ids[keep], n_obs[keep], kinds[keep], keep])
            )
            assert n_prism == int((kinds[keep] == 1).sum())
