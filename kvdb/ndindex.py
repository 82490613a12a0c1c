"""The N-dimensional k-vector over the spatial metrics (Arnas, Leake & Mortari 2020).

Each indexed dimension ``d`` gets a linear cell map ``c_d = floor((x_d - lo_d) / w_d)``
(clipped to ``[0, nc_d - 1]``), the multi-dimensional analogue of the k-vector line of
eqs. 4.11-4.13. The cell number is the row-major combination of the ``c_d`` (last dimension
fastest); points are stored contiguously by cell (a counting sort), ``cell_start[c]`` being the
k-vector of the cell sequence: the number of points in cells before ``c``. A box query visits
the cells overlapping the box; along the last dimension those cells are one contiguous slot
range, so a query reads ``prod(cells of the leading dimensions)`` contiguous runs. Every
candidate is then checked exactly on the box, so results are exact; clipping at the grid edge
keeps points outside the build extremes findable.

The number of cells is about ``n / load`` (``load`` points per cell), split between the
dimensions in proportion to their extents so that cells are near cubes.

Dynamic part (section IV.F, generalised): a build leaves ``_SLACK`` free slots after the
points of every cell, so a point inserted later takes a free slot of its cell (O(1), and the
cell's slots stay contiguous, so a search reads the same memory runs as before); a deleted
point frees its slot. Only a point whose cell has no free slot is chained into an overflow pool
of the cell. The allowance of eq. 4.14 counts those chained points (the entries the static
layout does not place) over ``n_old - 1``; reaching the threshold, or a point outside the
grid's box, reverts to a static build. With uniform inserts three free slots per cell take a
doubling of the points with about 2 % of them chained.

References
----------
D. Arnas, C. Leake and D. Mortari, "The n-dimensional k-vector and its application to
orthogonal range searching", Applied Mathematics and Computation 372, 2020.
"""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array
from cans.kvdb import _kernels as K

__all__ = ["NDIndex"]

#: Free slots left after the points of each cell by a static build.
_SLACK = 3


