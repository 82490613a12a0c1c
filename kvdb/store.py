"""The feature store: the Object Set table, its k-vector indices and their upkeep.

Thesis chapter IV. The *Object Set* is a table of rows, one per feature: an int64 id (never
reused), the kind (``ellipsoid``, ``prism`` or ``area``), the value and uncertainty of every metric,
the observation count and the last-seen time. Rows are appended in id order, so the id column
is sorted and an id is found by binary search. The *Sorting Indices* are one
:class:`~cans.kvdb.kvector.KVector` per metric and one
:class:`~cans.kvdb.ndindex.NDIndex` over the spatial metrics (``config.nd_metrics``).

A conjunctive query (a box: ``lo <= value <= hi`` on every metric) is answered from one index
chosen per query — the N-D k-vector or the most selective 1-D k-vector, by the expected number
of candidates — whose candidates are then checked on every other metric. Results are exact.

Every public method validates all its input before it changes anything, so a call that raises
leaves the store as it was.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.config.validation import check_array
from cans.imaging.features import FEATURE_KINDS
from cans.kvdb import _kernels as K
from cans.kvdb.errors import UnknownIdError, UnknownMetricError
from cans.kvdb.kvector import KVector
from cans.kvdb.ndindex import NDIndex

__all__ = ["KINDS", "Rows", "Store", "StoreStats"]

#: Feature kinds and their codes in the table.
KINDS = FEATURE_KINDS
_KIND_CODE = {k: i for i, k in enumerate(KINDS)}
_KIND_NAMES = np.array(KINDS, dtype=object)
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_Q0 = np.zeros(1, dtype=np.int64)  # the query selection of a single query
_SMALL_BATCH = 32  # batches up to this many queries are planned on Python lists
# A query of a small batch whose N-D estimate is at most this many candidates is answered from
# the N-D index without estimating the 1-D indices: the estimates (about 1.5 us each) would
# cost more than the at most _CHEAP candidate checks (10-20 ns each) a better choice could save
_CHEAP = 256.0


@dataclass(frozen=True)
class Rows:
    """Rows of the Object Set table, as returned by :meth:`Store.get`.

    Attributes
    ----------
    ids : numpy.ndarray
        (n,) int64 feature ids.
    kinds : tuple of str
        ``"ellipsoid"``, ``"prism"`` or ``"area"`` per row.
    values, sigmas : numpy.ndarray
        (n, m) float64 metric values and their uncertainties (one standard deviation), in the
        units of each metric, columns in the order of ``Store.metrics``.
    n_obs : numpy.ndarray
        (n,) int64 observation counts.
    last_seen : numpy.ndarray
        (n,) float64 time of the last observation, seconds.
    """

    ids: np.ndarray
    kinds: tuple[str, ...]
    values: np.ndarray
    sigmas: np.ndarray
    n_obs: np.ndarray
    last_seen: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass
class StoreStats:
    """Counters of index upkeep (section IV.F).

    Attributes
    ----------
    static_rebuilds : dict of str to int
        Static sort-and-build count per index (metric name, or ``"nd"``), the initial build
        included.
    dynamic_inserts : dict of str to int
        Entries inserted dynamically (without a rebuild) per index.
    queries : dict of str to int
        Queries answered from each index.
    compactions : int
        Times the table was compacted (dead rows dropped, every index rebuilt).
    """

    static_rebuilds: dict[str, int] = field(default_factory=dict)
    dynamic_inserts: dict[str, int] = field(default_factory=dict)
    queries: dict[str, int] = field(default_factory=dict)
    compactions: int = 0

    @property
    def total_static_rebuilds(self) -> int:
        """Static rebuilds summed over the indices."""
        return sum(self.static_rebuilds.values())

    @property
    def total_dynamic_inserts(self) -> int:
        """Dynamic inserts summed over the indices."""
        return sum(self.dynamic_inserts.values())


def _check_metrics(metrics: Sequence[str]) -> tuple[str, ...]:
    if isinstance(metrics, str) or not isinstance(metrics, Sequence):
        raise InputError(f"metrics: expected a sequence of names, got {metrics!r}")
    names = tuple(metrics)
    if not names:
        raise InputError("metrics: expected at least one metric name, got none")
    for n in names:
        if not isinstance(n, str) or not _NAME_RE.match(n):
            raise InputError(f"metrics: expected identifier-like names, got {n!r}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"metrics: duplicate names {dup}")
    return names


class Store:
    """The k-vector feature database (thesis chapter IV).

    Parameters
    ----------
    metrics : sequence of str
        Names of the metric columns, in order (for example ``["x", "y", "z", "L", "u", "v"]``).
    config : KvdbConfig, optional
        Thresholds, database uncertainties, N-D metrics (defaults: thesis Table V.1).

    Examples
    --------
    >>> s = Store(["x", "y"])
    >>> ids = s.add([[0.0, 1.0], [2.0, 3.0]], None, ["ellipsoid", "prism"])
    >>> s.search([-1.0, np.nan], [1.0, np.nan]).tolist()
    [0]
    """

    def __init__(self, metrics: Sequence[str], config: KvdbConfig | None = None) -> None:
        self.metrics = _check_metrics(metrics)
        if config is None:
            config = KvdbConfig()
        if not isinstance(config, KvdbConfig):
            raise InputError(f"config: expected a KvdbConfig, got {type(config).__name__}")
        self.config = config
        self._col = {n: j for j, n in enumerate(self.metrics)}
        m = len(self.metrics)
        self._default_sigma = np.array(
            [config.uncertainty.get(n, config.gis_uncertainty) for n in self.metrics]
        )
        nd = [n for n in config.nd_metrics if n in self._col]
        self._nd_dims = np.array([self._col[n] for n in nd], dtype=np.int64)
        self._is_nd = np.zeros(m, dtype=np.bool_)
        self._is_nd[self._nd_dims] = True
        self._nd_cols = frozenset(self._nd_dims.tolist())
        cap = 16
        self._values = np.empty((cap, m), dtype=np.float64)
        self._sigmas = np.empty((cap, m), dtype=np.float64)
        self._ids = np.empty(cap, dtype=np.int64)
        self._kinds = np.empty(cap, dtype=np.int8)
        self._n_obs = np.empty(cap, dtype=np.int64)
        self._last_seen = np.empty(cap, dtype=np.float64)
        self._alive = np.zeros(cap, dtype=np.bool_)
        self._n_rows = 0
        self._n_alive = 0
        self._n_areas = 0  # area rows ever added or loaded (the query's kind shortcut)
        self._next_id = 0
        self.stats = StoreStats()
        self._backend: Any = None
        self._dirty: list[np.ndarray] = []
        self._deleted: list[np.ndarray] = []
        self._journal: list[tuple] = []  # removals since the last commit (see remove)
        self._l0_cache: tuple | None = None  # the 1-D indices' level-0 arrays (_l0_insert)
        # deferred index upkeep (:meth:`deferred`): nesting depth, the indexed values of the
        # rows changed or removed since it began (row -> (m,) values), the rows added
        self._defer = 0
        self._pend_old: dict[int, np.ndarray] = {}
        self._pend_new: set[int] = set()
        self._build_indices()

    @classmethod
    def from_config(cls, config: KvdbConfig | None = None) -> Store:
        """A store over ``config.metrics`` (the default metric list of the config)."""
        config = config or KvdbConfig()
        return cls(config.metrics, config)

    # ================================================================ persistence
    @classmethod
    def open(
        cls,
        path: str | Path,
        metrics: Sequence[str] | None = None,
        config: KvdbConfig | None = None,
    ) -> Store:
        """Open (or create) a store backed by the SQLite file ``path`` and rebuild its index.

        Parameters
        ----------
        path : str or Path
            The SQLite file (WAL mode). Created when absent; then ``metrics`` is required.
        metrics : sequence of str, optional
            Expected metric columns; a file whose columns differ raises
            :class:`~cans.kvdb.errors.SchemaError`.
        config : KvdbConfig, optional

        Raises
        ------
        StoreError
            The file is not a readable CANS store (corrupt, truncated, foreign schema).
        """
        from cans.kvdb.persist import SqliteBackend

        backend = SqliteBackend.open(path, metrics, config or KvdbConfig())
        try:
            store = cls(backend.metrics, config)
            data = backend.load()
            store._load_arrays(**data)
        except BaseException:
            backend.close()
            raise
        store._backend = backend
        return store

    def commit(self) -> int:
        """Write every change since the last commit to the SQLite file in one transaction.

        Returns the number of rows written or deleted (0 for a store without a file).
        """
        if self._backend is None:
            return 0
        dirty = np.unique(np.concatenate(self._dirty)) if self._dirty else np.empty(0, np.int64)
        deleted = (
            np.unique(np.concatenate(self._deleted)) if self._deleted else np.empty(0, np.int64)
        )
        rows = self._lookup_rows(dirty, missing_ok=True)
        rows = rows[rows >= 0]
        payload = {
            "ids": self._ids[rows],
            "kinds": self._kinds[rows],
            "values": self._values[rows],
            "sigmas": self._sigmas[rows],
            "n_obs": self._n_obs[rows],
            "last_seen": self._last_seen[rows],
        }
        self._backend.write(payload, deleted, self._next_id, self._journal)
        self._dirty.clear()
        self._deleted.clear()
        self._journal = []
        return int(rows.shape[0] + deleted.shape[0])

    def close(self) -> None:
        """Commit and close the SQLite file (a store without a file just stays usable)."""
        if self._backend is not None:
            self.commit()
            self._backend.close()
            self._backend = None

    def __enter__(self) -> Store:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._backend is not None:
            self._backend.close()  # uncommitted changes are dropped
            self._backend = None

    @property
    def path(self) -> Path | None:
        """The SQLite file of the store, or None."""
        return None if self._backend is None else self._backend.path

    # ================================================================ table helpers
    def __len__(self) -> int:
        return self._n_alive

    def __repr__(self) -> str:
        return f"Store(metrics={list(self.metrics)}, rows={self._n_alive})"

    @property
    def next_id(self) -> int:
        """The id the next added feature will get."""
        return self._next_id

    def ids(self) -> np.ndarray:
        """Every live id, ascending."""
        n = self._n_rows
        return self._ids[:n][self._alive[:n]].copy()

    def column(self, metric: str) -> int:
        """Column number of ``metric``; unknown names raise :class:`UnknownMetricError`."""
        try:
            return self._col[metric]
        except (KeyError, TypeError):
            raise UnknownMetricError(
                f"metric {metric!r} is not in the store (metrics: {list(self.metrics)})"
            ) from None

    def reserve(self, n_rows: int) -> None:
        """Grow the table's capacity to at least ``n_rows`` rows now (adds then never copy)."""
        if not isinstance(n_rows, (int, np.integer)) or n_rows < 0:
            raise InputError(f"n_rows: expected an integer >= 0, got {n_rows!r}")
        self._ensure_capacity(int(n_rows) - self._n_rows)

    def _ensure_capacity(self, extra: int) -> None:
        need = self._n_rows + extra
        cap = self._ids.shape[0]
        if need <= cap:
            return
        dead = self._n_rows - self._n_alive
        # (no compaction while index upkeep is deferred: it would renumber the pending rows)
        if (
            dead > 0
            and dead >= self._n_rows // 2
            and self._n_alive + extra <= cap
            and not self._defer
        ):
            self._compact()
            return
        new_cap = max(need, 2 * cap)
        for name in ("_values", "_sigmas", "_ids", "_kinds", "_n_obs", "_last_seen", "_alive"):
            old = getattr(self, name)
            new = np.zeros((new_cap,) + old.shape[1:], dtype=old.dtype)
            new[: self._n_rows] = old[: self._n_rows]
            setattr(self, name, new)

    def _compact(self) -> None:
        n = self._n_rows
        keep = np.flatnonzero(self._alive[:n])
        k = keep.shape[0]
        for name in ("_values", "_sigmas", "_ids", "_kinds", "_n_obs", "_last_seen"):
            arr = getattr(self, name)
            arr[:k] = arr[keep]
        self._alive[:k] = True
        self._alive[k:] = False
        self._n_rows = k
        self.stats.compactions += 1
        # renumber the rows held by the indices (they only hold live rows), then fold
        mapping = np.full(n, -1, dtype=np.int32)
        mapping[keep] = np.arange(k, dtype=np.int32)
        for kv in self._kv:
            kv.remap(mapping)
        if self._nd is not None:
            self._nd.remap(mapping)
        self._fold_all()

    def _fold_all(self) -> None:
        for name, kv in zip(self.metrics, self._kv, strict=True):
            kv.rebuild()
            self.stats.static_rebuilds[name] += 1
        if self._nd is not None:
            self._nd.rebuild()
            self.stats.static_rebuilds["nd"] += 1

    def _lookup_rows(self, ids: np.ndarray, *, missing_ok: bool = False) -> np.ndarray:
        n = self._n_rows
        table = self._ids[:n]
        pos = np.searchsorted(table, ids)
        posc = np.minimum(pos, max(n - 1, 0))
        ok = (
            (pos < n) & (table[posc] == ids) & self._alive[posc] if n else np.zeros(ids.shape, bool)
        )
        if missing_ok:
            return np.where(ok, posc, -1)
        if not ok.all():
            bad = ids[~ok]
            raise UnknownIdError(
                f"ids: {bad.shape[0]} unknown or removed feature ids, e.g. {bad[:5].tolist()}"
            )
        return posc

    def _check_ids(self, ids, name: str = "ids") -> np.ndarray:
        arr = np.asarray(ids)
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if arr.ndim != 1:
            raise InputError(f"{name}: expected shape (n,), got {tuple(arr.shape)}")
        if arr.size and arr.dtype.kind not in "iu":
            raise InputError(f"{name}: expected integer ids, got dtype {arr.dtype}")
        arr = arr.astype(np.int64, copy=False)
        if np.unique(arr).shape[0] != arr.shape[0]:
            raise InputError(f"{name}: duplicate ids")
        return arr

    def _check_values(self, values, n: int | None, name: str) -> np.ndarray:
        m = len(self.metrics)
        arr = np.asarray(values) if values is not None else None
        if arr is not None and arr.ndim == 1 and arr.shape[0] == m and n in (None, 1):
            arr = arr.reshape(1, m)
        return check_array(arr, name, shape=(n, m), finite=True)

    def _check_sigmas(self, sigmas, n: int) -> np.ndarray:
        if sigmas is None:
            return np.broadcast_to(self._default_sigma, (n, len(self.metrics))).copy()
        s = self._check_values(sigmas, n, "sigmas")
        if (s < 0).any():
            i = tuple(int(v) for v in np.argwhere(s < 0)[0])
            raise InputError(f"sigmas: expected uncertainties >= 0, got {s[i]!r} at {i}")
        return s

    def _check_n_obs(self, n_obs, n: int, default) -> np.ndarray:
        if n_obs is None:
            return np.broadcast_to(np.asarray(default, dtype=np.int64), (n,)).copy()
        a = np.asarray(n_obs)
        if a.ndim == 0:
            a = np.full(n, a)
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise InputError(f"n_obs: expected integers of shape ({n},), got {a.dtype} {a.shape}")
        if n and a.min() < 1:
            raise InputError(f"n_obs: expected counts >= 1, got {int(a.min())}")
        return a.astype(np.int64)

    def _check_last_seen(self, last_seen, n: int, default) -> np.ndarray:
        if last_seen is None:
            return np.broadcast_to(np.asarray(default, dtype=np.float64), (n,)).copy()
        a = np.asarray(last_seen, dtype=float) if np.ndim(last_seen) else np.full(n, last_seen)
        return check_array(a, "last_seen", shape=(n,), finite=True)

    def _check_kinds(self, kinds, n: int) -> np.ndarray:
        if isinstance(kinds, str):
            if kinds not in _KIND_CODE:
                raise InputError(f"kinds: expected one of {', '.join(KINDS)}, got {kinds!r}")
            return np.full(n, _KIND_CODE[kinds], dtype=np.int8)
        try:
            kl = list(kinds)
        except TypeError:
            raise InputError(f"kinds: expected a sequence of str, got {kinds!r}") from None
        if len(kl) != n:
            raise InputError(f"kinds: expected {n} kinds, got {len(kl)}")
        try:
            return np.array([_KIND_CODE[k] for k in kl], dtype=np.int8)
        except (KeyError, TypeError):
            bad = next(k for k in kl if k not in _KIND_CODE)
            raise InputError(f"kinds: expected one of {', '.join(KINDS)}, got {bad!r}") from None

    # ================================================================ indices
    def _build_indices(self) -> None:
        n = self._n_rows
        if self._n_alive == n:
            live = np.arange(n, dtype=np.int32)
            vals = self._values[:n]  # a view: no gather when no row is dead
        else:
            live = np.flatnonzero(self._alive[:n]).astype(np.int32)
            vals = self._values[live]
        thr = self.config.allowance_threshold
        cfg = self.config

        key_dtype = np.float32 if cfg.float32_keys else np.float64

        def one(j: int) -> KVector:
            return KVector(
                vals[:, j],
                live,
                zeta=cfg.zeta,
                allowance_threshold=thr,
                key_dtype=key_dtype,
                _trusted=True,
            )

        def nd() -> NDIndex | None:
            if self._nd_dims.shape[0] < 2:
                return None
            return NDIndex(
                vals[:, self._nd_dims],
                live,
                load=cfg.nd_load,
                allowance_threshold=thr,
                source=self._nd_source if cfg.float32_keys else None,
                _trusted=True,
            )

        m = len(self.metrics)
        threads = cfg.build_threads or (os.cpu_count() or 1)
        if threads > 1 and live.shape[0] >= 50000:
            # the sort and build kernels release the GIL: one metric per thread
            with ThreadPoolExecutor(max_workers=min(threads, m + 1)) as ex:
                fnd = ex.submit(nd)
                kvs = list(ex.map(one, range(m)))
                ndi = fnd.result()
        else:
            kvs = [one(j) for j in range(m)]
            ndi = nd()
        self._kv = kvs
        self._nd = ndi
        for name in self.metrics:
            self.stats.static_rebuilds[name] = self.stats.static_rebuilds.get(name, 0) + 1
        if ndi is not None:
            self.stats.static_rebuilds["nd"] = self.stats.static_rebuilds.get("nd", 0) + 1

    def _live_rows(self) -> np.ndarray:
        """int32 row numbers of every live row, ascending (what every index holds)."""
        n = self._n_rows
        if self._n_alive == n:
            return np.arange(n, dtype=np.int32)
        return np.flatnonzero(self._alive[:n]).astype(np.int32)

    def _nd_source(self, rows: np.ndarray) -> np.ndarray:
        # exact coordinates of live rows, read from the table at call time
        n = self._n_rows
        if rows.shape[0] == n and (n == 0 or (rows[0] == 0 and rows[-1] == n - 1)):
            # distinct ascending rows of [0, n) covering it: every row, in order (no gather)
            if bool(np.all(np.diff(rows) == 1)):
                return self._values[:n, self._nd_dims]
        return np.take(self._values, rows, axis=0)[:, self._nd_dims]

    def _index_insert(self, rows: np.ndarray, vals: np.ndarray) -> None:
        b = rows.shape[0]
        if self._l0_insert(rows, vals):
            pass  # every 1-D index took the batch into its dynamic part, in one call
        else:
            self._index_insert_1d(rows, vals)
        if self._nd is not None:
            if self._nd.insert(vals, rows, self._nd_dims):
                self.stats.static_rebuilds["nd"] += 1
            else:
                self.stats.dynamic_inserts["nd"] = self.stats.dynamic_inserts.get("nd", 0) + b

    def _l0_insert(self, rows: np.ndarray, vals: np.ndarray) -> bool:
        """The usual insert into every 1-D index at once (one compiled call instead of one
        per metric: the calls' overhead was about a third of an insert's time). False, with
        nothing done, when some index must rebuild or has no level-0 buckets yet."""
        kvs = self._kv
        b = rows.shape[0]
        if not kvs or any(kv.needs_rebuild(0, b) or kv.bcnt.shape[0] == 0 for kv in kvs):
            return False
        key = tuple(id(kv.bkeys) for kv in kvs)
        if self._l0_cache is None or self._l0_cache[0] != key:
            self._l0_cache = (
                key,
                tuple(kv.bkeys for kv in kvs),
                tuple(kv.brows for kv in kvs),
                tuple(kv.bcnt for kv in kvs),
                np.array([kv.bq0 for kv in kvs]),
                np.array([kv.bs0 for kv in kvs]),
            )
        _, bk, br, bc, q0, s0 = self._l0_cache
        f32 = kvs[0].key_dtype != np.float64
        v = vals if vals.flags.c_contiguous else np.ascontiguousarray(vals)
        stops = K.l0_insert_all(bk, br, bc, q0, s0, v, rows, f32).tolist()
        di = self.stats.dynamic_inserts
        sr = self.stats.static_rebuilds
        for j, name in enumerate(self.metrics):
            kv = kvs[j]
            t = stops[j]
            kv.n_l0 += t
            kv.nd += t
            kv.n_dynamic_inserts += t
            folded = False
            if t < b:  # a bucket is full: flush, then the rest as usual
                kv._flush_l0()
                folded = kv._insert_dynamic(np.ascontiguousarray(v[t:, j]), rows[t:])
            if folded:
                sr[name] += 1
            else:
                di[name] = di.get(name, 0) + b
        return True

    def _index_insert_1d(self, rows: np.ndarray, vals: np.ndarray) -> None:
        b = rows.shape[0]
        for j, name in enumerate(self.metrics):
            col = np.ascontiguousarray(vals[:, j])
            if self._kv[j]._insert(col, rows):
                self.stats.static_rebuilds[name] += 1
            else:
                self.stats.dynamic_inserts[name] = self.stats.dynamic_inserts.get(name, 0) + b

    @contextmanager
    def deferred(self) -> Iterator[Store]:
        """Defer the index upkeep of the adds, updates and removals inside the block to its end.

        Thesis Fig. IV.4 applies a cycle's buffer to the database and then re-sorts: inside
        ``with store.deferred():`` the table changes at once (``get``, ``rows``, ``nearest`` and
        ``commit`` see every change) while the indices wait; at the end of the outermost block
        every index takes the whole batch in one step under the rules of section IV.F — one
        static build from the table when the batch's changes (a move counts twice) would reach
        the allowance threshold or its new values leave the extremes of the last build,
        otherwise one delete and one insert into the dynamic part. A search (or ``rebuild``,
        ``resort``, ``allowance``) inside the block first brings the indices up to date, so
        results stay exact throughout. The table is not compacted inside the block.
        """
        self._defer += 1
        try:
            yield self
        finally:
            self._defer -= 1
            if self._defer == 0:
                self._flush()

    def _remember(self, rows: np.ndarray) -> None:
        # the indexed values of rows about to change or go (first time in this deferral only;
        # rows added in it are not in the indices yet)
        pend, new = self._pend_old, self._pend_new
        fresh = [r for r in rows.tolist() if r not in pend and r not in new]
        if fresh:
            old = self._values[fresh]
            for r, v in zip(fresh, old, strict=True):
                pend[r] = v

    def _flush(self) -> None:
        """Apply the deferred changes to every index (see :meth:`deferred`)."""
        if not self._pend_old and not self._pend_new:
            return
        m = len(self.metrics)
        old_rows = np.fromiter(self._pend_old.keys(), dtype=np.int32, count=len(self._pend_old))
        old_vals = np.array(list(self._pend_old.values()), dtype=np.float64).reshape(-1, m)
        new_rows = np.array(sorted(self._pend_new), dtype=np.int32)
        self._pend_old = {}
        self._pend_new = set()
        alive = self._alive[old_rows]
        mv_rows, mv_old = old_rows[alive], old_vals[alive]  # moved (or untouched) rows
        mv_new = self._values[mv_rows]
        rm_rows, rm_old = old_rows[~alive], old_vals[~alive]  # removed rows
        ad_rows = new_rows[self._alive[new_rows]]  # added rows still alive
        ad_vals = self._values[ad_rows]
        changed = mv_old != mv_new
        # deletes: moved rows (where the metric changed) and removed rows, at their indexed
        # values; inserts: moved rows and added rows, at their values in the table
        del_vals = np.vstack([mv_old, rm_old])
        del_rows = np.concatenate([mv_rows, rm_rows])
        del_mask = np.vstack([changed, np.ones((rm_rows.shape[0], m), dtype=bool)])
        ins_vals = np.vstack([mv_new, ad_vals])
        ins_rows = np.concatenate([mv_rows, ad_rows])
        ins_mask = np.vstack([changed, np.ones((ad_rows.shape[0], m), dtype=bool)])
        del_all = del_mask.all(axis=0)
        ins_all = ins_mask.all(axis=0)
        n_del_j = del_mask.sum(axis=0)
        n_ins_j = ins_mask.sum(axis=0)
        live = None
        for j, name in enumerate(self.metrics):
            n_del, n_ins = int(n_del_j[j]), int(n_ins_j[j])
            if n_del + n_ins == 0:
                continue
            kv = self._kv[j]
            if kv.needs_rebuild(n_del, n_ins):
                if live is None:
                    live = self._live_rows()
                kv._build(self._values[live, j], live, presorted=False)
                self.stats.static_rebuilds[name] += 1
                continue
            if n_del:
                if del_all[j]:
                    kv._delete(np.ascontiguousarray(del_vals[:, j]), del_rows)
                else:
                    c = del_mask[:, j]
                    kv._delete(np.ascontiguousarray(del_vals[c, j]), del_rows[c])
            if n_ins:
                if ins_all[j]:
                    iv, ir = np.ascontiguousarray(ins_vals[:, j]), ins_rows
                else:
                    c = ins_mask[:, j]
                    iv, ir = np.ascontiguousarray(ins_vals[c, j]), ins_rows[c]
                # the rules were checked above for the deletes and inserts together
                if kv._insert_dynamic(iv, ir):
                    self.stats.static_rebuilds[name] += 1
                else:
                    self.stats.dynamic_inserts[name] = (
                        self.stats.dynamic_inserts.get(name, 0) + n_ins
                    )
        if self._nd is not None:
            d = self._nd_dims
            dc = del_mask[:, d].any(axis=1)
            ic = ins_mask[:, d].any(axis=1)
            n_del, n_ins = int(dc.sum()), int(ic.sum())
            ins_c = np.ascontiguousarray(ins_vals[ic][:, d])
            if n_ins and self._nd.needs_rebuild(ins_c, n_del + n_ins):
                if live is None:
                    live = self._live_rows()
                self._nd._build(np.ascontiguousarray(self._nd_source(live)), live)
                self.stats.static_rebuilds["nd"] += 1
            elif n_del + n_ins:
                if n_del:
                    self._nd.delete(np.ascontiguousarray(del_vals[dc][:, d]), del_rows[dc])
                if n_ins:
                    if self._nd.insert(ins_c, ins_rows[ic]):
                        self.stats.static_rebuilds["nd"] += 1
                    else:
                        self.stats.dynamic_inserts["nd"] = (
                            self.stats.dynamic_inserts.get("nd", 0) + n_ins
                        )

    def rebuild(
        self,
        metrics: Sequence[str] | None = None,
        *,
        compact: bool = True,
        from_table: bool = False,
    ) -> None:
        """Static re-sort and build (thesis Fig. IV.4 "re-sort" and "rebuild database").

        Each index's static part is already sorted: its live entries are merged with its
        sorted dynamic part (O(n), no sort), tombstones dropped, and the k-vector (or the N-D
        cell sequence) built again. ``from_table`` instead sorts every index again from the
        table (what opening a store does).

        Parameters
        ----------
        metrics : sequence of str, optional
            Rebuild only these indices (metric names, ``"nd"`` for the N-D index); default all,
            after dropping removed rows from the table when ``compact``.
        compact : bool
            Drop removed rows from the table (all indices are then rebuilt).
        from_table : bool
            Sort again from the table rather than merge the sorted parts.
        """
        self._flush()
        if metrics is None:
            if compact and self._n_rows > self._n_alive:
                self._compact()
                if from_table:
                    self._build_indices()
            elif from_table:
                self._build_indices()
            else:
                self._fold_all()
            return
        names = list(metrics)
        for name in names:
            if name != "nd":
                self.column(name)
        for name in names:
            if name == "nd":
                if self._nd is not None:
                    self._nd.rebuild()
                    self.stats.static_rebuilds["nd"] += 1
            else:
                self._kv[self._col[name]].rebuild()
                self.stats.static_rebuilds[name] += 1

    def resort(self) -> list[str]:
        """Fold the dynamic part of every index whose allowance reached the threshold.

        Thesis Fig. IV.4 "re-sort database". Returns the names of the rebuilt indices.
        """
        self._flush()
        thr = self.config.allowance_threshold
        todo = [n for j, n in enumerate(self.metrics) if self._kv[j].allowance >= thr > 0]
        if self._nd is not None and self._nd.allowance >= thr > 0:
            todo.append("nd")
        if todo:
            self.rebuild(todo)
        return todo

    def allowance(self) -> dict[str, float]:
        """The allowance A of eq. 4.14 of every index (metric names and ``"nd"``)."""
        self._flush()
        out = {n: self._kv[j].allowance for j, n in enumerate(self.metrics)}
        if self._nd is not None:
            out["nd"] = self._nd.allowance
        return out

    def nbytes(self) -> dict[str, int]:
        """Bytes held: ``table`` (every column, allocated capacity) and ``index``."""
        self._flush()
        table = sum(
            getattr(self, n).nbytes
            for n in ("_values", "_sigmas", "_ids", "_kinds", "_n_obs", "_last_seen", "_alive")
        )
        index = sum(kv.nbytes for kv in self._kv) + (self._nd.nbytes if self._nd else 0)
        return {"table": int(table), "index": int(index)}

    # ================================================================ mutations
    def add(
        self,
        values,
        sigmas=None,
        kinds: Sequence[str] | str = "ellipsoid",
        *,
        n_obs=None,
        last_seen=None,
    ) -> np.ndarray:
        """Add features; returns their new ids (int64, never reused).

        Parameters
        ----------
        values : array_like, shape (n, m)
            Finite metric values, columns in the order of ``metrics``.
        sigmas : array_like, shape (n, m), optional
            Uncertainties (>= 0); default the configured database uncertainty per metric.
        kinds : sequence of str or str
            ``"ellipsoid"`` or ``"prism"`` per row (one string applies to all).
        n_obs : array_like of int, shape (n,), optional
            Observation counts (default 1).
        last_seen : array_like, shape (n,), optional
            Time of the last observation in seconds (default 0).

        Returns
        -------
        numpy.ndarray
            (n,) int64 ids.
        """
        v = self._check_values(values, None, "values")
        n = v.shape[0]
        # defaults are written into the table as scalars (no (n, m) array built per batch)
        s = self._default_sigma if sigmas is None else self._check_sigmas(sigmas, n)
        kc = _KIND_CODE.get(kinds) if isinstance(kinds, str) else None
        if kc is None:
            kc = self._check_kinds(kinds, n)
        no = 1 if n_obs is None else self._check_n_obs(n_obs, n, 1)
        ls = 0.0 if last_seen is None else self._check_last_seen(last_seen, n, 0.0)
        if n == 0:
            return np.empty(0, dtype=np.int64)
        if self._n_rows + n > np.iinfo(np.int32).max:
            raise InputError(f"values: the store holds at most 2**31 - 1 rows, adding {n}")
        self._ensure_capacity(n)
        r0 = self._n_rows
        rows = np.arange(r0, r0 + n, dtype=np.int32)
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._values[r0 : r0 + n] = v
        self._sigmas[r0 : r0 + n] = s
        self._ids[r0 : r0 + n] = ids
        self._kinds[r0 : r0 + n] = kc
        # kc is one code (a single kind given as a str) or one per row
        self._n_areas += int(np.count_nonzero(kc == _KIND_CODE["area"])) * (
            n if np.ndim(kc) == 0 else 1
        )
        self._n_obs[r0 : r0 + n] = no
        self._last_seen[r0 : r0 + n] = ls
        self._alive[r0 : r0 + n] = True
        self._n_rows += n
        self._n_alive += n
        self._next_id += n
        if self._defer:
            self._pend_new.update(rows.tolist())
        else:
            self._index_insert(rows, v)
        if self._backend is not None:
            self._dirty.append(ids)
        return ids

    def update(self, ids, values, sigmas=None, *, n_obs=None, last_seen=None) -> None:
        """Replace the values (and optionally uncertainties, counts, times) of features ``ids``.

        Unchanged entries keep their place in the indices; changed ones move (delete from the
        static or dynamic part, insert into the dynamic part or rebuild, section IV.F).
        ``sigmas``, ``n_obs`` and ``last_seen`` default to the stored ones.
        """
        i = self._check_ids(ids)
        n = i.shape[0]
        v = self._check_values(values, n, "values")
        s = None if sigmas is None else self._check_sigmas(sigmas, n)
        no = None if n_obs is None else self._check_n_obs(n_obs, n, 1)
        ls = None if last_seen is None else self._check_last_seen(last_seen, n, 0.0)
        rows = self._lookup_rows(i).astype(np.int32)
        if n == 0:
            return
        if self._defer:
            self._remember(rows)
            self._values[rows] = v
            self._set_rest(i, rows, s, no, ls)
            return
        old = self._values[rows]
        changed = old != v
        # the table first: an index rebuilt during the moves reads exact values from it
        self._values[rows] = v
        n_changed = changed.sum(axis=0)
        live = None  # live rows ascending, for the indices rebuilt from the table
        for j, name in enumerate(self.metrics):
            k = int(n_changed[j])
            if k == 0:
                continue
            kv = self._kv[j]
            if kv.needs_rebuild(k, k):
                # a move is a delete and an insert (2 changes); when they would revert the
                # index to a static build anyway (section IV.F), build it straight from the
                # table: the same entries, without the deletes and the merge first
                if live is None:
                    live = self._live_rows()
                kv._build(self._values[live, j], live, presorted=False)
                self.stats.static_rebuilds[name] += 1
                continue
            c = changed[:, j]
            nv = np.ascontiguousarray(v[c, j])
            kv._delete(np.ascontiguousarray(old[c, j]), rows[c])
            if kv._insert(nv, rows[c]):
                self.stats.static_rebuilds[name] += 1
            else:
                self.stats.dynamic_inserts[name] = self.stats.dynamic_inserts.get(name, 0) + k
        if self._nd is not None:
            c = changed[:, self._nd_dims].any(axis=1)
            if c.any():
                d = self._nd_dims
                nc = np.ascontiguousarray(v[c][:, d])
                if self._nd.needs_rebuild(nc, 2 * int(c.sum())):
                    if live is None:
                        live = self._live_rows()
                    self._nd._build(np.ascontiguousarray(self._nd_source(live)), live)
                    self.stats.static_rebuilds["nd"] += 1
                elif self._nd.move(np.ascontiguousarray(old[c][:, d]), nc, rows[c]):
                    self.stats.static_rebuilds["nd"] += 1
                else:
                    self.stats.dynamic_inserts["nd"] = self.stats.dynamic_inserts.get(
                        "nd", 0
                    ) + int(c.sum())
        self._set_rest(i, rows, s, no, ls)

    def _set_rest(self, ids, rows, s, no, ls) -> None:
        if s is not None:
            self._sigmas[rows] = s
        if no is not None:
            self._n_obs[rows] = no
        if ls is not None:
            self._last_seen[rows] = ls
        if self._backend is not None:
            self._dirty.append(ids)

    def remove(self, ids, *, reason: str = "removed", survivors=None, stamp_s=None) -> None:
        """Remove features ``ids`` (their ids are never given out again).

        In a store with a file every removal is journaled (table ``removals`` of
        :mod:`cans.kvdb.persist`, written by the :meth:`commit` that deletes the rows, in the
        same transaction), so that ids ever committed = ids present ∪ ids journaled;
        :func:`cans.kvdb.read_removals` reads it back.

        Parameters
        ----------
        ids : array_like of int, shape (n,)
            Live feature ids.
        reason : {"prune", "merge", "loop_merge", "removed"}
            Why map upkeep removed them (``removed``: another reason).
        survivors : array_like of int, shape (n,), optional
            For a merge: the id each removed feature was merged into (-1: none).
        stamp_s : float or array_like of float, shape (n,), optional
            Map time of the removal, seconds (for example the frame's stamp).
        """
        from cans.kvdb.persist import REMOVAL_REASONS

        i = self._check_ids(ids)
        n = i.shape[0]
        if reason not in REMOVAL_REASONS:
            raise InputError(f"reason: expected one of {list(REMOVAL_REASONS)}, got {reason!r}")
        if survivors is None:
            surv = np.full(n, -1, dtype=np.int64)
        else:
            surv = np.asarray(survivors)
            if surv.ndim == 0:
                surv = np.full(n, surv)
            if surv.shape != (n,) or (n and surv.dtype.kind not in "iu"):
                raise InputError(
                    f"survivors: expected integer ids of shape ({n},), got {surv.dtype} {surv.shape}"
                )
            surv = surv.astype(np.int64)
            if n and surv.min() < -1:
                raise InputError(f"survivors: expected ids >= 0 or -1, got {int(surv.min())}")
            if n and reason not in ("merge", "loop_merge") and (surv >= 0).any():
                raise InputError(f"survivors: only a merge has survivors, got reason {reason!r}")
        if stamp_s is None:
            stamp = np.full(n, np.nan)
        else:
            stamp = np.broadcast_to(np.asarray(stamp_s, dtype=float), (n,))
            if not np.isfinite(stamp).all():
                raise InputError("stamp_s: expected finite times, seconds")
        if n and (surv == i).any():
            raise InputError("survivors: a feature cannot be merged into itself")
        rows = self._lookup_rows(i).astype(np.int32)
        if n == 0:
            return
        if self._defer:
            self._remember(rows)
        else:
            old = self._values[rows]
            for j in range(len(self.metrics)):
                self._kv[j]._delete(np.ascontiguousarray(old[:, j]), rows)
            if self._nd is not None:
                self._nd.delete(np.ascontiguousarray(old[:, self._nd_dims]), rows)
        self._alive[rows] = False
        self._n_alive -= i.shape[0]
        if self._backend is not None:
            self._deleted.append(i)
            now = time.time()
            self._journal.extend(
                (
                    idx,
                    reason,
                    None if sv < 0 else sv,
                    None if st != st else st,
                    now,
                )
                for idx, sv, st in zip(i.tolist(), surv.tolist(), stamp.tolist(), strict=True)
            )

    def get(self, ids) -> Rows:
        """The table rows of features ``ids``, in the order given."""
        i = self._check_ids(ids)
        rows = self._lookup_rows(i)
        return Rows(
            ids=i.copy(),
            kinds=tuple(_KIND_NAMES[self._kinds[rows]].tolist()),
            values=self._values[rows],
            sigmas=self._sigmas[rows],
            n_obs=self._n_obs[rows],
            last_seen=self._last_seen[rows],
        )

    def rows(self) -> Rows:
        """Every live row, ascending id."""
        return self.get(self.ids())

    # ================================================================ search
    def _as_bounds(self, value, name: str, nq: int | None) -> np.ndarray:
        # an already float64 C-contiguous array of the right shape is used as it is (the
        # common case: the caller built it with numpy); anything else goes through check_array
        m = len(self.metrics)
        if (
            type(value) is np.ndarray
            and value.dtype == np.float64
            and value.ndim == (1 if nq == 0 else 2)
            and value.shape[-1] == m
            and (nq is None or nq == 0 or value.shape[0] == nq)
            and value.flags.c_contiguous
        ):
            return value
        if nq == 0:
            return check_array(value, name, shape=(m,))
        return check_array(value, name, shape=(nq, m))

    def _check_bounds(self, lo, hi, nq: int | None):
        los = self._as_bounds(lo, "lo", nq)
        his = self._as_bounds(hi, "hi", los.shape[0])
        return self._open_bounds(los, his, nq is None)

    def _open_bounds(self, los: np.ndarray, his: np.ndarray, say_query: bool):
        # NaN -> unbounded side; lo > hi raises. Returns (los, his, bounded columns (k,)).
        los, his, bounded, qi, j = K.open_bounds(los, his)
        if qi >= 0:
            raise InputError(
                f"lo > hi for metric {self.metrics[j]!r}"
                + (f" in query {qi}" if say_query else "")
                + f": lo={los[qi, j]!r}, hi={his[qi, j]!r}"
            )
        return los, his, bounded

    def search(self, lo, hi) -> np.ndarray:
        """Ids of every feature with ``lo <= value <= hi`` on every metric, ascending.

        Parameters
        ----------
        lo, hi : array_like, shape (m,)
            Bounds per metric; NaN means unbounded on that side.
        """
        a = self._as_bounds(lo, "lo", 0)
        b = self._as_bounds(hi, "hi", 0)
        los, his, bounded = self._open_bounds(a[None, :], b[None, :], True)
        return self._ids[self._rows_one(los, his, bounded)]

    def search_rows(
        self, lo, hi, *, kind: str | None = None, limit: int | None = None
    ) -> tuple[Rows, int]:
        """:meth:`search` and :meth:`get` in one call: the rows of the features inside a box.

        The rows come straight from the search's table positions (no id lookup), which makes
        this the fast form of ``store.get(store.search(lo, hi))``.

        Parameters
        ----------
        lo, hi : array_like, shape (m,)
            Bounds per metric; NaN means unbounded on that side.
        kind : {"ellipsoid", "prism"}, optional
            Only features of this kind.
        limit : int, optional
            At most this many rows (>= 0; default all): the first ones, by ascending id.

        Returns
        -------
        rows : Rows
            The matching rows, ascending id (at most ``limit``).
        n_match : int
            How many features matched (of ``kind``) before the limit: ``len(rows) < n_match``
            means the answer was cut at ``limit``.
        """
        a = self._as_bounds(lo, "lo", 0)
        b = self._as_bounds(hi, "hi", 0)
        if kind is None:
            code = -1
        elif isinstance(kind, str) and kind in _KIND_CODE:
            code = _KIND_CODE[kind]
        else:
            raise InputError(f"kind: expected one of {', '.join(KINDS)} or None, got {kind!r}")
        if limit is None:
            lim = np.iinfo(np.int64).max
        elif isinstance(limit, (int, np.integer)) and not isinstance(limit, bool) and limit >= 0:
            lim = int(limit)
        else:
            raise InputError(f"limit: expected an integer >= 0 or None, got {limit!r}")
        los, his, bounded = self._open_bounds(a[None, :], b[None, :], True)
        sel, ids, kinds, values, n_obs, n_match = self._query_rows(los, his, bounded, code, lim)
        rows = Rows(
            ids=ids,
            kinds=tuple(kinds),
            values=values,
            sigmas=self._sigmas[sel],
            n_obs=n_obs,
            last_seen=self._last_seen[sel],
        )
        return rows, n_match

    def _query_rows(
        self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray, code: int, limit: int
    ) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray, np.ndarray, int]:
        """:meth:`search_rows` on checked input (the query agent's path; no validation).

        ``los, his``: (1, m) float64 C-contiguous, open sides -inf / +inf (not NaN), lo <= hi;
        ``bounded``: int64 ascending, the columns with a finite side; ``code`` -1 or a kind
        code; ``limit`` >= 0. Returns ``(table rows, ids, kinds (list of str), values,
        n_obs, n_match)``, the arrays new.
        """
        if self._pend_old or self._pend_new:
            self._flush()
        vals = self._values
        if self._n_alive > 0 and bounded.shape[0] > 0 and self._n_rows > self.config.scan_work:
            # the search and the gather in one compiled call (the usual case)
            best = self._choose_one(los, his, bounded)
            if best < 0:
                nd = self._nd
                out = K.nd_query_rows(
                    nd.start, nd.srows, nd.svals, self._nd_dims, nd.glo, nd.ginv, nd.nc,
                    nd.ohead, nd.orow, nd.onext, nd.ovals, nd.n_ovf, vals, los, his,
                    nd.coord_dtype == np.float32, bounded, self._kinds, code, limit,
                    self._ids, self._n_obs,
                )  # fmt: skip
            else:
                kv = self._kv[best]
                out = K.kv_query_rows(
                    kv.ys, kv.rows, kv.k, kv.m, kv.q, *kv.dyn_args(), best,
                    kv.key_dtype != np.float64, vals, los, his, bounded, self._kinds, code,
                    limit, self._ids, self._n_obs,
                )  # fmt: skip
        else:
            rows = self._rows_one(los, his, bounded)
            out = K.gather_rows(rows, self._kinds, code, limit, self._ids, vals, self._n_obs)
        values, cols, n_match, n_prism = out
        k = values.shape[0]
        if code >= 0:
            kinds = [KINDS[code]] * k
        elif n_prism == k:
            kinds = [KINDS[1]] * k
        elif n_prism == 0 and not self._n_areas:  # (the kernel counts prisms only)
            kinds = [KINDS[0]] * k
        else:
            kinds = _KIND_NAMES[cols[2]].tolist()
        return cols[3], cols[0], kinds, values, cols[1], int(n_match)

    def _rows_one(self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray) -> np.ndarray:
        """The table rows (int32, ascending) inside one checked box (1, m) (see
        :meth:`_search_flat` for the form of the arguments)."""
        if self._pend_old or self._pend_new:
            self._flush()
        if self._n_alive > 0 and bounded.shape[0] > 0 and self._n_rows > self.config.scan_work:
            return self._search_one(los, his, bounded)
        if self._n_alive == 0:
            return np.zeros(0, dtype=np.int32)
        if bounded.shape[0] == 0:
            self.stats.queries["all"] = self.stats.queries.get("all", 0) + 1
            return self._live_rows()
        flat, _ = K.scan_cols(self._values, self._alive, self._n_rows, los, his, bounded)
        self.stats.queries["scan"] = self.stats.queries.get("scan", 0) + 1
        return flat

    def bounds(self, ranges: dict) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` of shape (m,) from ``{metric: (lo, hi)}`` (other metrics unbounded;
        None or NaN for an open side). Unknown names raise :class:`UnknownMetricError`."""
        if not isinstance(ranges, dict):
            raise InputError(f"ranges: expected a dict of metric -> (lo, hi), got {ranges!r}")
        m = len(self.metrics)
        lo = np.full(m, np.nan)
        hi = np.full(m, np.nan)
        for name, pair in ranges.items():
            j = self.column(name)
            try:
                a, b = pair
                lo[j] = np.nan if a is None else float(a)
                hi[j] = np.nan if b is None else float(b)
            except (TypeError, ValueError):
                raise InputError(f"ranges[{name!r}]: expected (lo, hi), got {pair!r}") from None
        return lo, hi

    def search_ranges(self, ranges: dict) -> np.ndarray:
        """:meth:`search` with bounds by metric name: ``store.search_ranges({"x": (0, 1)})``."""
        return self.search(*self.bounds(ranges))

    def search_many(self, lo, hi) -> list[np.ndarray]:
        """:meth:`search` for a batch of boxes ``lo, hi`` of shape (q, m): a list of id arrays."""
        ids, off = self.search_many_flat(lo, hi)
        o = off.tolist()
        return [ids[a:b] for a, b in zip(o[:-1], o[1:], strict=True)]

    def search_many_flat(self, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`search_many` as one flat id array and offsets (q + 1,): query ``i`` is
        ``ids[off[i]:off[i + 1]]`` (the fastest form for big batches)."""
        bounds = self._check_bounds(lo, hi, None)
        if self._pend_old or self._pend_new:
            self._flush()
        return self._search_flat(*bounds)

    def _search_flat(
        self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        # los, his: checked (q, m) float64 with infinite (not NaN) open sides, lo <= hi;
        # bounded: the columns with a finite side in some query. An unbounded metric never
        # filters a row and its 1-D index would hand out every row: it is not estimated.
        nq = los.shape[0]
        if nq == 0 or self._n_alive == 0:
            return np.empty(0, dtype=np.int64), np.zeros(nq + 1, dtype=np.int64)
        if bounded.shape[0] == 0:
            self.stats.queries["all"] = self.stats.queries.get("all", 0) + nq
            every = self.ids()
            return np.tile(every, nq), np.arange(nq + 1, dtype=np.int64) * every.shape[0]
        vals = self._values
        if self._n_rows * nq <= self.config.scan_work:
            # a small table: one pass over its rows, checking the bounded columns only, costs
            # less than choosing and searching an index (the threshold is measured, see docs)
            flat, counts = K.scan_cols(vals, self._alive, self._n_rows, los, his, bounded)
            self.stats.queries["scan"] = self.stats.queries.get("scan", 0) + nq
            off = np.zeros(nq + 1, dtype=np.int64)
            np.cumsum(counts, out=off[1:])
            return self._ids[flat], off
        if nq == 1:
            flat = self._search_one(los, his, bounded)
            return self._ids[flat], np.array([0, flat.shape[0]], dtype=np.int64)
        parts = []
        for c, qsel in self._groups(los, his, bounded):
            if c < 0:
                flat, counts = self._nd.search_many(vals, self._nd_dims, los, his, qsel, bounded)
                name = "nd"
            else:
                kv = self._kv[c]
                flat, counts = K.kv_search_many(
                    kv.ys, kv.rows, kv.k, kv.m, kv.q, *kv.dyn_args(), c,
                    kv.key_dtype != np.float64, vals, los, his, qsel, bounded,
                )  # fmt: skip
                name = self.metrics[c]
            self.stats.queries[name] = self.stats.queries.get(name, 0) + int(qsel.shape[0])
            parts.append((qsel, flat, counts))
        if len(parts) == 1:
            _, flat, counts = parts[0]
            off = np.zeros(nq + 1, dtype=np.int64)
            np.cumsum(counts, out=off[1:])
        else:
            qsel = np.concatenate([p[0] for p in parts])
            flat = np.concatenate([p[1] for p in parts])
            counts = np.concatenate([p[2] for p in parts])
            flat, off = K.scatter_segments(flat, counts, qsel, nq)
        return self._ids[flat], off

    def _choose_one(self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray) -> int:
        """The index :meth:`_plan` would choose for one query (1, m): a column number, or -1
        for the N-D index (counted in ``stats.queries``). The table must have live rows and
        ``bounded`` at least one column."""
        lo, hi = los[0], his[0]
        cols = bounded.tolist()
        best, best_c = -1, np.inf
        nd = self._nd
        if nd is not None and len(nd) > 0 and not self._nd_cols.isdisjoint(cols):
            best_c = nd.estimate_one(self._nd_dims, lo, hi)
        kvs = self._kv
        for j in cols if best_c > _CHEAP else ():
            kv = kvs[j]
            c = K.kv_estimate_one(kv.ys, kv.k, kv.m, kv.q, kv.nd, lo[j], hi[j])
            if c < best_c or (best < 0 and c == best_c):
                best, best_c = j, c
        name = "nd" if best < 0 else self.metrics[best]
        q = self.stats.queries
        q[name] = q.get(name, 0) + 1
        return best

    def _search_one(self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray) -> np.ndarray:
        # one query (1, m) from the index :meth:`_plan` would choose for it; returns rows
        best = self._choose_one(los, his, bounded)
        if best < 0:
            flat, _ = self._nd.search_many(self._values, self._nd_dims, los, his, _Q0, bounded)
            return flat
        kv = self._kv[best]
        flat, _ = K.kv_search_many(
            kv.ys, kv.rows, kv.k, kv.m, kv.q, *kv.dyn_args(), best,
            kv.key_dtype != np.float64, self._values, los, his, _Q0, bounded,
        )  # fmt: skip
        return flat

    def _groups(self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray) -> list:
        """The queries grouped by the index :meth:`_plan` chooses: ``[(index, qsel)]`` with
        ``index`` a column number or -1 (N-D), ``qsel`` ascending int64 query numbers."""
        nq = los.shape[0]
        if nq > _SMALL_BATCH:
            choice = self._plan(los, his, bounded)
            return [(int(c), np.flatnonzero(choice == c)) for c in np.unique(choice)]
        # a few queries: the same choice (first minimum, the N-D index last) on Python lists,
        # cheaper than the array bookkeeping of _plan
        qall = np.arange(nq, dtype=np.int64)
        nd = self._nd
        nd_cost = None
        if nd is not None and len(nd) > 0 and bool(self._is_nd[bounded].any()):
            nd_cost = nd.estimate(self._nd_dims, los, his, qall)
            if nd_cost.max() <= _CHEAP:
                return [(-1, qall)]
        cands = []
        for j in bounded.tolist():
            kv = self._kv[j]
            cands.append((j, K.kv_estimate(kv.ys, kv.k, kv.m, kv.q, kv.nd, los, his, j, qall)))
        if nd_cost is not None:
            cands.append((-1, nd_cost))
        cands = [(j, c.tolist()) for j, c in cands]
        groups: dict[int, list[int]] = {}
        for i in range(nq):
            best, best_c = cands[0][0], cands[0][1][i]
            for j, c in cands[1:]:
                if c[i] < best_c:
                    best, best_c = j, c[i]
            groups.setdefault(best, []).append(i)
        return [(c, np.array(q, dtype=np.int64)) for c, q in sorted(groups.items())]

    def _plan(self, los: np.ndarray, his: np.ndarray, bounded: np.ndarray) -> np.ndarray:
        """Per query: the index to answer from (column number, or -1 for the N-D index).

        Only the metrics in ``bounded`` (and the N-D index when one of its metrics is among
        them) are estimated: an unbounded metric's estimate is the whole index, never below
        that of a bounded one, so leaving it out changes no choice that matters. A query whose
        N-D estimate is at most ``_CHEAP`` goes to the N-D index without 1-D estimates.
        """
        nq = los.shape[0]
        qall = np.arange(nq, dtype=np.int64)
        m = len(self.metrics)
        nd_on = self._nd is not None and len(self._nd) > 0 and bool(self._is_nd[bounded].any())
        cost = np.full((nq, m + 1), np.inf)
        need = qall
        if nd_on:
            cost[:, m] = self._nd.estimate(self._nd_dims, los, his, qall)
            # as for single queries: where the N-D estimate is small the 1-D indices are not
            # estimated (two random reads of a k-vector per metric and query, 0.3-0.8 us per
            # association box at 10^6 rows, more than a better choice could save)
            need = np.flatnonzero(cost[:, m] > _CHEAP)
        if need.shape[0]:
            for j in bounded.tolist():
                kv = self._kv[j]
                cost[need, j] = K.kv_estimate(kv.ys, kv.k, kv.m, kv.q, kv.nd, los, his, j, need)
        best = np.argmin(cost, axis=1)
        return np.where(best == m, -1, best)

    def brute_force(self, lo, hi) -> np.ndarray:
        """Ids inside the box by a full scan of the table (the truth of tests)."""
        los, his, _ = self._check_bounds(
            np.asarray(lo, float)[None], np.asarray(hi, float)[None], 1
        )
        flat, _ = K.scan_many(
            self._values, self._alive, self._n_rows, los, his, np.zeros(1, np.int64)
        )
        return self._ids[flat]

    def nearest(self, values, weights, candidates) -> int:
        """The candidate closest to ``values`` in weighted distance (thesis "trim").

        ``d^2 = sum_j (w_j (values_j - stored_j))^2`` over the metrics whose ``values`` entry is
        not NaN; ties go to the smallest id.

        Parameters
        ----------
        values : array_like, shape (m,)
            The observed feature (NaN entries are ignored).
        weights : array_like, shape (m,) or None
            Non-negative metric weights (None: all 1).
        candidates : array_like of int, shape (k,), k >= 1
            Feature ids to choose from.
        """
        m = len(self.metrics)
        v = check_array(values, "values", shape=(m,))
        if np.isinf(v).any():
            raise InputError("values: expected finite values or NaN (ignored), got infinity")
        w = (
            np.ones(m)
            if weights is None
            else check_array(weights, "weights", shape=(m,), finite=True)
        )
        if (w < 0).any():
            raise InputError(f"weights: expected weights >= 0, got {w.tolist()}")
        c = self._check_ids(candidates, "candidates")
        if c.shape[0] == 0:
            raise InputError("candidates: expected at least one id, got none")
        rows = self._lookup_rows(c)
        use = ~np.isnan(v)
        diff = (self._values[rows][:, use] - v[use]) * w[use]
        d2 = np.einsum("ij,ij->i", diff, diff)
        best = np.flatnonzero(d2 == d2.min())
        return int(c[best].min())

    def nearest_many(self, values, weights, ids, offsets) -> np.ndarray:
        """:meth:`nearest` for a batch, on the output of :meth:`search_many_flat`.

        Parameters
        ----------
        values : array_like, shape (q, m)
            Observed features (NaN entries ignored).
        weights : array_like, shape (m,) or (q, m), or None
            Non-negative weights (per query when 2-D).
        ids, offsets : array_like
            Candidates of query ``i``: ``ids[offsets[i]:offsets[i + 1]]``.

        Returns
        -------
        numpy.ndarray
            (q,) int64: the nearest candidate per query, -1 where there is none.
        """
        m = len(self.metrics)
        v = check_array(values, "values", shape=(None, m))
        q = v.shape[0]
        if np.isinf(v).any():
            raise InputError("values: expected finite values or NaN (ignored), got infinity")
        if weights is None:
            w = np.ones((q, m))
        else:
            w = check_array(weights, "weights", finite=True)
            if w.shape == (m,):
                w = np.broadcast_to(w, (q, m))
            elif w.shape != (q, m):
                raise InputError(f"weights: expected shape ({m},) or ({q}, {m}), got {w.shape}")
            if (w < 0).any():
                raise InputError("weights: expected weights >= 0")
            w = np.ascontiguousarray(w)
        off = np.asarray(offsets)
        if off.shape != (q + 1,) or off.dtype.kind not in "iu":
            raise InputError(
                f"offsets: expected integers of shape ({q + 1},), got {off.dtype} {off.shape}"
            )
        i = np.asarray(ids)
        if i.ndim != 1 or (i.size and i.dtype.kind not in "iu"):
            raise InputError(f"ids: expected a 1-D integer array, got {i.dtype} {i.shape}")
        off = off.astype(np.int64)
        if off[0] != 0 or off[-1] != i.shape[0] or (np.diff(off) < 0).any():
            raise InputError("offsets: expected non-decreasing offsets from 0 to len(ids)")
        rows = self._lookup_rows(i.astype(np.int64))
        best = K.trim_many(self._values, rows.astype(np.int64), off, v, w)
        return np.where(best >= 0, self._ids[np.maximum(best, 0)], -1)

    # ================================================================ arrays (persistence, shared memory)
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The live table as arrays (``ids kinds values sigmas n_obs last_seen next_id``)."""
        n = self._n_rows
        live = np.flatnonzero(self._alive[:n])
        return {
            "ids": self._ids[live],
            "kinds": self._kinds[live],
            "values": self._values[live],
            "sigmas": self._sigmas[live],
            "n_obs": self._n_obs[live],
            "last_seen": self._last_seen[live],
            "next_id": np.array([self._next_id], dtype=np.int64),
        }

    @classmethod
    def from_arrays(
        cls, metrics: Sequence[str], arrays: dict[str, np.ndarray], config: KvdbConfig | None = None
    ) -> Store:
        """A store holding the table ``arrays`` (as from :meth:`to_arrays`), index rebuilt."""
        s = cls(metrics, config)
        s._load_arrays(**arrays)
        return s

    def _load_arrays(self, ids, kinds, values, sigmas, n_obs, last_seen, next_id) -> None:
        n = ids.shape[0]
        m = len(self.metrics)
        ids = np.asarray(ids, dtype=np.int64)
        if n and (np.diff(ids) <= 0).any():
            order = np.argsort(ids, kind="stable")
            ids, kinds, values, sigmas, n_obs, last_seen = (
                a[order] for a in (ids, kinds, values, sigmas, n_obs, last_seen)
            )
            if (np.diff(ids) == 0).any():
                raise InputError("ids: duplicate ids in the table")
        values = np.asarray(values, dtype=np.float64).reshape(n, m)
        sigmas = np.asarray(sigmas, dtype=np.float64).reshape(n, m)
        if n and not (np.isfinite(values).all() and np.isfinite(sigmas).all()):
            raise InputError("values: the table holds non-finite values or uncertainties")
        kinds = np.asarray(kinds, dtype=np.int8)
        if n and (kinds.min() < 0 or kinds.max() >= len(KINDS)):
            raise InputError(f"kinds: codes outside 0..{len(KINDS) - 1}")
        cap = max(16, n)
        self._values = np.empty((cap, m))
        self._sigmas = np.empty((cap, m))
        self._ids = np.empty(cap, dtype=np.int64)
        self._kinds = np.empty(cap, dtype=np.int8)
        self._n_obs = np.empty(cap, dtype=np.int64)
        self._last_seen = np.empty(cap)
        self._alive = np.zeros(cap, dtype=np.bool_)
        self._values[:n] = values
        self._sigmas[:n] = sigmas
        self._ids[:n] = ids
        self._kinds[:n] = kinds
        self._n_areas = int((kinds == _KIND_CODE["area"]).sum())
        self._n_obs[:n] = n_obs
        self._last_seen[:n] = last_seen
        self._alive[:n] = True
        self._n_rows = self._n_alive = n
        nxt = int(np.asarray(next_id).reshape(-1)[0]) if np.size(next_id) else 0
        self._next_id = max(nxt, int(ids[-1]) + 1 if n else 0)
        self._build_indices()
