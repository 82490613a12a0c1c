"""The 1-D k-vector (Mortari & Neta 2000; thesis eqs. 4.1-4.4, 4.11-4.14), static and dynamic.

A :class:`KVector` indexes one metric. Its *static part* is what the thesis calls a Sorting
Index: the row numbers sorted by value (``rows``), the sorted values (``ys``), the k-vector
``k`` and the line ``z(i) = m i + q`` through the first and last sorted values widened by a
small ``zeta`` (eqs. 4.12-4.13)::

    m = (y_max - y_min + 2 zeta) / (n - 1)        q = y_min - m - zeta
    k(i) = #{ j : ys[j] <= m i + q },   i = 1..n   (so k(1) = 0 and k(n) = n)

A range ``[a, b]`` maps to ``j_a = floor((a - q) / m)`` and ``j_b = ceil((b - q) / m)``
(eqs. 4.3-4.4); ``k(j_a) + 1 .. k(j_b)`` (eqs. 4.1-4.2) is then a superset of the answer that
differs from it only by entries in the two boundary bins, which are checked exactly (a binary
search inside the bracket ``[k(j - 1), k(j + 1)]``, widened if floating-point rounding ever
moved it), so the result is exact.

Dynamic part (section IV.F), log-structured so that sustained inserts stay cheap: rows
inserted after the static build go first into *level-0 buckets* (the value range of the
static build cut into equal buckets of a few dozen slots; an insert is an append to its
bucket, no sort), which are flushed as one *sorted run* when a bucket fills (each bucket sorted
on its own: they hold disjoint ranges). At most ``_MAX_RUNS`` runs are kept; the two newest
are merged while there are more, or while the older is less than half the newer (so sizes
shrink geometrically towards the newest and an entry is merged O(log(n / run)) times);
once the runs hold as many entries as the static part, everything is
folded into a new static sort and build (eqs. 4.11-4.13 again), so the static part always
holds at least half the entries. A search reads the static k-vector, each run (binary search)
and the buckets overlapping the range. Deleted entries become tombstones (row ``-1``)
wherever they are; merges and builds drop them.

The allowance of eq. 4.14, ``A = n_B / (n_old - 1)`` (the magnitude of
``1 - m_old / m_new``), measures how far the static line has drifted from the entries it
maps. Here an insert never touches a built k-vector (it lands in a bucket or a run with its
own range), so ``n_B`` counts the entries *removed* from the static part since its build
(deletes, and the old side of moves); when ``A`` would reach ``allowance_threshold`` the
metric reverts to a static sort and build. ``allowance_threshold = 0`` keeps the static
k-vector of the thesis: every change rebuilds.

References
----------
D. Mortari and B. Neta, "k-vector range searching techniques", AAS/AIAA Space Flight Mechanics
Meeting, paper AAS 00-128, 2000.
"""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array
from cans.kvdb import _kernels as K

__all__ = ["KVector", "key_hi", "key_lo"]

_F32MAX = float(np.finfo(np.float32).max)
# level-0 buckets: slots per bucket, static entries per bucket, most buckets. 16384 x 32 slots
# take 4 MB (float32 keys) and flush every ~300 000 uniform inserts (see docs/kvdb.md)
_L0_CAP = 32
_L0_LOAD = 32
_L0_MAX_BUCKETS = 16384
_MAX_RUNS = 6  # sorted runs kept before the newest are merged
# a level-0 slot holds its key and row side by side: an insert then writes one cache line,
# not two (about 20 % of the level-0 insert at 6 x 4 MB of buckets); the kernels take the two
# fields as strided views
_SLOT = {
    "float32": np.dtype([("k", np.float32), ("r", np.int32)]),
    "float64": np.dtype([("k", np.float64), ("r", np.int32)], align=True),
}
# before the first insert: two never-used slots (bcnt is empty, so no kernel reads them),
# so that the field views are strided like allocated ones; an empty (or one-slot) view is
# contiguous and numba would compile every kernel a second time for that layout
_EMPTY_SLOTS = {name: np.zeros(2, dt) for name, dt in _SLOT.items()}
_EMPTY_ROWS = np.empty(0, np.int32)


def _to_key(y: np.ndarray, dtype) -> np.ndarray:
    if dtype == np.float64:
        return np.ascontiguousarray(y, dtype=np.float64)
    if y.dtype == np.float32:
        return np.ascontiguousarray(y)
    with np.errstate(over="ignore", invalid="ignore"):
        return np.clip(y, -_F32MAX, _F32MAX).astype(np.float32)