class NDIndex:
    """An N-D k-vector over ``D`` columns, with dynamic insert and delete.

    Parameters
    ----------
    coords : array_like, shape (n, D)
        Finite coordinates of the points.
    rows : array_like of int, shape (n,), optional
        Row number stored with each point (default ``0..n-1``).
    load : float, optional
        Target points per cell (> 0).
    allowance_threshold : float, optional
        Rebuild once the changes since the last build reach this fraction of it (eq. 4.14).
    source : callable, optional
        ``source(rows) -> coords`` (float64 (k, D)): the exact coordinates of live rows. With
        it the slot copies are float32 (half the memory; a prefilter whose candidates the
        caller checks exactly) and rebuilds read the exact coordinates from it.
    """

    def __init__(
        self,
        coords,
        rows=None,
        *,
        load: float = 1.0,
        allowance_threshold: float = 0.1,
        source=None,
        _trusted: bool = False,
    ):
        if _trusted:  # the Store's own finite table and row numbers
            c = np.ascontiguousarray(coords, dtype=np.float64)
            r = rows
        else:
            c = check_array(coords, "coords", ndim=2, finite=True)
            if c.shape[1] < 1:
                raise InputError(f"coords: expected at least one column, got shape {c.shape}")
            if rows is None:
                r = np.arange(c.shape[0], dtype=np.int32)
            else:
                r = np.asarray(rows)
                if r.shape != (c.shape[0],) or r.dtype.kind not in "iu":
                    raise InputError(
                        f"rows: expected integer shape ({c.shape[0]},), got {r.dtype} {r.shape}"
                    )
                r = r.astype(np.int32)
            if not (np.isfinite(load) and load > 0):
                raise InputError(f"load: expected a finite number > 0, got {load!r}")
        self.dim = c.shape[1]
        self._dims = np.arange(self.dim, dtype=np.int64)
        self.source = source
        self.coord_dtype = np.float64 if source is None else np.float32
        self._slot_dtype = np.dtype(
            [("r", np.int32), ("c", self.coord_dtype, (self.dim,))], align=True
        )
        self.load = float(load)
        self.allowance_threshold = float(allowance_threshold)
        self.n_static_builds = 0
        self.n_dynamic_inserts = 0
        self._build(c, r)

    def _build(self, c: np.ndarray, r: np.ndarray) -> None:
        n, dim = c.shape
        if n:
            glo = np.array([c[:, d].min() for d in range(dim)])
            ghi = np.array([c[:, d].max() for d in range(dim)])
        else:
            glo = np.zeros(dim)
            ghi = np.zeros(dim)
        with np.errstate(over="ignore", invalid="ignore"):
            ext = ghi - glo
        target = max(1.0, n / self.load)
        # a dimension whose extent overflows float64 gets a single cell
        pos = (ext > 0) & np.isfinite(ext)
        nc = np.ones(dim, dtype=np.int64)
        if pos.any():
            # cells per dimension proportional to the extents, product ~ target (log space:
            # no overflow or underflow for extreme extents)
            logext = np.log(ext[pos])
            log_s = (np.log(target) - logext.sum()) / pos.sum()
            with np.errstate(over="ignore"):
                raw = np.exp(logext + log_s)
            nc[pos] = np.clip(np.floor(raw), 1, target).astype(np.int64)
            # cap the total (very flat extents round many dimensions up to one cell)
            while np.prod(nc.astype(float)) > 4 * target + 16:
                nc[np.argmax(nc)] //= 2
        with np.errstate(over="ignore", divide="ignore"):
            ginv = np.where(pos, nc / np.where(pos, ext, 1.0), 0.0)
        self.glo = glo.astype(np.float64)
        self.ghi = ghi.astype(np.float64)
        self.ginv = np.ascontiguousarray(ginv, dtype=np.float64)
        self.nc = nc
        self.n_cells = int(np.prod(nc))
        cell = K.nd_cells(c, self.glo, self.ginv, self.nc)
        self.start = K.nd_starts(cell, self.n_cells, _SLACK)
        # a slot holds its row and coordinates side by side (one cache line for both where
        # two arrays took two: an insert or a search reads fewer lines); the kernels take the
        # fields as strided views
        self._slots = np.empty(int(self.start[-1]), dtype=self._slot_dtype)
        self.srows = self._slots["r"]
        self.svals = self._slots["c"]
        K.nd_fill(c, r, cell, self.start, self.srows, self.svals)
        self.n_old = n
        self.n_changes = 0
        self.n_live = n  # live points, slots and chains
        self.ohead = np.full(1, -1, dtype=np.int32)
        self.orow = np.empty(0, dtype=np.int32)
        self.onext = np.empty(0, dtype=np.int32)
        self.ovals = np.empty((0, dim), dtype=self.coord_dtype)
        self.n_ovf = 0
        self.n_static_builds += 1

    # ---------------------------------------------------------------- properties
    def __len__(self) -> int:
        return self.n_live

    @property
    def allowance(self) -> float:
        """Points chained into the overflow pool since the last static build over
        ``n_old - 1`` (eq. 4.14; points in free slots of their cell do not count)."""
        return self.n_changes / max(self.n_old - 1, 1)

    @property
    def nbytes(self) -> int:
        """Bytes held by the index arrays."""
        return sum(
            a.nbytes
            for a in (
                self.start,
                self._slots,
                self.ohead,
                self.orow,
                self.onext,
                self.ovals,
            )
        )

    def live(self) -> tuple[np.ndarray, np.ndarray]:
        """Every live ``(coords (k, D) float64, rows (k,))`` (exact coordinates)."""
        ms = self.srows >= 0
        mo = self.orow[: self.n_ovf] >= 0
        rows = np.concatenate([self.srows[ms], self.orow[: self.n_ovf][mo]])
        if self.source is not None:
            # rows ascending (O(n) when they are distinct, as in the Store): the source then
            # reads the table in order rather than gathering rows in random slot order
            if rows.shape[0]:
                mark = np.zeros(int(rows.max()) + 1, dtype=np.bool_)
                mark[rows] = True
                asc = np.flatnonzero(mark).astype(rows.dtype)
                rows = asc if asc.shape[0] == rows.shape[0] else np.sort(rows)
            c = np.asarray(self.source(rows), dtype=np.float64).reshape(rows.shape[0], self.dim)
        else:
            c = np.concatenate([self.svals[ms], self.ovals[: self.n_ovf][mo]])
        return np.ascontiguousarray(c), rows

    def remap(self, mapping: np.ndarray) -> None:
        """Renumber the rows: ``row -> mapping[row]`` (every held row must map to >= 0)."""
        live = self.srows >= 0
        self.srows[live] = mapping[self.srows[live]]
        o = self.orow[: self.n_ovf]
        lo = o >= 0
        o[lo] = mapping[o[lo]]

    def rebuild(self) -> None:
        """Static build of every live point (folds the overflow pool in)."""
        c, r = self.live()
        self._build(np.ascontiguousarray(c), r)

    # ---------------------------------------------------------------- search
    def search_many(self, values: np.ndarray, dims: np.ndarray, lo, hi, qsel, cols=None):
        """Kernel call: see :func:`cans.kvdb._kernels.nd_search_many` (no validation).

        ``cols``: the int64 columns of ``values`` bounded in some query (default every column).
        """
        if cols is None:
            cols = np.arange(values.shape[1], dtype=np.int64)
        return K.nd_search_many(
            self.start,
            self.srows,
            self.svals,
            dims,
            self.glo,
            self.ginv,
            self.nc,
            self.ohead,
            self.orow,
            self.onext,
            self.ovals,
            self.n_ovf,
            values,
            lo,
            hi,
            self.coord_dtype == np.float32,
            qsel,
            cols,
        )

    def estimate(self, dims: np.ndarray, lo, hi, qsel) -> np.ndarray:
        """Expected work per query (cells visited times rows per cell)."""
        load = self.n_live / max(self.n_cells, 1)
        return K.nd_estimate(dims, self.glo, self.ginv, self.nc, load, lo, hi, qsel)

    def estimate_one(self, dims: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
        """:meth:`estimate` of one box ``lo, hi`` (m,) (no validation)."""
        load = self.n_live / max(self.n_cells, 1)
        return K.nd_estimate_one(dims, self.glo, self.ginv, self.nc, load, lo, hi)

    # ---------------------------------------------------------------- dynamic operations
    def needs_rebuild(self, coords: np.ndarray, n_changes: int = 0) -> bool:
        """Whether inserting ``coords`` takes a static build (section IV.F): an index of
        fewer than two points at its build, a threshold of 0, a point outside the grid's box,
        or the allowance already at the threshold. (``n_changes`` is accepted for the callers
        of the 1-D rule; the chained points are counted as they are chained.)"""
        if coords.shape[0] == 0:
            return False
        thr = self.allowance_threshold
        if self.n_old < 2 or thr == 0 or self.allowance >= thr:
            return True
        return bool((coords < self.glo).any() or (coords > self.ghi).any())

    def insert(self, coords: np.ndarray, rows: np.ndarray, dims: np.ndarray | None = None) -> bool:
        """Insert points; True if it took a static build.

        ``coords``: validated float64, (b, D) or, with ``dims`` (int64 (D,)), (b, m) whose
        columns ``dims`` are the point coordinates (the Store's rows, read without a copy);
        ``rows``: int32 (b,).
        """
        b = rows.shape[0]
        if b == 0:
            return False
        if dims is None:
            dims = self._dims
        thr = self.allowance_threshold
        if not (self.n_old < 2 or thr == 0 or self.allowance >= thr):
            if self.ohead.shape[0] != self.n_cells:
                self.ohead = np.full(self.n_cells, -1, dtype=np.int32)
            if self.n_ovf + b > self.orow.shape[0]:
                self._grow_pool(self.n_ovf + b)
            n0 = self.n_ovf
            # the box check comes first in the kernel: -1 means nothing was inserted
            n1 = int(
                K.nd_insert(
                    self.start, self.srows, self.svals, self.ohead, self.orow, self.onext,
                    self.ovals, n0, self.glo, self.ghi, self.ginv, self.nc, coords, dims, rows,
                )
            )  # fmt: skip
            if n1 >= 0:
                self.n_ovf = n1
                self.n_changes += n1 - n0
                self.n_live += b
                self.n_dynamic_inserts += b
                return False
        # a static build (section IV.F): see needs_rebuild
        c, r = self.live()
        new = coords if coords.shape[1] == self.dim and dims is self._dims else coords[:, dims]
        self._build(np.ascontiguousarray(np.concatenate([c, new])), np.concatenate([r, rows]))
        return True

    def _grow_pool(self, need: int) -> None:
        cap = max(need, 2 * self.orow.shape[0], 64)
        for name in ("orow", "onext"):
            arr = np.empty(cap, dtype=np.int32)
            arr[: self.n_ovf] = getattr(self, name)[: self.n_ovf]
            setattr(self, name, arr)
        ov = np.empty((cap, self.dim), dtype=self.coord_dtype)
        ov[: self.n_ovf] = self.ovals[: self.n_ovf]
        self.ovals = ov

    def delete(self, coords: np.ndarray, rows: np.ndarray) -> None:
        """Delete points whose indexed coordinates are ``coords``; unknown pairs raise."""
        if rows.shape[0] == 0:
            return
        cell = K.nd_cells(coords, self.glo, self.ginv, self.nc)
        ns, no, missing = K.nd_delete(
            self.start, self.srows, self.ohead, self.orow, self.onext, self.n_ovf, cell, rows
        )
        self.n_live -= int(ns + no)
        if missing:
            raise InputError(f"rows: {int(missing)} points are not in the N-D index")

    def move(self, old: np.ndarray, new: np.ndarray, rows: np.ndarray) -> bool:
        """Move points from ``old`` to ``new`` coordinates (delete + insert)."""
        self.delete(old, rows)
        return self.insert(new, rows)
