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

Dynamic part (section IV.F): rows inserted after the last static build go into a small sorted
side list (searched by binary search) instead of shifting the whole static list; rows removed
from the static part become tombstones (row ``-1``). The allowance of eq. 4.14,
``A = n_B / (n_old - 1)`` with ``n_B`` the inserts and deletes since the last static build and
``n_old`` the rows of that build (the magnitude of ``1 - m_old / m_new``), and the extremes
``[y_min, y_max]`` of the static build decide when the metric reverts to a static sort and
build: :meth:`KVector.insert` rebuilds when ``A`` would reach the threshold or a value falls
outside ``[y_min, y_max]``.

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
        self.dys = np.empty(16, dtype=np.float64)
        self.drows = np.empty(16, dtype=np.int32)
        self.nd = 0
        self.n_static_builds += 1

    def rebuild(self) -> None:
        """Static sort and build of every live entry (folds the dynamic part in)."""
        v, r = K.kv_collect(self.ys, self.rows, self.dys, self.drows, self.nd)
        self._build(v, r, presorted=True)

    # ---------------------------------------------------------------- properties
    def __len__(self) -> int:
        return self.n_old - self.n_dead + self.nd

    @property
    def allowance(self) -> float:
        """A of eq. 4.14: changes since the last static build over ``n_old - 1``."""
        return self.n_changes / max(self.n_old - 1, 1)

    @property
    def nbytes(self) -> int:
        """Bytes held by the index arrays."""
        return (
            self.ys.nbytes + self.rows.nbytes + self.k.nbytes + self.dys.nbytes + self.drows.nbytes
        )

    # ---------------------------------------------------------------- search
    def search(self, a: float, b: float) -> np.ndarray:
        """Rows whose value ``y`` satisfies ``a <= y <= b``: static part, then dynamic part.

        NaN bounds mean unbounded on that side; ``a > b`` raises :class:`InputError`.
        """
        a = -np.inf if a is None or np.isnan(a) else float(a)
        b = np.inf if b is None or np.isnan(b) else float(b)
        if a > b:
            raise InputError(f"search range: expected a <= b, got a={a!r} > b={b!r}")
        exact = self.key_dtype == np.float64
        if not exact and self.source is None:
            raise InputError("search: float32 keys need a source of exact values")
        ka = float(key_lo(a, self.key_dtype))
        kb = float(key_hi(b, self.key_dtype))
        s = K.kv_lower(self.ys, self.k, self.m, self.q, ka)
        e = K.kv_upper(self.ys, self.k, self.m, self.q, kb)
        main = self.rows[s:e]
        if self.n_dead:
            main = main[main >= 0]
        if not exact and main.size:
            v = np.asarray(self.source(main), dtype=np.float64)
            main = main[(v >= a) & (v <= b)]
        if self.nd:
            ds = K.bs_lower(self.dys, self.nd, a)
            de = K.bs_upper(self.dys, self.nd, b)
            if de > ds:
                return np.concatenate([main, self.drows[ds:de]])
        return main.copy()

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
    def needs_rebuild(self, values: np.ndarray, extra_changes: int) -> bool:
        """Whether adding ``values`` (and ``extra_changes``) breaks the rules of section IV.F."""
        if values.size == 0:
            return self._breaks(extra_changes, 0.0, 0.0, False)
        return self._breaks(extra_changes, float(values.min()), float(values.max()), True)

    def _breaks(self, extra: int, vmin: float, vmax: float, check_range: bool) -> bool:
        a_new = (self.n_changes + extra) / max(self.n_old - 1, 1)
        if self.n_old < 2 or a_new >= self.allowance_threshold:
            return True
        if not check_range:
            return False
        if self.key_dtype != np.float64:
            # compare in key space: rounding is monotone, so a value inside the range of the
            # build never looks outside it
            vmin, vmax = (float(x) for x in _to_key(np.array([vmin, vmax]), self.key_dtype))
        return vmin < self.y_min or vmax > self.y_max

    def insert(self, values, rows) -> bool:
        """Insert ``rows`` with ``values``; returns True if it took a static rebuild.

        Dynamic path (section IV.F): each value's place in the sorted side list is found by
        binary search and the entry shifted in; the allowance then grows by ``len(values)``.
        """
        v = check_array(values, "values", ndim=1, finite=True)
        r = _check_rows(rows, v.shape[0])
        if v.shape[0] == 0:
            return False
        return self._insert(v, r, float(v.min()), float(v.max()))

    def _insert(self, v: np.ndarray, r: np.ndarray, vmin: float, vmax: float) -> bool:
        # v float64 contiguous, r int32, both checked by the caller
        if self._breaks(v.shape[0], vmin, vmax, True):
            cv, cr = K.kv_collect(self.ys, self.rows, self.dys, self.drows, self.nd)
            self._build(np.concatenate([cv, v]), np.concatenate([cr, r]), presorted=False)
            return True
        self._insert_dynamic(v, r)
        return False

    def _insert_dynamic(self, v: np.ndarray, r: np.ndarray) -> None:
        need = self.nd + v.shape[0]
        if need > self.dys.shape[0]:
            cap = max(need, 2 * self.dys.shape[0])
            dys = np.empty(cap, dtype=np.float64)
            drows = np.empty(cap, dtype=np.int32)
            dys[: self.nd] = self.dys[: self.nd]
            drows[: self.nd] = self.drows[: self.nd]
            self.dys, self.drows = dys, drows
        o = np.argsort(v)
        self.nd = int(K.sorted_merge_insert(self.dys, self.drows, self.nd, v[o], r[o]))
        self.n_changes += v.shape[0]
        self.n_dynamic_inserts += v.shape[0]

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
        nd, ns, ndyn, missing = K.kv_delete(
            self.ys,
            self.rows,
            self.k,
            self.m,
            self.q,
            self.dys,
            self.drows,
            self.nd,
            v,
            vlo,
            vhi,
            r,
        )
        self.nd = int(nd)
        self.n_dead += int(ns)
        self.n_changes += int(ns + ndyn)
        if missing:
            raise InputError(f"rows: {int(missing)} (value, row) pairs are not in the index")

    def remap(self, mapping: np.ndarray) -> None:
        """Renumber the rows: ``row -> mapping[row]`` (every held row must map to >= 0)."""
        live = self.rows >= 0
        self.rows[live] = mapping[self.rows[live]]
        self.drows[: self.nd] = mapping[self.drows[: self.nd]]

    def live(self) -> tuple[np.ndarray, np.ndarray]:
        """Every live ``(value, row)`` pair, sorted by value."""
        return K.kv_collect(self.ys, self.rows, self.dys, self.drows, self.nd)