def key_lo(a, dtype) -> np.ndarray:
    """Largest key value <= ``a`` (float64 array): ``a`` itself for float64 keys, else the
    float32 number at or below it, so that every value >= ``a`` has a key >= the result."""
    a = np.asarray(a, dtype=np.float64)
    if dtype == np.float64:
        return a
    with np.errstate(over="ignore", invalid="ignore"):
        k = np.clip(a, -_F32MAX, _F32MAX).astype(np.float32)
        k = np.where(k.astype(np.float64) > a, np.nextafter(k, np.float32(-np.inf)), k)
        return np.where(np.isneginf(a), -np.inf, k.astype(np.float64))


def key_hi(b, dtype) -> np.ndarray:
    """Smallest key value >= ``b``: every value <= ``b`` has a key <= the result."""
    b = np.asarray(b, dtype=np.float64)
    if dtype == np.float64:
        return b
    with np.errstate(over="ignore", invalid="ignore"):
        k = np.clip(b, -_F32MAX, _F32MAX).astype(np.float32)
        k = np.where(k.astype(np.float64) < b, np.nextafter(k, np.float32(np.inf)), k)
        return np.where(np.isposinf(b), np.inf, k.astype(np.float64))


def _check_rows(rows, n: int, name: str = "rows") -> np.ndarray:
    arr = np.asarray(rows)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise InputError(f"{name}: expected shape ({n},), got {tuple(arr.shape)}")
    if arr.dtype.kind not in "iu":
        raise InputError(f"{name}: expected an integer array, got dtype {arr.dtype}")
    if n and (arr.min() < 0 or arr.max() > np.iinfo(np.int32).max):
        raise InputError(
            f"{name}: expected row numbers in [0, 2**31), got {arr.min()}..{arr.max()}"
        )
    return np.ascontiguousarray(arr, dtype=np.int32)


