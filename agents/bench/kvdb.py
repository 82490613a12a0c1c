"""k-vector store: the thesis's timing study to N = 10^6 and a side-by-side against peers.

``cans bench kvdb [--json] [--sizes N ...] [--plot FILE] [--single-calls C]``

Part 1 (thesis section IV.E, Fig. IV.6-IV.7, Table IV.3): every operation of Figures
IV.2-IV.4 timed against N, each fitted with the complexity the thesis predicted (eqs.
4.5-4.9, with an added constant) and scored by the NRMSE of eq. 4.10; the log-log slope
(the measured exponent of N) is printed too.

Part 2: the thesis's data-association workload (x, y uniform in [0, 20] m, z in [0, 3] m,
L in [0, 100], u and v in [-100, 100]; boxes of +-0.1 m on x y z and +-20 on L u v centred
near existing features; batches of 1000) answered on the same data and boxes by the store
and by a brute-force numpy scan, per-metric ``np.searchsorted`` plus intersection (the
thesis's method), scipy's cKDTree (box = L-inf ball of the scaled data), rtree
(libspatialindex, 3-D index on x y z then an exact filter) and SQLite's R*Tree (3-D, joined
with a float64 table for the exact filter; SQLite's R*Tree has at most 5 dimensions and
float32 boxes). Every result is compared with a brute-force truth. Also: dynamic insert
rows/s (batches of 1000), full rebuild milliseconds, and memory against the raw float64 table.

Part 3 (``--single-calls C``): the median and p99 of C single ``Store.search`` calls (no
batch) on stores of ``--single-sizes`` rows with the 16 default metrics, bounded on x y z only
(the realtime query of issue 7), beside the same calls answered by the store's direct scan of
the bounded columns (``config.scan_work``) and by a numpy scan.

Every timing is the best of ``--repeat`` runs after a warm-up that compiles every kernel.
Timings on a shared machine are noisy; ratios against a peer measured in the same run are the
figures to read.
"""

from __future__ import annotations

import argparse

from cans.config.metrics import CENTROID, LUV

METRICS = CENTROID + LUV
HALF = (0.1, 0.1, 0.1, 20.0, 20.0, 20.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cans bench kvdb``."""
    parser.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[1000, 10000, 100000, 1000000],
        help="store sizes N (rows)",
    )
    parser.add_argument("--queries", type=int, default=1000, help="queries per batch")
    parser.add_argument(
        "--subset",
        type=int,
        default=50,
        help="queries timed for the slow peers (brute force, searchsorted + intersection)",
    )
    parser.add_argument(
        "--peers",
        nargs="*",
        default=["brute", "intersect", "ckdtree", "rtree", "sqlite"],
        choices=["brute", "intersect", "ckdtree", "rtree", "sqlite"],
        help="peers of the side-by-side",
    )
    parser.add_argument(
        "--peer-max-n",
        type=int,
        default=1000000,
        help="largest N at which rtree and SQLite (slow to build) are run",
    )
    parser.add_argument(
        "--single-calls",
        type=int,
        default=0,
        help="also time this many single Store.search calls per store (0: skip), the realtime "
        "query of issue 7",
    )
    parser.add_argument(
        "--single-sizes",
        type=int,
        nargs="+",
        default=[500, 5000],
        help="store sizes of the single-call timing (rows)",
    )
    parser.add_argument(
        "--sustain-rows",
        type=int,
        default=1000000,
        help="sustained inserts: rows inserted in batches of 1000 into a store of the largest "
        "--sizes N, reported per window of --sustain-window rows beside cKDTree rebuilds "
        "(0: skip)",
    )
    parser.add_argument(
        "--sustain-window", type=int, default=100000, help="rows per window of --sustain-rows"
    )
    parser.add_argument("--repeat", type=int, default=5, help="repeats per timing (best of)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the workload")
    parser.add_argument(
        "--plot", default="kvdb_bench.png", help="PNG of time against N ('' for none)"
    )


# ============================================================================ helpers


def _workload(rng, n):
    import numpy as np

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


def _boxes(rng, values, q):
    import numpy as np

    c = values[rng.integers(0, values.shape[0], q)]
    c = c + rng.normal(0, 1, c.shape) * np.array([0.03, 0.03, 0.03, 5.0, 5.0, 5.0])
    half = np.array(HALF)
    return c, c - half, c + half


def _timeit(fn, repeat, cpu=None):
    """Best of ``repeat`` runs (the least disturbed on a shared machine) and the last result.

    With a dict ``cpu``, the best process CPU time is stored in ``cpu["s"]`` too: on an
    oversubscribed machine it excludes the time the process waited for a core.
    """
    import time

    out = []
    outc = []
    res = None
    for _ in range(max(1, repeat)):
        c = time.process_time()
        t = time.perf_counter()
        res = fn()
        out.append(time.perf_counter() - t)
        outc.append(time.process_time() - c)
    if cpu is not None:
        cpu["s"] = min(outc)
    return min(out), res


def _warmup():
    """Run every compiled path once on a tiny store so that no timing includes compilation."""
    import numpy as np

    from cans.config.kvdb import KvdbConfig
    from cans.kvdb import ops
    from cans.kvdb.store import Store

    rng = np.random.default_rng(123)
    for cfg in (KvdbConfig(), KvdbConfig(build_threads=0)):
        s = Store(METRICS, cfg)
        v = _workload(rng, 3000)
        s.add(v, None, "ellipsoid")
        s.add(np.clip(_workload(rng, 10), v.min(0), v.max(0)), None, "prism")
        s.update([1, 2], v[:2] + 1e-3)
        s.remove([3])
        lo, hi = v[:20] - np.array(HALF), v[:20] + np.array(HALF)
        lo[:5, :3] = np.nan
        s.search_many_flat(lo, hi)
        s.search_many(lo, hi)
        s.nearest(v[0], np.ones(6), [0, 1])
        f, o = s.search_many_flat(lo, hi)
        s.nearest_many(v[:20], np.ones(6), f, o)
        b = ops.Buffer(METRICS)
        b.add(v[:5], np.ones((5, 6)), "prism", [0, 1, -1, -1, 1])
        ops.collapse_buffer(b)
        s.rebuild(compact=False)
        s.rebuild()
        # the log-structured dynamic part: level-0 flushes, run merges (with tombstones) and
        # the fold into the static part, each with a search in between
        s = Store(METRICS, cfg)
        s.add(v[:200], None, "ellipsoid")
        for _ in range(12):
            ids = s.add(np.clip(_workload(rng, 100), v.min(0), v.max(0)), None, "prism")
            s.remove(ids[:3])
            s.search_many_flat(lo, hi)
            s.search(lo[0], hi[0])


def _sustained(n, rows, window, batch, q, rng, repeat):
    """Sustained dynamic inserts (issue 15, item 5): ``rows`` rows in batches of ``batch``
    into a store of ``n`` rows, timed per window of ``window`` rows, each window followed by
    the association queries on the store and a cKDTree rebuilt over every row (the peer).

    Returns ``{"windows": [...], "summary": {...}}``; the store's answers are compared with
    the cKDTree's in every window and with the compiled full scan after the last one. Each
    window also gives the index and table bytes per row (``Store.nbytes``, allocated
    capacity), against the raw row (the float64 metric values: 8 bytes per metric).
    """
    import time

    import numpy as np
    from scipy.spatial import cKDTree

    from cans.kvdb.reference import scan_boxes
    from cans.kvdb.store import Store

    values = _workload(rng, n)
    _, lo, hi = _boxes(rng, values, q)
    half = np.array(HALF)
    centre = (lo + hi) / 2 / half
    store = Store(METRICS)
    store.add(values, None, "ellipsoid")
    store.reserve(n + rows)
    mins, maxs = values.min(axis=0), values.max(axis=0)
    parts = [values]
    windows = []
    tot_wall = tot_cpu = 0.0
    for w in range(max(1, rows // window)):
        batches = [np.clip(_workload(rng, batch), mins, maxs) for _ in range(window // batch)]
        r0 = store.stats.total_static_rebuilds
        c0 = time.process_time()
        t0 = time.perf_counter()
        for b in batches:
            store.add(b, None, "prism")
        wall = time.perf_counter() - t0
        cpu_s = time.process_time() - c0
        tot_wall += wall
        tot_cpu += cpu_s
        parts.extend(batches)
        cpu: dict = {}
        t_q, (flat, off) = _timeit(lambda: store.search_many_flat(lo, hi), repeat, cpu)
        every = np.vstack(parts)
        t1 = time.perf_counter()
        tree = cKDTree(every / half)
        t_tree = time.perf_counter() - t1
        t_tq, res = _timeit(lambda t=tree: t.query_ball_point(centre, r=1.0, p=np.inf), 1)
        o = off.tolist()
        differ = sum(
            not np.array_equal(flat[o[i] : o[i + 1]], np.sort(np.asarray(res[i], dtype=np.int64)))
            for i in range(q)
        )
        kv = store._kv[0]
        nbytes = store.nbytes()
        windows.append(
            {
                "rows_inserted": (w + 1) * window,
                "store_rows": len(store),
                "rows_per_s": window / wall,
                "cpu_rows_per_s": window / cpu_s,
                "static_rebuilds": store.stats.total_static_rebuilds - r0,
                "runs_x": kv.n_runs,
                "us_per_query": t_q / q * 1e6,
                "cpu_us_per_query": cpu["s"] / q * 1e6,
                "ckdtree_rebuild_ms": t_tree * 1e3,
                "ckdtree_rebuild_rows_per_s": window / t_tree,
                "ckdtree_us_per_query": t_tq / q * 1e6,
                "differ_from_ckdtree": int(differ),
                "index_bytes_per_row": nbytes["index"] / len(store),
                "table_bytes_per_row": nbytes["table"] / len(store),
            }
        )
    every = np.vstack(parts)
    tf, tc = scan_boxes(every, lo, hi)
    flat, off = store.search_many_flat(lo, hi)
    exact = bool(np.array_equal(flat, tf) and np.array_equal(np.diff(off), tc))
    summary = {
        "n": n,
        "rows": len(windows) * window,
        "batch": batch,
        "rows_per_s": len(windows) * window / tot_wall,
        "cpu_rows_per_s": len(windows) * window / tot_cpu,
        "min_window_rows_per_s": min(x["rows_per_s"] for x in windows),
        "max_us_per_query": max(x["us_per_query"] for x in windows),
        "max_cpu_us_per_query": max(x["cpu_us_per_query"] for x in windows),
        "exact_at_end": exact,
        "differ_from_ckdtree": sum(x["differ_from_ckdtree"] for x in windows),
        # memory at the end against the raw row (the float64 metric values alone)
        "raw_row_bytes": 8 * len(METRICS),
        "index_bytes_per_row": windows[-1]["index_bytes_per_row"],
        "table_bytes_per_row": windows[-1]["table_bytes_per_row"],
        "max_index_bytes_per_row": max(x["index_bytes_per_row"] for x in windows),
        "rows_per_s_target": 2e6,
        "us_per_query_target": 2.0,
    }
    return {"windows": windows, "summary": summary}


def _fit(form: str, n, t, z):
    """Least-squares fit of a thesis complexity form; returns (coefficients, fitted)."""
    import numpy as np

    n = np.asarray(n, dtype=float)
    one = np.ones_like(n)
    cols = {
        "NZ + c (4.5)": [n * z, one],
        "constant (4.6, 4.7)": [one],
        "ZN log2 N + c (4.8)": [z * n * np.log2(n), one],
        "aN^2 + bN + c (4.9)": [n**2, n, one],
    }[form]
    a = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(a, t, rcond=None)
    return coef, a @ coef


def _nrmse(fitted, data):
    """Eq. 4.10: sqrt(mean(((Y - D) / D)^2))."""
    import numpy as np

    d = np.asarray(data, dtype=float)
    return float(np.sqrt(np.mean(((np.asarray(fitted) - d) / d) ** 2)))


def _slope(n, t):
    import numpy as np

    if len(n) < 2:
        return float("nan")
    return float(np.polyfit(np.log(n), np.log(np.maximum(t, 1e-12)), 1)[0])


# ============================================================================ part 1


FORMS = {
    "define_search_range": "NZ + c (4.5)",
    "search": "constant (4.6, 4.7)",
    "trim": "constant (4.6, 4.7)",
    "add_to_buffer": "constant (4.6, 4.7)",
    "collapse_buffer": "constant (4.6, 4.7)",
    "add_to_database": "constant (4.6, 4.7)",
    "update": "constant (4.6, 4.7)",
    "sort": "ZN log2 N + c (4.8)",
    "build": "aN^2 + bN + c (4.9)",
}


def _study_one(n, q, rng, repeat):
    """Times (seconds per batch of q features) of every operation at store size n."""
    import numpy as np

    from cans.kvdb import ops
    from cans.kvdb.ndindex import NDIndex
    from cans.kvdb.reference import build_kvector, sort_metric
    from cans.kvdb.store import Store

    values = _workload(rng, n)
    store = Store(METRICS)
    store.add(values, None, "ellipsoid")
    cfg = store.config
    obs = values[rng.integers(0, n, q)] + rng.normal(0, 0.01, (q, 6))
    sig = np.full((q, 6), 0.01)
    out = {}
    out["define_search_range"], (lo, hi) = _timeit(
        lambda: ops.define_search_range(obs, sig, METRICS, cfg), repeat
    )
    lo = obs - np.array(HALF)
    hi = obs + np.array(HALF)
    out["search"], (flat, off) = _timeit(lambda: store.search_many_flat(lo, hi), repeat)
    w = np.ones(6) / np.array(HALF)

    def trim_all():
        return store.nearest_many(obs, w, flat, off)

    out["trim"], matched = _timeit(trim_all, repeat)
    buf = ops.Buffer(METRICS)

    def to_buffer():
        buf.clear()
        buf.add(obs, sig, "ellipsoid", matched, stamp_s=1.0)

    out["add_to_buffer"], _ = _timeit(to_buffer, repeat)
    out["collapse_buffer"], col = _timeit(lambda: ops.collapse_buffer(buf, cfg), 1)
    store.reserve(n + 2 * q)
    known = col.ids[col.ids >= 0]
    moved = store.get(known).values + rng.normal(0, 0.005, (known.size, 6))
    moved = np.clip(moved, values.min(axis=0), values.max(axis=0))
    out["update"], _ = _timeit(lambda: store.update(known, moved), 1)
    new = np.clip(_workload(rng, q), values.min(axis=0), values.max(axis=0))
    out["add_to_database"], _ = _timeit(lambda: store.add(new, None, "prism"), 1)
    cols = [np.ascontiguousarray(values[:, j]) for j in range(6)]
    rows = np.arange(n, dtype=np.int32)

    def sort_all():
        return [sort_metric(c, rows) for c in cols]

    out["sort"], sorted_cols = _timeit(sort_all, repeat)

    def build_all():
        for ys, _ in sorted_cols:
            m = (ys[-1] - ys[0] + 2e-9) / max(n - 1, 1)
            build_kvector(ys, m, ys[0] - m - 1e-9)
        NDIndex(values[:, :3])

    out["build"], _ = _timeit(build_all, repeat)
    out["rebuild"], _ = _timeit(lambda: store.rebuild(compact=False), repeat)
    out["rebuild_from_table"], _ = _timeit(
        lambda: store.rebuild(compact=False, from_table=True), repeat
    )
    out["loop"] = sum(out[k] for k in FORMS if k not in ("sort", "build")) + out["rebuild"]
    return out


# ============================================================================ part 2


def _side_by_side(n, q, subset, peers, peer_max_n, rng, repeat):
    import sqlite3
    import time

    import numpy as np

    from cans.config.kvdb import KvdbConfig
    from cans.kvdb.reference import scan_boxes
    from cans.kvdb.store import Store

    values = _workload(rng, n)
    _, lo, hi = _boxes(rng, values, q)
    res: dict[str, dict] = {}
    t0 = time.perf_counter()
    store = Store(METRICS)
    store.add(values, None, "ellipsoid")
    build_s = time.perf_counter() - t0
    alive = np.ones(n, dtype=np.bool_)
    # truth: the compiled full scan
    tflat, tcounts = scan_boxes(values, lo, hi, alive)
    toff = np.concatenate([[0], np.cumsum(tcounts)])
    truth = [tflat[toff[i] : toff[i + 1]] for i in range(q)]

    def mismatches(results, idx):
        return int(
            sum(
                not np.array_equal(np.sort(np.asarray(r)), truth[i])
                for r, i in zip(results, idx, strict=True)
            )
        )

    store.search_many_flat(lo[:2], hi[:2])
    cpu: dict = {}
    t_kv, (flat, off) = _timeit(lambda: store.search_many_flat(lo, hi), repeat, cpu)
    kv_res = [flat[off[i] : off[i + 1]] for i in range(q)]
    res["kvdb"] = {
        "us_per_query": t_kv / q * 1e6,
        "cpu_us_per_query": cpu["s"] / q * 1e6,
        "build_s": build_s,
        "mismatches": mismatches(kv_res, range(q)),
        "queries": q,
        "plan": dict(store.stats.queries),
    }
    t_list, _ = _timeit(lambda: store.search_many(lo, hi), repeat, cpu)
    res["kvdb (list of arrays)"] = {
        "us_per_query": t_list / q * 1e6,
        "cpu_us_per_query": cpu["s"] / q * 1e6,
        "queries": q,
    }
    sub = np.arange(min(subset, q))
    if "brute" in peers:

        def brute():
            return [
                np.flatnonzero(np.all((values >= lo[i]) & (values <= hi[i]), axis=1)) for i in sub
            ]

        t, r = _timeit(brute, 1)
        res["numpy brute force"] = {
            "us_per_query": t / sub.size * 1e6,
            "mismatches": mismatches(r, sub),
            "queries": int(sub.size),
        }
    if "intersect" in peers:
        t0 = time.perf_counter()
        order = [np.argsort(values[:, j]) for j in range(6)]
        sv = [values[order[j], j] for j in range(6)]
        b = time.perf_counter() - t0

        def intersect():
            out = []
            for i in sub:
                sets = []
                for j in range(6):
                    s = np.searchsorted(sv[j], lo[i, j], "left")
                    e = np.searchsorted(sv[j], hi[i, j], "right")
                    sets.append(order[j][s:e])
                sets.sort(key=len)
                acc = sets[0]
                for s in sets[1:]:
                    acc = np.intersect1d(acc, s, assume_unique=True)
                out.append(acc)
            return out

        t, r = _timeit(intersect, 1)
        res["searchsorted + intersect (thesis)"] = {
            "us_per_query": t / sub.size * 1e6,
            "build_s": b,
            "mismatches": mismatches(r, sub),
            "queries": int(sub.size),
        }
    if "ckdtree" in peers:
        from scipy.spatial import cKDTree

        half = np.array(HALF)
        t0 = time.perf_counter()
        tree = cKDTree(values / half)
        b = time.perf_counter() - t0
        centre = (lo + hi) / 2 / half
        t, r = _timeit(lambda: tree.query_ball_point(centre, r=1.0, p=np.inf), repeat, cpu)
        res["scipy cKDTree"] = {
            "us_per_query": t / q * 1e6,
            "cpu_us_per_query": cpu["s"] / q * 1e6,
            "build_s": b,
            "mismatches": mismatches(r, range(q)),
            "queries": q,
        }
    try:
        from rtree import index
    except ImportError:  # an optional peer (the dev extra installs it)
        index = None
        if "rtree" in peers:
            res["rtree (libspatialindex)"] = {"us_per_query": float("nan"), "queries": 0}
    if "rtree" in peers and n <= peer_max_n and index is not None:
        p = index.Property()
        p.dimension = 3
        t0 = time.perf_counter()
        idx = index.Index(
            (
                (i, (r[0], r[1], r[2], r[0], r[1], r[2]), None)
                for i, r in enumerate(values[:, :3].tolist())
            ),
            properties=p,
        )
        b = time.perf_counter() - t0

        def rt():
            out = []
            for i in range(q):
                ids = np.fromiter(
                    idx.intersection((lo[i, 0], lo[i, 1], lo[i, 2], hi[i, 0], hi[i, 1], hi[i, 2])),
                    dtype=np.int64,
                )
                v = values[ids]
                out.append(ids[np.all((v >= lo[i]) & (v <= hi[i]), axis=1)])
            return out

        t, r = _timeit(rt, 1)
        extra = _workload(rng, 1000)
        t0 = time.perf_counter()
        for k, row in enumerate(extra[:, :3].tolist()):
            idx.insert(n + k, (row[0], row[1], row[2], row[0], row[1], row[2]))
        ins = 1000 / (time.perf_counter() - t0)
        res["rtree (libspatialindex)"] = {
            "us_per_query": t / q * 1e6,
            "build_s": b,
            "mismatches": mismatches(r, range(q)),
            "queries": q,
            "insert_rows_per_s": ins,
        }
        del idx
    if "sqlite" in peers and n <= peer_max_n:
        con = sqlite3.connect(":memory:")
        t0 = time.perf_counter()
        con.execute("CREATE VIRTUAL TABLE rt USING rtree(id, x0, x1, y0, y1, z0, z1)")
        con.execute(
            "CREATE TABLE f (id INTEGER PRIMARY KEY, x REAL, y REAL, z REAL, L REAL, u REAL, v REAL)"
        )
        vl = values.tolist()
        con.executemany(
            "INSERT INTO f VALUES (?, ?, ?, ?, ?, ?, ?)", [(i, *r) for i, r in enumerate(vl)]
        )
        con.executemany(
            "INSERT INTO rt VALUES (?, ?, ?, ?, ?, ?, ?)",
            [(i, r[0], r[0], r[1], r[1], r[2], r[2]) for i, r in enumerate(vl)],
        )
        b = time.perf_counter() - t0
        sql = (
            "SELECT f.id FROM rt JOIN f ON f.id = rt.id WHERE rt.x1 >= ? AND rt.x0 <= ? "
            "AND rt.y1 >= ? AND rt.y0 <= ? AND rt.z1 >= ? AND rt.z0 <= ? "
            + " ".join(f"AND f.{m} BETWEEN ? AND ?" for m in METRICS)
        )
        lol, hil = lo.tolist(), hi.tolist()

        def sq():
            out = []
            for i in range(q):
                a, z = lol[i], hil[i]
                args = [a[0], z[0], a[1], z[1], a[2], z[2]] + [
                    x for j in range(6) for x in (a[j], z[j])
                ]
                out.append([r[0] for r in con.execute(sql, args)])
            return out

        t, r = _timeit(sq, 1)
        extra = _workload(rng, 1000).tolist()
        t0 = time.perf_counter()
        with con:
            con.executemany(
                "INSERT INTO f VALUES (?, ?, ?, ?, ?, ?, ?)",
                [(n + i, *r) for i, r in enumerate(extra)],
            )
            con.executemany(
                "INSERT INTO rt VALUES (?, ?, ?, ?, ?, ?, ?)",
                [(n + i, r[0], r[0], r[1], r[1], r[2], r[2]) for i, r in enumerate(extra)],
            )
        ins = 1000 / (time.perf_counter() - t0)
        res["SQLite R*Tree"] = {
            "us_per_query": t / q * 1e6,
            "build_s": b,
            "mismatches": mismatches(r, range(q)),
            "queries": q,
            "insert_rows_per_s": ins,
        }
        con.close()
    for v in res.values():
        v["ratio_to_kvdb"] = v["us_per_query"] / res["kvdb"]["us_per_query"]
        if "cpu_us_per_query" in v:
            v["cpu_ratio_to_kvdb"] = v["cpu_us_per_query"] / res["kvdb"]["cpu_us_per_query"]

    # dynamic inserts (batches of 1000 inside the extremes), full rebuild, memory
    nb = store.nbytes()
    raw = n * len(METRICS) * 8
    memory = {
        "raw_values_bytes": raw,
        "index_bytes": nb["index"],
        "table_bytes": nb["table"],
        "index_over_raw": nb["index"] / raw,
        "values_plus_index_over_raw": (nb["index"] + raw) / raw,
        "total_over_raw": (nb["index"] + nb["table"]) / raw,
    }
    n_batches = 20
    store.reserve(n + n_batches * 1000)
    mins, maxs = values.min(axis=0), values.max(axis=0)
    batches = [np.clip(_workload(rng, 1000), mins, maxs) for _ in range(n_batches)]
    before = store.stats.total_static_rebuilds
    t0 = time.perf_counter()
    for bt in batches:
        store.add(bt, None, "prism")
    ins_s = time.perf_counter() - t0
    insert = {
        "rows_per_s": n_batches * 1000 / ins_s,
        "batch": 1000,
        "batches": n_batches,
        "static_rebuilds_during": store.stats.total_static_rebuilds - before,
    }
    # exactness after the dynamic inserts
    f2, o2 = store.search_many_flat(lo, hi)
    values2 = np.vstack([values, *batches])
    tf, tc = scan_boxes(values2, lo, hi)
    insert["exact_after_inserts"] = bool(np.array_equal(f2, tf) and np.array_equal(np.diff(o2), tc))
    cpu = {}
    t_rb, _ = _timeit(lambda: store.rebuild(compact=False), repeat, cpu)
    insert["rebuild_cpu_ms"] = cpu["s"] * 1e3
    t_rt, _ = _timeit(lambda: store.rebuild(compact=False, from_table=True), repeat, cpu)
    insert["rebuild_from_table_ms"] = t_rt * 1e3
    insert["rebuild_from_table_cpu_ms"] = cpu["s"] * 1e3
    threaded = Store(METRICS, KvdbConfig(build_threads=0))
    threaded.add(values, None, "ellipsoid")
    t_rb2, _ = _timeit(lambda: threaded.rebuild(compact=False, from_table=True), repeat)
    insert["rebuild_from_table_ms_threads_per_cpu"] = t_rb2 * 1e3
    return res, memory, insert, t_rb * 1e3


# ============================================================================ main


def _single_calls(n, calls, rng):
    """Median and p99 microseconds of one ``Store.search`` call (not a batch) on a store of
    the 16 default metrics bounded on x y z only (the realtime range query), with the same
    calls answered by the store's direct scan (``config.scan_work`` above ``n``), by a
    vectorised numpy scan of the three bounded columns and by a :class:`StoreView` of the
    table published in shared memory (also with a new generation every 100 calls), beside
    the copy and index build per generation of the older reader and the writer's publish.
    Every answer is checked against ``Store.brute_force``."""
    import os
    import time

    import numpy as np

    from cans.config.kvdb import KvdbConfig
    from cans.kvdb.shm import SharedStoreReader, SharedStoreWriter, attach
    from cans.kvdb.store import Store

    cfg = KvdbConfig()
    metrics = list(cfg.metrics)
    m = len(metrics)
    v = rng.uniform(-1.0, 1.0, (n, m))
    v[:, :3] = _workload(rng, n)[:, :3]
    xyz = np.ascontiguousarray(v[:, :3])
    stores = {
        "Store.search": Store(metrics, cfg),
        "Store.search, direct scan": Store(metrics, cfg.model_copy(update={"scan_work": 2**62})),
    }
    for s in stores.values():
        s.add(v, None, "ellipsoid")
    ids = stores["Store.search"].ids()
    boxes = []
    for i in rng.integers(0, n, 64):
        lo = np.full(m, np.nan)
        hi = np.full(m, np.nan)
        lo[:3] = v[i, :3] - 0.1
        hi[:3] = v[i, :3] + 0.1
        boxes.append((lo, hi))

    def numpy_scan(lo, hi):
        return ids[np.flatnonzero(((xyz >= lo[:3]) & (xyz <= hi[:3])).all(axis=1))]

    fns = {name: s.search for name, s in stores.items()}
    fns["numpy scan of x y z"] = numpy_scan
    # the same-host client (issue 15, item 2): a StoreView of the table this process publishes
    # in shared memory, read in place; "publishing" also republishes every 100 calls (a new
    # generation: the view attaches the other slot), the way dbutil's cycles would
    run = f"bench{os.getpid()}-{n}"
    writer = SharedStoreWriter(run, "dbutil", metrics)
    writer.publish(stores["Store.search"])
    view = attach(run)
    fns["StoreView.search (shared memory)"] = view.search
    fns["StoreView.search, writer publishing"] = view.search
    truth = [stores["Store.search"].brute_force(lo, hi) for lo, hi in boxes]
    out = {}
    try:
        for name, fn in fns.items():
            wrong = sum(
                not np.array_equal(fn(lo, hi), t) for (lo, hi), t in zip(boxes, truth, strict=True)
            )
            ts = np.empty(calls)
            publishing = name.endswith("publishing")
            for k in range(calls):
                lo, hi = boxes[k % len(boxes)]
                if publishing and k % 100 == 99:
                    writer.publish(stores["Store.search"])
                t0 = time.perf_counter()
                fn(lo, hi)
                ts[k] = time.perf_counter() - t0
            out[name] = {
                "median_us": float(np.median(ts) * 1e6),
                "p99_us": float(np.percentile(ts, 99) * 1e6),
                "mismatches": int(wrong),
            }
        # the reader of before: a private copy of the table and an index built per generation
        reader = SharedStoreReader(run, "dbutil")
        ts = np.empty(min(calls, 20))
        for k in range(ts.shape[0]):
            t0 = time.perf_counter()
            reader.read().store()
            ts[k] = time.perf_counter() - t0
        reader.close()
        out["copy + index per generation (SharedStoreReader)"] = {
            "median_us": float(np.median(ts) * 1e6),
            "p99_us": float(np.percentile(ts, 99) * 1e6),
            "mismatches": 0,
        }
        t0 = time.perf_counter()
        writer.publish(stores["Store.search"])
        out["writer: publish with the view's index"] = {
            "median_us": (time.perf_counter() - t0) * 1e6,
            "p99_us": float("nan"),
            "mismatches": 0,
        }
    finally:
        view.close()
        writer.close()
    return out


def _plot(path, sizes, study, peers_by_n):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5))
    colours = plt.get_cmap("tab20").colors
    for i, (op, ts) in enumerate(study.items()):
        a1.loglog(
            sizes,
            [t * 1e3 for t in ts],
            marker="os^vD"[i % 5],
            color=colours[i % len(colours)],
            label=op,
        )
    a1.set_xlabel("objects in the database N")
    a1.set_ylabel("elapsed time per batch of 1000 features (ms)")
    a1.set_title("operations vs N (cf. thesis Fig. IV.6)")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=7)
    methods = sorted({m for r in peers_by_n.values() for m in r})
    for m in methods:
        ns = [n for n in sizes if m in peers_by_n.get(n, {})]
        a2.loglog(ns, [peers_by_n[n][m]["us_per_query"] for n in ns], marker="o", label=m)
    a2.set_xlabel("objects in the database N")
    a2.set_ylabel("microseconds per box query")
    a2.set_title("association queries: store vs peers")
    a2.grid(True, which="both", alpha=0.3)
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark; print a report (or one JSON object with ``--json``)."""
    import json

    import numpy as np

    from cans.config.errors import InputError

    sizes = sorted(set(args.sizes))
    if not sizes or min(sizes) < 10:
        raise InputError(f"--sizes: expected sizes >= 10, got {args.sizes}")
    if args.queries < 1 or args.subset < 1 or args.repeat < 1:
        raise InputError("--queries, --subset and --repeat: expected integers >= 1")
    say = (lambda *a, **k: None) if args.json else print
    _warmup()
    rng = np.random.default_rng(args.seed)
    study: dict[str, list[float]] = {}
    for n in sizes:
        say(f"[timing study] N = {n}", flush=True)
        for op, t in _study_one(n, args.queries, rng, args.repeat).items():
            study.setdefault(op, []).append(t)
    fits = {}
    for op, form in FORMS.items():
        ts = np.array(study[op])
        if len(sizes) >= 2:
            coef, fitted = _fit(form, sizes, ts, len(METRICS))
            fits[op] = {
                "form": form,
                "coefficients": coef.tolist(),
                "nrmse": _nrmse(fitted, ts),
                "rmse_ms": float(np.sqrt(np.mean((fitted - ts) ** 2)) * 1e3),
                "slope_loglog": _slope(sizes, ts),
            }
    peers_by_n, memory, insert, rebuild_ms = {}, {}, {}, {}
    for n in sizes:
        say(f"[side by side] N = {n}", flush=True)
        r, mem, ins, rb = _side_by_side(
            n, args.queries, args.subset, args.peers, args.peer_max_n, rng, args.repeat
        )
        peers_by_n[n], memory[n], insert[n], rebuild_ms[n] = r, mem, ins, rb
    top = sizes[-1]
    kv = peers_by_n[top]["kvdb"]
    targets = {
        "N": top,
        "us_per_query": kv["us_per_query"],
        "us_per_query_target": 2.0,
        "cpu_us_per_query": kv["cpu_us_per_query"],
        "speedup_vs_ckdtree": peers_by_n[top].get("scipy cKDTree", {}).get("ratio_to_kvdb"),
        "cpu_speedup_vs_ckdtree": peers_by_n[top].get("scipy cKDTree", {}).get("cpu_ratio_to_kvdb"),
        "speedup_target": 5.0,
        "exact": kv["mismatches"] == 0 and insert[top]["exact_after_inserts"],
        "insert_rows_per_s": insert[top]["rows_per_s"],
        "insert_target": 1e6,
        "rebuild_ms": rebuild_ms[top],
        "rebuild_cpu_ms": insert[top]["rebuild_cpu_ms"],
        "rebuild_from_table_ms": insert[top]["rebuild_from_table_ms"],
        "rebuild_from_table_cpu_ms": insert[top]["rebuild_from_table_cpu_ms"],
        "rebuild_target_ms": 300.0,
        "memory_values_plus_index_over_raw": memory[top]["values_plus_index_over_raw"],
        "memory_total_over_raw": memory[top]["total_over_raw"],
        "memory_target": 3.0,
    }
    report = {
        "sizes": sizes,
        "queries": args.queries,
        "study_ms_per_batch": {op: [t * 1e3 for t in ts] for op, ts in study.items()},
        "fits": fits,
        "side_by_side": {str(n): v for n, v in peers_by_n.items()},
        "insert": {str(n): v for n, v in insert.items()},
        "rebuild_ms": {str(n): v for n, v in rebuild_ms.items()},
        "memory": {str(n): v for n, v in memory.items()},
        "targets": targets,
    }
    if args.sustain_rows > 0:
        say(f"[sustained inserts] N = {top} + {args.sustain_rows}", flush=True)
        window = max(1000, min(args.sustain_window, args.sustain_rows))
        report["sustained"] = _sustained(
            top, args.sustain_rows, window, 1000, args.queries, rng, min(args.repeat, 3)
        )
    if args.single_calls > 0:
        single = {}
        for n in sorted(set(args.single_sizes)):
            say(f"[single calls] N = {n}", flush=True)
            single[str(n)] = _single_calls(n, args.single_calls, rng)
        report["single_call"] = single
    if args.plot:
        _plot(args.plot, sizes, study, peers_by_n)
        report["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(report, default=float))
        return 0
    print(f"\nTiming study (ms per batch of {args.queries} features; thesis Fig. IV.6, Table IV.3)")
    print(
        f"{'operation':22s}"
        + "".join(f"{n:>12d}" for n in sizes)
        + f"{'slope':>8s}{'NRMSE':>8s}  form"
    )
    for op, ts in study.items():
        f = fits.get(op, {})
        print(
            f"{op:22s}"
            + "".join(f"{t * 1e3:12.3f}" for t in ts)
            + f"{f.get('slope_loglog', float('nan')):8.2f}{f.get('nrmse', float('nan')):8.3f}  {f.get('form', '')}"
        )
    for n in sizes:
        print(f"\nSide by side at N = {n} (same data and boxes)")
        print(
            f"{'method':36s}{'us/query':>10s}{'x kvdb':>9s}{'wrong':>7s}{'queries':>9s}"
            f"{'build s':>9s}{'cpu us/q':>10s}"
        )
        for m, v in peers_by_n[n].items():
            b = v.get("build_s")
            print(
                f"{m:36s}{v['us_per_query']:10.2f}{v['ratio_to_kvdb']:9.1f}"
                f"{v.get('mismatches', ''):>7}{v['queries']:9d}"
                + (f"{b:9.2f}" if b is not None else " " * 9)
                + (f"{v['cpu_us_per_query']:10.2f}" if "cpu_us_per_query" in v else "")
            )
        i = insert[n]
        print(
            f"dynamic insert: {i['rows_per_s']:,.0f} rows/s in batches of 1000 "
            f"({i['static_rebuilds_during']} static rebuilds, exact after: {i['exact_after_inserts']}); "
            f"full rebuild {rebuild_ms[n]:.0f} ms (cpu {i['rebuild_cpu_ms']:.0f}), from the table "
            f"{i['rebuild_from_table_ms']:.0f} ms (cpu {i['rebuild_from_table_cpu_ms']:.0f}; "
            f"threads per CPU {i['rebuild_from_table_ms_threads_per_cpu']:.0f}); memory: index {memory[n]['index_over_raw']:.2f}x raw, "
            f"values+index {memory[n]['values_plus_index_over_raw']:.2f}x, table+index "
            f"{memory[n]['total_over_raw']:.2f}x"
        )
    if "single_call" in report:
        print(
            f"\nSingle Store.search calls ({args.single_calls} per store; 16 metrics, x y z "
            "bounded, the rest NaN)"
        )
        print(f"{'N':>8s}  {'method':28s}{'median us':>11s}{'p99 us':>9s}{'wrong':>7s}")
        for n, rows in report["single_call"].items():
            for name, r in rows.items():
                print(
                    f"{n:>8s}  {name:28s}{r['median_us']:11.1f}{r['p99_us']:9.1f}"
                    f"{r['mismatches']:7d}"
                )
    if "sustained" in report:
        sus = report["sustained"]
        sm = sus["summary"]
        print(
            f"\nSustained inserts: {sm['rows']} rows in batches of {sm['batch']} into N = "
            f"{sm['n']} (per window; the cKDTree rebuilt over every row after each window)"
        )
        print(
            f"{'inserted':>9s}{'rows':>9s}{'M rows/s':>9s}{'cpu':>7s}{'rebuilds':>9s}{'runs':>5s}"
            f"{'us/q':>7s}{'cpu':>6s}{'kd build ms':>12s}{'kd M rows/s':>12s}{'kd us/q':>8s}"
            f"{'differ':>7s}{'idx B/row':>10s}"
        )
        for x in sus["windows"]:
            print(
                f"{x['rows_inserted']:9d}{x['store_rows']:9d}{x['rows_per_s'] / 1e6:9.2f}"
                f"{x['cpu_rows_per_s'] / 1e6:7.2f}{x['static_rebuilds']:9d}{x['runs_x']:5d}"
                f"{x['us_per_query']:7.2f}{x['cpu_us_per_query']:6.2f}"
                f"{x['ckdtree_rebuild_ms']:12.0f}{x['ckdtree_rebuild_rows_per_s'] / 1e6:12.2f}"
                f"{x['ckdtree_us_per_query']:8.2f}{x['differ_from_ckdtree']:7d}"
                f"{x['index_bytes_per_row']:10.1f}"
            )
        print(
            f"over all windows: {sm['rows_per_s'] / 1e6:.2f} M rows/s (cpu "
            f"{sm['cpu_rows_per_s'] / 1e6:.2f}), slowest window {sm['min_window_rows_per_s'] / 1e6:.2f}"
            f"; queries at most {sm['max_us_per_query']:.2f} us (cpu {sm['max_cpu_us_per_query']:.2f})"
            f"; exact at the end: {sm['exact_at_end']}"
        )
        raw = sm["raw_row_bytes"]
        print(
            f"memory at the end, bytes per row: index {sm['index_bytes_per_row']:.1f} "
            f"({sm['index_bytes_per_row'] / raw:.2f}x the raw {raw} B row, at most "
            f"{sm['max_index_bytes_per_row']:.1f}), table {sm['table_bytes_per_row']:.1f} "
            f"(every column, allocated capacity)"
        )
    print(f"\nTargets at N = {top}:")
    for k, v in targets.items():
        print(f"  {k}: {v}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0