class KVector:
    """A 1-D k-vector over one metric, with dynamic insert, delete and move.

    Parameters
    ----------
    values : array_like, shape (n,)
        Finite values of the metric.
    rows : array_like of int, shape (n,), optional
        The row number stored with each value (default ``0..n-1``); searches return rows.
    zeta : float, optional
        The small widening of eqs. 4.12-4.13, relative to ``max(y_max - y_min, |y|, 1)``.
    allowance_threshold : float, optional
        ``A_THRESH`` of section IV.F; 0 means every insert rebuilds (the static k-vector).
    key_dtype : {numpy.float64, numpy.float32}, optional
        dtype of the sorted keys ``ys``. float32 keys (the values rounded to nearest, which
        keeps their order) halve the memory; a key range then brackets a superset of the
        answer, which the caller checks on the exact values (the :class:`Store` does, from its
        table; :meth:`search` needs ``source`` for it).
    source : callable, optional
        ``source(rows) -> values`` (float64) for the exact check of float32 keys in
        :meth:`search`.

    Examples
    --------
    >>> kv = KVector([5.0, 1.0, 3.0, 3.0, 9.0])
    >>> kv.search(2.0, 5.0)
    array([2, 3, 0], dtype=int32)
    """

    def __init__(
        self,
        values,
        rows=None,
        *,
        zeta: float = 1e-9,
        allowance_threshold: float = 0.1,
        key_dtype=np.float64,
        source=None,
        _trusted: bool = False,
    ) -> None:
        if _trusted:  # the Store's own finite table and row numbers
            y = np.ascontiguousarray(values, dtype=np.float64)
            r = rows
        else:
            y = check_array(values, "values", ndim=1, finite=True)
            r = (
                np.arange(y.shape[0], dtype=np.int32)
                if rows is None
                else _check_rows(rows, y.shape[0])
            )
        if not (np.isfinite(zeta) and zeta > 0):
            raise InputError(f"zeta: expected a finite number > 0, got {zeta!r}")
        if not (0 <= allowance_threshold <= 1):
            raise InputError(
                f"allowance_threshold: expected in [0, 1], got {allowance_threshold!r}"
            )
        if np.dtype(key_dtype) not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise InputError(f"key_dtype: expected float64 or float32, got {key_dtype!r}")
        self.key_dtype = np.dtype(key_dtype).type
        self.source = source
        self.zeta = float(zeta)
        self.allowance_threshold = float(allowance_threshold)
        self.n_static_builds = 0
        self.n_dynamic_inserts = 0
        self._build(y, r, presorted=False)

    # ---------------------------------------------------------------- static sort and build
    def _build(self, y: np.ndarray, r: np.ndarray, *, presorted: bool) -> None:
        # rounding to the key dtype is monotone, so sorting the keys sorts the values
        keys = _to_key(y, self.key_dtype)
        if presorted:
            ys, rows = keys, r
        else:
            ys, rows = K.bucket_sort_pairs(keys, r)
        n = ys.shape[0]
        self.ys = ys
        self.rows = np.ascontiguousarray(rows, dtype=np.int32)
        ys = self.ys
        if n:
            y_min, y_max = float(ys[0]), float(ys[-1])
        else:
            y_min = y_max = 0.0
        scale = max(y_max - y_min, abs(y_min), abs(y_max), 1.0)
        zeta = self.zeta * scale
        # eqs. 4.12-4.13; with fewer than two values any positive slope is valid
        self.m = (y_max - y_min + 2.0 * zeta) / max(n - 1, 1)
        self.q = y_min - self.m - zeta
        self.y_min, self.y_max = y_min, y_max
        self.k = K.kvector_build(self.ys, self.m, self.q)
        self.n_old = n
        self.n_changes = 0
        self.n_dead = 0
        self.n_static_builds += 1
        self._reset_dynamic()

    def _reset_dynamic(self) -> None:
        kd = self.key_dtype
        self.dys = np.empty(0, dtype=kd)  # the runs, newest last: run i at doff[i]:doff[i+1]
        self.drows = np.empty(0, dtype=np.int32)
        self.doff = np.zeros(1, dtype=np.int64)
        self._tk = np.empty(0, dtype=kd)  # merge scratch
        self._tr = np.empty(0, dtype=np.int32)
        # level-0 buckets (allocated by the first insert): about one per _L0_LOAD static
        # entries, a power of two up to _L0_MAX_BUCKETS, _L0_CAP slots each
        nb = 1
        while nb < _L0_MAX_BUCKETS and nb * _L0_LOAD < self.n_old:
            nb *= 2
        self._l0_buckets = nb
        self._bslots = _EMPTY_SLOTS[np.dtype(kd).name]
        self.bkeys = self._bslots["k"]
        self.brows = self._bslots["r"]
        self.bcnt = _EMPTY_ROWS
        span = self.y_max - self.y_min
        self.bq0 = float(self.y_min)
        self.bs0 = float(nb / span) if span > 0 and np.isfinite(nb / span) else 0.0
        self.n_l0 = 0  # level-0 slots used (tombstones included)
        self.nd = 0  # live entries of the dynamic part (runs and buckets)
        self.n_ddead = 0  # tombstones in the dynamic part

    def dyn_args(self) -> tuple:
        """The dynamic part as the kernels take it: ``(dys, drows, doff, bkeys, brows, bcnt,
        bq0, bs0)``."""
        return (
            self.dys, self.drows, self.doff, self.bkeys, self.brows, self.bcnt, self.bq0, self.bs0
        )  # fmt: skip

    def rebuild(self) -> None:
        """Static sort and build of every live entry (folds the dynamic part in)."""
        v, r = self._collect()
        self._build(v, r, presorted=True)

    def _collect(self) -> tuple[np.ndarray, np.ndarray]:
        # every live (key, row), sorted: flush level 0 into a run, merge the runs into one
        # (newest first: they shrink geometrically towards the newest, so the small ones move
        # most), then one branch-free merge with the static part. The k-way merge of every
        # part at once moved each entry once but compared k heads per entry: 25 % slower.
        self._flush_l0(cascade=False)
        while self.n_runs > 1:
            self._merge_top()
        e = int(self.doff[-1])
        return K.kv_fold(self.ys, self.rows, self.dys, self.drows, int(self.doff[0]), e)

    def _ensure_runs(self, extra: int) -> None:
        need = int(self.doff[-1]) + extra
        if need > self.dys.shape[0]:
            cap = max(need, 2 * self.dys.shape[0], 1024)
            dys = np.empty(cap, dtype=self.key_dtype)
            drows = np.empty(cap, dtype=np.int32)
            e = int(self.doff[-1])
            dys[:e] = self.dys[:e]
            drows[:e] = self.drows[:e]
            self.dys, self.drows = dys, drows

    def _flush_l0(self, *, cascade: bool = True) -> None:
        """Level-0 buckets -> one new sorted run; then merge runs (and fold) by the rules."""
        if self.n_l0 == 0:
            return
        self._ensure_runs(self.n_l0)
        e0 = int(self.doff[-1])
        e1 = int(K.l0_flush(self.bkeys, self.brows, self.bcnt, self.dys, self.drows, e0))
        self.n_ddead -= self.n_l0 - (e1 - e0)  # tombstones of the buckets were dropped
        self.n_l0 = 0
        if e1 > e0:
            self.doff = np.append(self.doff, e1)
        if cascade:
            # tiered: runs of similar size stack up (each costs a search a binary search, but
            # no merge) until there are _MAX_RUNS; the two newest merge while there are more,
            # or while the older is under half the newer, so sizes grow geometrically
            # downwards and an entry is merged O(log) times before the fold
            sizes = np.diff(self.doff)
            while sizes.shape[0] >= 2 and (sizes.shape[0] > _MAX_RUNS or 2 * sizes[-2] < sizes[-1]):
                self._merge_top()
                sizes = np.diff(self.doff)

    def _merge_top(self) -> None:
        s1, e1, e2 = (int(x) for x in self.doff[-3:])
        if self._tk.shape[0] < e1 - s1:
            cap = max(e1 - s1, 2 * self._tk.shape[0])
            self._tk = np.empty(cap, dtype=self.key_dtype)
            self._tr = np.empty(cap, dtype=np.int32)
        w = int(K.merge_runs(self.dys, self.drows, s1, e1, e2, self._tk, self._tr))
        self.n_ddead -= e2 - w  # tombstones dropped by the merge
        self.doff = np.append(self.doff[:-2], w) if w > s1 else self.doff[:-2].copy()

    # ---------------------------------------------------------------- properties
    def __len__(self) -> int:
        return self.n_old - self.n_dead + self.nd

    @property
    def allowance(self) -> float:
        """A of eq. 4.14: entries removed from the static part since its build over
        ``n_old - 1`` (inserts never change a built k-vector here, see the module notes)."""
        return self.n_changes / max(self.n_old - 1, 1)

    @property
    def n_runs(self) -> int:
        """Sorted runs in the dynamic part (level-0 buckets not counted)."""
        return int(self.doff.shape[0] - 1)

    @property
    def nbytes(self) -> int:
        """Bytes held by the index arrays."""
        return sum(
            a.nbytes
            for a in (
                self.ys, self.rows, self.k, self.dys, self.drows, self.doff, self._tk, self._tr,
                self._bslots, self.bcnt,
            )
        )  # fmt: skip

    # ---------------------------------------------------------------- search
    def search(self, a: float, b: float) -> np.ndarray:
        """Rows whose value ``y`` satisfies ``a <= y <= b``, ascending.

        NaN bounds mean unbounded on that side; ``a > b`` raises :class:`InputError`.
        """
        a = -np.inf if a is None or np.isnan(a) else float(a)
        b = np.inf if b is None or np.isnan(b) else float(b)
        if a > b:
            raise InputError(f"search range: expected a <= b, got a={a!r} > b={b!r}")
        exact = self.key_dtype == np.float64
        if not exact and self.source is None:
            raise InputError("search: float32 keys need a source of exact values")
        cand = self._candidates(a, b)
        if not exact and cand.size:
            v = np.asarray(self.source(cand), dtype=np.float64)
            cand = cand[(v >= a) & (v <= b)]
        return np.sort(cand)

    def _candidates(self, a: float, b: float) -> np.ndarray:
        # rows whose key lies in the key range of [a, b] (every part of the index)
        ka = float(key_lo(a, self.key_dtype))
        kb = float(key_hi(b, self.key_dtype))
        return K.kv_candidates(self.ys, self.rows, self.k, self.m, self.q, *self.dyn_args(), ka, kb)

    def bounds(self, a: float, b: float) -> tuple[int, int]:
        """Slots ``[start, end)`` of the static part whose keys lie in ``[a, b]`` (0-based).

        ``start`` is ``k_start - 1`` of eq. 4.1 after the exact boundary check (for float32
        keys, the key range bracketing ``[a, b]``).
        """
        return (
            int(K.kv_lower(self.ys, self.k, self.m, self.q, float(key_lo(a, self.key_dtype)))),
            int(K.kv_upper(self.ys, self.k, self.m, self.q, float(key_hi(b, self.key_dtype)))),
        )

    # ---------------------------------------------------------------- dynamic operations
    def needs_rebuild(self, n_del: int, n_ins: int) -> bool:
        """Whether ``n_del`` deletes and ``n_ins`` inserts take a static sort and build.

        True for an index of fewer than two entries at its build, for every change with
        ``allowance_threshold = 0``, and when ``A`` with the deletes reaches the threshold.
        """
        if n_del + n_ins == 0:
            return False
        thr = self.allowance_threshold
        if thr == 0 or (n_ins and self.n_old < 2):
            return True
        # deletes push A up; an insert meeting an A already at the threshold rebuilds too
        return (self.n_changes + n_del) / max(self.n_old - 1, 1) >= thr

    def insert(self, values, rows) -> bool:
        """Insert ``rows`` with ``values``; returns True if it took a static build.

        Dynamic path: the entries are appended to their level-0 buckets (a full bucket flushes
        the buckets into a sorted run first); runs merge, and fold into the static part, by
        the rules of the module notes.
        """
        v = check_array(values, "values", ndim=1, finite=True)
        r = _check_rows(rows, v.shape[0])
        if v.shape[0] == 0:
            return False
        return self._insert(v, r)

    def _insert(self, v: np.ndarray, r: np.ndarray) -> bool:
        # v float64 contiguous (or keys of the key dtype), r int32, both checked by the caller
        if self.needs_rebuild(0, v.shape[0]):
            cv, cr = self._collect()
            keys = _to_key(v, self.key_dtype)
            self._build(np.concatenate([cv, keys]), np.concatenate([cr, r]), presorted=False)
            return True
        return self._insert_dynamic(v, r)

    def _insert_dynamic(self, v: np.ndarray, r: np.ndarray) -> bool:
        """Insert into the dynamic part (no rule checked); True if the runs were folded."""
        f32 = self.key_dtype != np.float64
        keys = np.ascontiguousarray(v, dtype=np.float64)  # rounded to the keys in the kernel
        if self.bcnt.shape[0] == 0:
            nb = self._l0_buckets
            self._bslots = np.empty(nb * _L0_CAP, dtype=_SLOT[np.dtype(self.key_dtype).name])
            self.bkeys = self._bslots["k"]
            self.brows = self._bslots["r"]
            self.bcnt = np.zeros(nb, dtype=np.int32)
        n = keys.shape[0]
        i = 0
        while True:
            j = int(
                K.l0_insert(self.bkeys, self.brows, self.bcnt, self.bq0, self.bs0, keys, r, i, f32)
            )
            self.n_l0 += j - i
            if j == n:
                break
            self._flush_l0()
            i = j
        self.nd += n
        self.n_dynamic_inserts += n
        if int(self.doff[-1]) >= self.n_old - self.n_dead:
            # the runs hold as many entries as the static part: fold everything into a new
            # static build (at most once per doubling, so O(1) per insert amortised)
            self.rebuild()
            return True
        return False

    def delete(self, values, rows) -> None:
        """Remove ``rows``, whose indexed values are ``values``; unknown pairs raise."""
        v = check_array(values, "values", ndim=1, finite=True)
        r = _check_rows(rows, v.shape[0])
        self._delete(v, r)

    def move(self, old_values, new_values, rows) -> bool:
        """Change the value of ``rows`` from ``old_values`` to ``new_values`` (delete + insert)."""
        self.delete(old_values, rows)
        return self.insert(new_values, rows)

    def _delete(self, v: np.ndarray, r: np.ndarray) -> None:
        if self.key_dtype == np.float64:
            vlo = vhi = v
        else:  # key_lo and key_hi in one compiled call
            vlo, vhi = K.f32_key_bounds(v, v)
        ns, ndyn, missing = K.kv_delete(
            self.ys, self.rows, self.k, self.m, self.q, *self.dyn_args(), v, vlo, vhi, r
        )
        self.n_dead += int(ns)
        self.n_changes += int(ns)
        self.nd -= int(ndyn)
        self.n_ddead += int(ndyn)
        if missing:
            raise InputError(f"rows: {int(missing)} (value, row) pairs are not in the index")

    def remap(self, mapping: np.ndarray) -> None:
        """Renumber the rows: ``row -> mapping[row]`` (every held row must map to >= 0)."""
        for arr, n in ((self.rows, self.rows.shape[0]), (self.drows, int(self.doff[-1]))):
            a = arr[:n]
            live = a >= 0
            a[live] = mapping[a[live]]
        if self.n_l0:
            used = (np.arange(self.brows.shape[0]) % _L0_CAP) < np.repeat(self.bcnt, _L0_CAP)
            live = used & (self.brows >= 0)
            self.brows[live] = mapping[self.brows[live]]

    def live(self) -> tuple[np.ndarray, np.ndarray]:
        """Every live ``(key, row)`` pair, sorted by key."""
        return self._collect()
