"""Compiled kernels of the k-vector store (private: no validation here).

Every function assumes its inputs were checked by the public layer (:mod:`cans.kvdb.kvector`,
:mod:`cans.kvdb.ndindex`, :mod:`cans.kvdb.store`): finite float64 values, int32 row numbers,
int64 counts, matching lengths. Notation follows Mortari & Neta (2000) and the thesis, chapter IV:
``ys`` is the sorted value list, ``k`` the k-vector, ``m`` and ``q`` the line
``z(i) = m i + q`` (1-based ``i``) of equations 4.11-4.13.

The small helpers called once per candidate (or per query) inside a kernel's loop are
``inline="always"``: a call between compiled functions costs about 100 ns here (the arrays'
reference counts), several times the work of checking a candidate.
"""

from __future__ import annotations

import importlib

import numpy as np

# numba's cache of an installed cans goes outside site-packages (issue 15, item 8): set up
# before numba is imported, as that module's docstring explains
importlib.import_module("cans.config.numba_cache")

from numba import njit  # noqa: E402

# --------------------------------------------------------------------------------------------
# sorting (the "sort" operation) and the k-vector ("build")


@njit(cache=True, nogil=True)
def bucket_sort_pairs(y, r):
    """Sort ``y`` (float64 or float32, finite) carrying ``r`` along, by a k-vector bucket pass.

    The values are spread into ``n`` buckets by the same linear map as the k-vector (a
    counting sort that moves values and rows together), then each bucket is sorted on its own
    (insertion sort when small, ``np.argsort`` otherwise): O(n) expected for smooth
    distributions, O(n log n) at worst. Returns ``(ys, rows)``; ties keep their input order.
    """
    n = y.shape[0]
    ys = np.empty(n, dtype=y.dtype)
    rs = np.empty(n, dtype=r.dtype)
    if n == 0:
        return ys, rs
    lo = np.float64(y[0])
    hi = np.float64(y[0])
    for i in range(n):
        v = np.float64(y[i])
        if v < lo:
            lo = v
        if v > hi:
            hi = v
    if not hi > lo:
        ys[:] = y
        rs[:] = r
        return ys, rs
    nb = n
    scale = (nb - 1) / (hi - lo)  # float64: no overflow for float32 input
    count = np.zeros(nb + 1, dtype=np.int32)
    bucket = np.empty(n, dtype=np.int32)
    for i in range(n):
        t = (np.float64(y[i]) - lo) * scale
        if not t >= 0.0:
            b = 0
        elif t >= nb - 1:
            b = nb - 1
        else:
            b = int(t)
        bucket[i] = b
        count[b + 1] += 1
    for b in range(nb):
        count[b + 1] += count[b]
    fill = count[:nb].copy()
    for i in range(n):
        b = bucket[i]
        w = fill[b]
        ys[w] = y[i]
        rs[w] = r[i]
        fill[b] = w + 1
    for b in range(nb):
        s = count[b]
        e = count[b + 1]
        size = e - s
        if size < 2:
            continue
        if size <= 32:
            for i in range(s + 1, e):
                cv = ys[i]
                cr = rs[i]
                j = i - 1
                while j >= s and ys[j] > cv:
                    ys[j + 1] = ys[j]
                    rs[j + 1] = rs[j]
                    j -= 1
                ys[j + 1] = cv
                rs[j + 1] = cr
        else:
            o = np.argsort(ys[s:e], kind="mergesort")
            sv = ys[s:e].copy()
            sr = rs[s:e].copy()
            for i in range(size):
                ys[s + i] = sv[o[i]]
                rs[s + i] = sr[o[i]]
    return ys, rs


@njit(cache=True, nogil=True)
def kvector_build(ys, m, q):
    """k-vector of a sorted list: ``k[i-1] = #{ys <= m i + q}`` for ``i = 1..n`` (int32)."""
    n = ys.shape[0]
    k = np.empty(n, dtype=np.int32)
    p = 0
    for i in range(1, n + 1):
        z = m * i + q
        while p < n and ys[p] <= z:
            p += 1
        k[i - 1] = p
    if n > 0:
        k[n - 1] = n
    return k


# --------------------------------------------------------------------------------------------
# range search on one k-vector (eqs. 4.1-4.4) with the exact check of the boundary entries


@njit(cache=True, inline="always")
def kv_lower(ys, k, m, q, a):
    """First index ``i`` of the sorted list with ``ys[i] >= a`` (``n`` when none)."""
    n = ys.shape[0]
    if n == 0 or not a > ys[0]:
        return 0
    if a > ys[n - 1]:
        return n
    t = (a - q) / m
    # eq. 4.3: j_a = floor((a - q) / m); the bracket [k(j_a - 1), k(j_a + 1)] holds the answer
    # in exact arithmetic, and the boundary checks below widen it if rounding moved it.
    if not t >= 1.0:  # also NaN (a value range too wide for float64)
        j = 1
    elif t > n:
        j = n
    else:
        j = int(np.floor(t))
    jl = j - 1 if j > 1 else 1
    jh = j + 1 if j < n else n
    lo = k[jl - 1]
    hi = k[jh - 1]
    if lo > 0 and ys[lo - 1] >= a:
        lo = 0
    if hi < n and ys[hi] < a:
        hi = n
    return _bs_lower_in(ys, lo, hi, a)


@njit(cache=True, inline="always")
def kv_upper(ys, k, m, q, b):
    """First index ``i`` of the sorted list with ``ys[i] > b`` (``n`` when none)."""
    n = ys.shape[0]
    if n == 0 or b < ys[0]:
        return 0
    if not b < ys[n - 1]:
        return n
    t = (b - q) / m
    # eq. 4.4: j_b = ceil((b - q) / m), bracket [k(j_b - 1), k(j_b + 1)], then the exact check.
    if not t >= 1.0:  # also NaN
        j = 1
    elif t > n:
        j = n
    else:
        j = int(np.ceil(t))
    jl = j - 1 if j > 1 else 1
    jh = j + 1 if j < n else n
    lo = k[jl - 1]
    hi = k[jh - 1]
    if lo > 0 and ys[lo - 1] > b:
        lo = 0
    if hi < n and not ys[hi] > b:
        hi = n
    return _bs_upper_in(ys, lo, hi, b)


@njit(cache=True, inline="always")
def bs_lower(arr, n, a):
    """First index ``i < n`` of sorted ``arr[:n]`` with ``arr[i] >= a`` (binary search)."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) >> 1
        if arr[mid] < a:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, inline="always")
def bs_upper(arr, n, b):
    """First index ``i < n`` of sorted ``arr[:n]`` with ``arr[i] > b``."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) >> 1
        if arr[mid] > b:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, inline="always")
def _grow(out, need):
    cap = out.shape[0]
    if need <= cap:
        return out
    new_cap = max(need, 2 * cap + 16)
    new = np.empty(new_cap, dtype=out.dtype)
    new[:cap] = out
    return new


@njit(cache=True, inline="always")
def _row_in_box(values, r, lo, hi, cols, skip):
    # only the columns ``cols`` (the bounded ones): every other column is open (-inf, +inf)
    # in the query, which a finite table value always satisfies
    for t in range(cols.shape[0]):
        j = cols[t]
        if j == skip:
            continue
        v = values[r, j]
        if v < lo[j] or v > hi[j]:
            return False
    return True


@njit(cache=True, inline="always")
def _bs_lower_in(arr, lo, hi, a):
    # first index in [lo, hi) of sorted arr[lo:hi] with arr[i] >= a
    while lo < hi:
        mid = (lo + hi) >> 1
        if arr[mid] < a:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, inline="always")
def _bs_upper_in(arr, lo, hi, b):
    # first index in [lo, hi) of sorted arr[lo:hi] with arr[i] > b
    while lo < hi:
        mid = (lo + hi) >> 1
        if arr[mid] > b:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, inline="always")
def _bucket(v, q0, s0, nb):
    """Bucket of the level-0 buffer holding key ``v``: ``clip(floor((v - q0) s0), 0, nb - 1)``
    (monotone in ``v``, so the buckets of a key range are one contiguous range)."""
    t = (np.float64(v) - q0) * s0
    if not t >= 0.0:
        return 0
    if t >= nb:
        return nb - 1
    b = int(t)
    return b if b < nb else nb - 1


@njit(cache=True)
def kv_search_many(
    ys, rows, k, m, q, dys, drows, doff, bkeys, brows, bcnt, bq0, bs0,
    col, f32, values, lo, hi, qsel, cols,
):  # fmt: skip
    """Conjunctive box queries answered from the 1-D k-vector of column ``col``.

    For each query ``qi = qsel[t]`` the candidates come from the three parts of the index
    (see :mod:`cans.kvdb.kvector`): the static k-vector (``ys rows k m q``, eqs. 4.1-4.4 with
    the exact boundary check, tombstones ``rows == -1`` skipped), each sorted run of the
    dynamic part (``dys drows``, run ``i`` at ``[doff[i], doff[i + 1])``, binary search) and
    the level-0 buckets (``bkeys brows``, ``bcnt[b]`` slots used in bucket ``b``, bucket map
    ``q0 s0``, every slot of the buckets overlapping the range checked). Each candidate is
    then checked on the columns ``cols`` of ``values`` (int64: every column bounded in some
    query of the batch; the others must be ``(-inf, +inf)`` in every query). With ``f32`` the
    keys are rounded float32 values: the key range is then ``[a', b']`` of
    :func:`f32_key_bounds`, a superset, and every candidate is checked on ``col`` too;
    otherwise the keys are the exact values and ``col`` is not checked again. Returns the flat
    row list (each query's rows ascending) and the per-query counts.
    """
    nq = qsel.shape[0]
    counts = np.zeros(nq, dtype=np.int64)
    out = np.empty(max(16, 4 * nq), dtype=np.int32)
    n_out = 0
    skip = -1 if f32 else col
    n_runs = doff.shape[0] - 1
    nb = bcnt.shape[0]
    cap = bkeys.shape[0] // nb if nb > 0 else 0
    for t in range(nq):
        qi = qsel[t]
        a = lo[qi, col]
        b = hi[qi, col]
        qlo = lo[qi]
        qhi = hi[qi]
        start = n_out
        if f32:
            a = _f32_below(a)
            b = _f32_above(b)
        s = kv_lower(ys, k, m, q, a)
        e = kv_upper(ys, k, m, q, b)
        if e > s:
            out = _grow(out, n_out + (e - s))
            for i in range(s, e):
                r = rows[i]
                if r >= 0 and _row_in_box(values, r, qlo, qhi, cols, skip):
                    out[n_out] = r
                    n_out += 1
        for u in range(n_runs):
            s = _bs_lower_in(dys, doff[u], doff[u + 1], a)
            e = _bs_upper_in(dys, s, doff[u + 1], b)
            if e > s:
                out = _grow(out, n_out + (e - s))
                for i in range(s, e):
                    r = drows[i]
                    if r >= 0 and _row_in_box(values, r, qlo, qhi, cols, skip):
                        out[n_out] = r
                        n_out += 1
        if nb > 0:
            b0 = _bucket(a, bq0, bs0, nb)
            b1 = _bucket(b, bq0, bs0, nb)
            for bk in range(b0, b1 + 1):
                base = bk * cap
                c = bcnt[bk]
                if c == 0:
                    continue
                out = _grow(out, n_out + c)
                for i in range(base, base + c):
                    r = brows[i]
                    if r < 0:
                        continue
                    y = bkeys[i]
                    if y >= a and y <= b and _row_in_box(values, r, qlo, qhi, cols, skip):
                        out[n_out] = r
                        n_out += 1
        if n_out - start > 1:
            out[start:n_out].sort()
        counts[t] = n_out - start
    return out[:n_out], counts


@njit(cache=True)
def kv_candidates(ys, rows, k, m, q, dys, drows, doff, bkeys, brows, bcnt, bq0, bs0, a, b):
    """Rows of every part of a 1-D index whose key lies in ``[a, b]`` (key bounds; unsorted):
    the stand-alone :meth:`KVector.search`, which checks float32 keys on its source."""
    n_runs = doff.shape[0] - 1
    nb = bcnt.shape[0]
    cap = bkeys.shape[0] // nb if nb > 0 else 0
    s = kv_lower(ys, k, m, q, a)
    e = kv_upper(ys, k, m, q, b)
    out = np.empty(max(16, e - s), dtype=np.int32)
    n_out = 0
    for i in range(s, e):
        if rows[i] >= 0:
            out[n_out] = rows[i]
            n_out += 1
    for u in range(n_runs):
        s = _bs_lower_in(dys, doff[u], doff[u + 1], a)
        e = _bs_upper_in(dys, s, doff[u + 1], b)
        out = _grow(out, n_out + (e - s))
        for i in range(s, e):
            if drows[i] >= 0:
                out[n_out] = drows[i]
                n_out += 1
    if nb > 0:
        for bk in range(_bucket(a, bq0, bs0, nb), _bucket(b, bq0, bs0, nb) + 1):
            out = _grow(out, n_out + bcnt[bk])
            for i in range(bk * cap, bk * cap + bcnt[bk]):
                if brows[i] >= 0 and bkeys[i] >= a and bkeys[i] <= b:
                    out[n_out] = brows[i]
                    n_out += 1
    return out[:n_out]


@njit(cache=True, inline="always")
def kv_estimate_one(ys, k, m, q, nd, a, b):
    """:func:`kv_estimate` of one range ``[a, b]`` (a float): the static k-vector's count
    scaled by the entries of the dynamic part (``nd``)."""
    n = ys.shape[0]
    if n == 0:
        return np.float64(nd)
    ta = (a - q) / m
    tb = (b - q) / m
    if not ta >= 1.0:
        ja = 1
    elif ta > n:
        ja = n
    else:
        ja = int(np.floor(ta))
    if not tb <= n:
        jb = n
    elif tb < 1.0:
        jb = 1
    else:
        jb = int(np.ceil(tb))
    c = k[jb - 1] - k[ja - 1]
    if c < 0:
        c = 0
    return (c + 1.0) * (1.0 + nd / n)


@njit(cache=True)
def kv_estimate(ys, k, m, q, nd, lo, hi, col, qsel):
    """Approximate candidates per query from eqs. 4.1-4.4 alone (no boundary check)."""
    nq = qsel.shape[0]
    est = np.empty(nq, dtype=np.float64)
    for t in range(nq):
        qi = qsel[t]
        est[t] = kv_estimate_one(ys, k, m, q, nd, lo[qi, col], hi[qi, col])
    return est


# --------------------------------------------------------------------------------------------
# dynamic part of a 1-D k-vector: level-0 buckets and sorted runs merged geometrically


@njit(cache=True, nogil=True)
def l0_insert(bkeys, brows, bcnt, bq0, bs0, vals, rws, i0, f32):
    """Append ``(vals[i], rws[i])``, ``i >= i0``, to their level-0 buckets, in order.

    ``vals`` are float64 values; with ``f32`` (float32 ``bkeys``) they are clipped to the
    float32 range and rounded to nearest here, as :func:`cans.kvdb.kvector._to_key` does.
    Stops at the first entry whose bucket is full and returns its index (``len(vals)`` when
    all went in): the caller then flushes the buckets into a run and continues from there.
    """
    nb = bcnt.shape[0]
    cap = bkeys.shape[0] // nb
    n = vals.shape[0]
    for i in range(i0, n):
        y = vals[i]
        if f32:
            y = np.float64(np.float32(min(max(y, -_F32MAX), _F32MAX)))
        bk = _bucket(y, bq0, bs0, nb)
        c = bcnt[bk]
        if c == cap:
            return i
        w = bk * cap + c
        bkeys[w] = y
        brows[w] = rws[i]
        bcnt[bk] = c + 1
    return n


@njit(cache=True, nogil=True)
def l0_flush(bkeys, brows, bcnt, dys, drows, w):
    """Write the live level-0 entries to ``dys``/``drows`` from ``w`` on as one sorted run
    (buckets in order, each sorted on its own: they hold disjoint key ranges) and empty the
    buckets. Returns the end of the run.

    A bucket (a few dozen entries) is sorted by rank: an entry's place is the number of
    entries before it with a key <= its own plus those after it with a smaller key (stable:
    equal keys keep their insertion order). The two counting loops have no branch on the
    data, so the compiler vectorises them; the insertion sort this replaces mispredicted a
    branch per entry (1.7 times slower at 16384 buckets of ~15 entries, docs/kvdb.md).
    """
    nb = bcnt.shape[0]
    cap = bkeys.shape[0] // nb
    tk = np.empty(cap, dtype=bkeys.dtype)
    tr = np.empty(cap, dtype=np.int32)
    for bk in range(nb):
        c = bcnt[bk]
        if c == 0:
            continue
        base = bk * cap
        n = 0
        for i in range(base, base + c):
            r = brows[i]
            if r >= 0:  # tombstones are dropped
                tk[n] = bkeys[i]
                tr[n] = r
                n += 1
        for i in range(n):
            y = tk[i]
            rank = 0
            for j in range(i):
                rank += tk[j] <= y
            for j in range(i + 1, n):
                rank += tk[j] < y
            dys[w + rank] = y
            drows[w + rank] = tr[i]
        w += n
        bcnt[bk] = 0
    return w


@njit(cache=True, nogil=True)
def merge_runs(dys, drows, s1, e1, e2, tk, tr):
    """Merge the adjacent sorted runs ``[s1, e1)`` and ``[e1, e2)`` in place (the first is
    copied to ``tk``/``tr``, room for ``e1 - s1``), dropping tombstones (row -1); ties keep
    the first run's entries first. Returns the end of the merged run."""
    na = 0
    for i in range(s1, e1):
        if drows[i] >= 0:
            tk[na] = dys[i]
            tr[na] = drows[i]
            na += 1
    # compact the second run's tombstones first, so that the merge loop has no branch on
    # them (the loop below then runs on two clean sorted runs)
    e = e1
    for j in range(e1, e2):
        if drows[j] >= 0:
            dys[e] = dys[j]
            drows[e] = drows[j]
            e += 1
    i = 0
    j = e1
    w = s1
    while i < na and j < e:
        y = dys[j]
        x = tk[i]
        take = y < x
        dys[w] = y if take else x
        drows[w] = drows[j] if take else tr[i]
        j += take
        i += 1 - take
        w += 1
    while i < na:
        dys[w] = tk[i]
        drows[w] = tr[i]
        i += 1
        w += 1
    while j < e:
        dys[w] = dys[j]
        drows[w] = drows[j]
        j += 1
        w += 1
    return w


@njit(cache=True)
def kv_delete(
    ys, rows, k, m, q, dys, drows, doff, bkeys, brows, bcnt, bq0, bs0, vals, vlo, vhi, rws
):  # fmt: skip
    """Delete rows ``rws`` whose indexed values are ``vals`` from every part of a 1-D index.

    ``[vlo, vhi]`` is the key range holding each value's key (the value itself for exact
    keys, its float32 neighbours for rounded keys). Every deleted entry becomes a tombstone
    (row -1; merges and rebuilds drop them). Returns ``(deleted from the static part,
    deleted from the dynamic part, missing)``.
    """
    b = vals.shape[0]
    n_static = 0
    n_dyn = 0
    missing = 0
    n_runs = doff.shape[0] - 1
    nb = bcnt.shape[0]
    cap = bkeys.shape[0] // nb if nb > 0 else 0
    for t in range(b):
        r = rws[t]
        s = kv_lower(ys, k, m, q, vlo[t])
        e = kv_upper(ys, k, m, q, vhi[t])
        found = False
        for i in range(s, e):
            if rows[i] == r:
                rows[i] = -1
                n_static += 1
                found = True
                break
        u = 0
        while not found and u < n_runs:
            s = _bs_lower_in(dys, doff[u], doff[u + 1], vlo[t])
            e = _bs_upper_in(dys, s, doff[u + 1], vhi[t])
            for i in range(s, e):
                if drows[i] == r:
                    drows[i] = -1
                    n_dyn += 1
                    found = True
                    break
            u += 1
        if not found and nb > 0:
            b0 = _bucket(vlo[t], bq0, bs0, nb)
            b1 = _bucket(vhi[t], bq0, bs0, nb)
            for bk in range(b0, b1 + 1):
                for i in range(bk * cap, bk * cap + bcnt[bk]):
                    if brows[i] == r:
                        brows[i] = -1
                        n_dyn += 1
                        found = True
                        break
                if found:
                    break
        if not found:
            missing += 1
    return n_static, n_dyn, missing


# --------------------------------------------------------------------------------------------
# N-D k-vector (Arnas, Leake & Mortari 2020): a linear cell map per dimension, rows by cell


@njit(cache=True, nogil=True)
def nd_cells(coords, glo, ginv, nc):
    """Cell number of every point: ``c_d = clip(floor((x_d - glo_d) * ginv_d), 0, nc_d - 1)``."""
    n = coords.shape[0]
    dim = coords.shape[1]
    cell = np.empty(n, dtype=np.int64)
    for i in range(n):
        c = 0
        for d in range(dim):
            t = (coords[i, d] - glo[d]) * ginv[d]
            if not t >= 0.0:
                cd = 0
            elif t >= nc[d]:
                cd = nc[d] - 1
            else:
                cd = int(t)
                if cd >= nc[d]:
                    cd = nc[d] - 1
            c = c * nc[d] + cd
        cell[i] = c
    return cell


@njit(cache=True, nogil=True)
def nd_starts(cell, n_cells, slack):
    """``cell_start`` (n_cells + 1, int32) of a counting sort of the points by cell with
    ``slack`` free slots after each cell's points (the last entry is the number of slots)."""
    start = np.zeros(n_cells + 1, dtype=np.int32)
    for i in range(cell.shape[0]):
        start[cell[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c] + slack
    return start


_FILL_BLOCK_SLOTS = 4096  # slots per block of nd_fill's second pass: 64 KB of 16-byte slots


@njit(cache=True, nogil=True)
def nd_fill(coords, rws, cell, start, srows, svals):
    """Put the points into the slots of their cells (after :func:`nd_starts`): slot rows
    (``srows``, -1 = free) and the coordinates in slot order (``svals``, (slots, D)).
    Free slots' coordinates are never read (their row is -1), so they are not written.

    Two passes, so that no write goes to a random place in memory: the points (cell, row,
    coordinates) are first partitioned by block of consecutive cells holding about
    ``_FILL_BLOCK_SLOTS`` slots (a counting sort with one sequential write stream per block),
    then each block is scattered into its slots, which stay in cache. A direct scatter took
    two cache misses per point (the cell's fill count and its slot): about 100 ns a point at
    2 * 10^6 points. Both passes are stable, so each cell holds its points in input order.
    """
    n = coords.shape[0]
    dim = coords.shape[1]
    n_cells = start.shape[0] - 1
    # blocks of 2**shift consecutive cells
    per_cell = max(1.0, srows.shape[0] / max(n_cells, 1))
    shift = 0
    while (1 << (shift + 1)) * per_cell <= _FILL_BLOCK_SLOTS:
        shift += 1
    n_blk = ((n_cells - 1) >> shift) + 1
    bstart = np.zeros(n_blk + 1, dtype=np.int64)
    for i in range(n):
        bstart[(cell[i] >> shift) + 1] += 1
    for b in range(n_blk):
        bstart[b + 1] += bstart[b]
    pos = bstart[:n_blk].copy()
    tcell = np.empty(n, dtype=np.int64)
    trow = np.empty(n, dtype=np.int32)
    tval = np.empty((n, dim), dtype=svals.dtype)
    for i in range(n):
        c = cell[i]
        b = c >> shift
        k = pos[b]
        pos[b] = k + 1
        tcell[k] = c
        trow[k] = rws[i]
        for d in range(dim):
            tval[k, d] = coords[i, d]
    fill = start[:n_cells].copy()
    for b in range(n_blk):
        for k in range(bstart[b], bstart[b + 1]):
            c = tcell[k]
            s = fill[c]
            fill[c] = s + 1
            srows[s] = trow[k]
            for d in range(dim):
                svals[s, d] = tval[k, d]
        # then the block's free slots, while its slots are in cache
        for c in range(b << shift, min((b + 1) << shift, n_cells)):
            for s in range(fill[c], start[c + 1]):
                srows[s] = -1


@njit(cache=True, inline="always")
def _cell_range(a, b, glo, ginv, ncd):
    ta = (a - glo) * ginv
    tb = (b - glo) * ginv
    if not ta >= 0.0:
        ca = 0
    elif ta >= ncd:
        ca = ncd - 1
    else:
        ca = int(ta)
    if not tb < ncd:
        cb = ncd - 1
    elif tb < 0.0:
        cb = 0
    else:
        cb = int(tb)
    return ca, cb


@njit(cache=True, inline="always")
def _candidate_ok(keys, i, klo, khi, values, r, lo, hi, cols, ncols):
    """Slot ``i`` of an N-D index (keys ``keys[i]``, table row ``r``) inside the query: its
    keys within ``[klo, khi]``, then the columns ``cols[:ncols]`` of ``values`` within
    ``[lo, hi]``."""
    for d in range(keys.shape[1]):
        v = keys[i, d]
        if v < klo[d] or v > khi[d]:
            return False
    for t in range(ncols):
        j = cols[t]
        v = values[r, j]
        if v < lo[j] or v > hi[j]:
            return False
    return True


@njit(cache=True)
def nd_search_many(
    start,
    srows,
    svals,
    dims,
    glo,
    ginv,
    nc,
    ohead,
    orow,
    onext,
    ovals,
    n_ovf,
    values,
    lo,
    hi,
    f32,
    qsel,
    cols,
):
    """Conjunctive box queries answered from the N-D k-vector.

    For each query, the cells overlapping the box along every indexed dimension are visited
    (each run of cells along the last dimension is one contiguous slot range), the slot
    coordinates checked against the box on the indexed columns (with ``f32`` the slot
    coordinates are rounded float32 copies and the box is widened to its float32 key bounds,
    :func:`nd_key_box`, a superset), then the columns ``cols`` of ``values`` (int64: every
    column bounded in some query of the batch, the others being ``(-inf, +inf)`` in every
    query; the indexed ones only with ``f32``); overflow chains (dynamic inserts) are walked
    when there are any. Returns flat rows and per-query counts.
    """
    skip_nd = not f32
    klo, khi = nd_key_box(lo, hi, dims, f32)
    nq = qsel.shape[0]
    dim = dims.shape[0]
    counts = np.zeros(nq, dtype=np.int64)
    out = np.empty(max(16, 4 * nq), dtype=np.int32)
    n_out = 0
    ca = np.empty(dim, dtype=np.int64)
    cb = np.empty(dim, dtype=np.int64)
    cur = np.empty(dim, dtype=np.int64)
    check = np.empty(cols.shape[0], dtype=np.int64)  # the columns checked exactly
    ncheck = 0
    for t in range(cols.shape[0]):
        j = cols[t]
        indexed = False
        if skip_nd:
            for d in range(dim):
                if dims[d] == j:
                    indexed = True
        if not indexed:
            check[ncheck] = j
            ncheck += 1
    for t in range(nq):
        qi = qsel[t]
        qlo = lo[qi]
        qhi = hi[qi]
        glo_k = klo[qi]
        ghi_k = khi[qi]
        begin = n_out
        empty = False
        for d in range(dim):
            a = qlo[dims[d]]
            b = qhi[dims[d]]
            if a > b:
                empty = True
            ca[d], cb[d] = _cell_range(a, b, glo[d], ginv[d], nc[d])
            cur[d] = ca[d]
        if empty:
            counts[t] = 0
            continue
        last = dim - 1
        while True:
            base = 0
            for d in range(last):
                base = base * nc[d] + cur[d]
            c0 = base * nc[last] + ca[last]
            c1 = base * nc[last] + cb[last]
            s = start[c0]
            e = start[c1 + 1]
            if e > s:
                out = _grow(out, n_out + (e - s))
            for i in range(s, e):
                r = srows[i]
                if r < 0:
                    continue
                if _candidate_ok(svals, i, glo_k, ghi_k, values, r, qlo, qhi, check, ncheck):
                    out[n_out] = r
                    n_out += 1
            if n_ovf > 0:
                for c in range(c0, c1 + 1):
                    h = ohead[c]
                    while h >= 0:
                        r = orow[h]
                        if r >= 0 and _candidate_ok(
                            ovals, h, glo_k, ghi_k, values, r, qlo, qhi, check, ncheck
                        ):
                            out = _grow(out, n_out + 1)
                            out[n_out] = r
                            n_out += 1
                        h = onext[h]
            # odometer over the leading dimensions
            d = last - 1
            while d >= 0:
                cur[d] += 1
                if cur[d] <= cb[d]:
                    break
                cur[d] = ca[d]
                d -= 1
            if d < 0:
                break
        if n_out - begin > 1:
            out[begin:n_out].sort()
        counts[t] = n_out - begin
    return out[:n_out], counts


@njit(cache=True)
def nd_estimate(dims, glo, ginv, nc, cell_load, lo, hi, qsel):
    """Expected candidates per query of the N-D index: cells visited times rows per cell."""
    nq = qsel.shape[0]
    est = np.empty(nq, dtype=np.float64)
    for t in range(nq):
        est[t] = nd_estimate_one(dims, glo, ginv, nc, cell_load, lo[qsel[t]], hi[qsel[t]])
    return est


@njit(cache=True, inline="always")
def nd_estimate_one(dims, glo, ginv, nc, cell_load, lo, hi):
    """:func:`nd_estimate` of one box ``lo, hi`` (m,) (a float)."""
    cells = 1.0
    for d in range(dims.shape[0]):
        ca, cb = _cell_range(lo[dims[d]], hi[dims[d]], glo[d], ginv[d], nc[d])
        cells *= cb - ca + 1
    return cells * (cell_load + 1.0)


@njit(cache=True, nogil=True)
def nd_insert(
    start, srows, svals, ohead, orow, onext, ovals, n_ovf, glo, ghi, ginv, nc, values, dims, rws
):  # fmt: skip
    """Insert points ``values[i, dims]`` with rows ``rws[i]`` into the N-D index: each into a
    free slot of its cell, or chained into the overflow pool of the cell when it has none
    (the pool must have room for every point). ``values`` is (b, m) and ``dims`` the columns
    of the index, so the Store's rows go in without a copy of their coordinates.

    Returns the new pool length, or -1 with nothing changed when a point lies outside the
    grid's box ``[glo, ghi]`` (the caller then rebuilds, section IV.F).

    In passes over the batch (the box and cells, the cell starts, then the slots, then the
    coordinates): each pass's memory reads are independent of one another, so the processor
    keeps many cache misses in flight instead of one chain of dependent misses per point
    (about twice as fast at 10^6 cells).
    """
    b = rws.shape[0]
    dim = dims.shape[0]
    cell = np.empty(b, dtype=np.int64)
    for i in range(b):
        c = 0
        for d in range(dim):
            x = values[i, dims[d]]
            if not (x >= glo[d] and x <= ghi[d]):
                return -1
            t = (x - glo[d]) * ginv[d]
            if not t >= 0.0:  # as nd_cells (an overflowing extent has ginv 0: inf * 0)
                cd = 0
            elif t >= nc[d]:
                cd = nc[d] - 1
            else:
                cd = int(t)
                if cd >= nc[d]:
                    cd = nc[d] - 1
            c = c * nc[d] + cd
        cell[i] = c
    s0 = np.empty(b, dtype=np.int64)
    s1 = np.empty(b, dtype=np.int64)
    for i in range(b):
        c = cell[i]
        s0[i] = start[c]
        s1[i] = start[c + 1]
    slot = np.empty(b, dtype=np.int64)
    for i in range(b):
        w = -1
        for s in range(s0[i], s1[i]):
            if srows[s] < 0:
                w = s
                break
        if w >= 0:
            srows[w] = rws[i]  # at once: a later point of the same cell sees the slot taken
        slot[i] = w
    for i in range(b):
        w = slot[i]
        if w >= 0:
            for d in range(dim):
                svals[w, d] = values[i, dims[d]]
            continue
        c = cell[i]
        h = n_ovf
        orow[h] = rws[i]
        for d in range(dim):
            ovals[h, d] = values[i, dims[d]]
        onext[h] = ohead[c]
        ohead[c] = h
        n_ovf += 1
    return n_ovf


@njit(cache=True)
def nd_delete(start, srows, ohead, orow, onext, n_ovf, cell, rws):
    """Tombstone rows ``rws`` (in cells ``cell``) in the static slots or the overflow pool.

    Returns ``(deleted from static, deleted from overflow, missing)``.
    """
    ns = 0
    no = 0
    missing = 0
    for i in range(rws.shape[0]):
        c = cell[i]
        r = rws[i]
        found = False
        for s in range(start[c], start[c + 1]):
            if srows[s] == r:
                srows[s] = -1
                ns += 1
                found = True
                break
        if not found and n_ovf > 0:
            h = ohead[c]
            while h >= 0:
                if orow[h] == r:
                    orow[h] = -1
                    no += 1
                    found = True
                    break
                h = onext[h]
        if not found:
            missing += 1
    return ns, no, missing


# --------------------------------------------------------------------------------------------
# the rows of a search result (the range query of the query agent)


@njit(cache=True)
def gather_rows(rows, kinds, code, limit, ids, values, n_obs):
    """The table columns of the search result ``rows`` (int32, ascending), in one pass.

    Keeps the rows of kind ``code`` (-1: every kind), the first ``limit`` of them (``limit``
    >= 0). Returns ``(vals, cols, n_match, n_prism)``: the kept rows' values (float64 (k, m))
    and, in one int64 (4, k) array, their ids (``cols[0]``), counts (``cols[1]``), kind codes
    (``cols[2]``) and table rows (``cols[3]``), both new arrays; ``n_match`` the rows of that
    kind before the limit; ``n_prism`` the kept rows of kind 1 (``prism``). (Two arrays only:
    handing an array back to Python costs about a microsecond.)
    """
    n = rows.shape[0]
    sel = np.empty(n, dtype=np.int32)
    n_match = 0
    if code < 0:
        for i in range(n):
            sel[i] = rows[i]
        n_match = n
    else:
        for i in range(n):
            r = rows[i]
            if kinds[r] == code:
                sel[n_match] = r
                n_match += 1
    k = min(n_match, limit)
    m = values.shape[1]
    vals = np.empty((k, m), dtype=np.float64)
    out = np.empty((4, k), dtype=np.int64)
    n_prism = 0
    for i in range(k):
        r = sel[i]
        c = kinds[r]
        out[0, i] = ids[r]
        out[1, i] = n_obs[r]
        out[2, i] = c
        out[3, i] = r
        if c == 1:
            n_prism += 1
        for j in range(m):
            vals[i, j] = values[r, j]
    return vals, out, n_match, n_prism


@njit(cache=True)
def kv_query_rows(
    ys, rows, k, m, q, dys, drows, doff, bkeys, brows, bcnt, bq0, bs0,
    col, f32, values, lo, hi, cols, kinds, code, limit, ids, n_obs,
):  # fmt: skip
    """One box answered from a 1-D k-vector (:func:`kv_search_many`), its rows gathered
    (:func:`gather_rows`, same return), in one call."""
    flat, _ = kv_search_many(
        ys, rows, k, m, q, dys, drows, doff, bkeys, brows, bcnt, bq0, bs0,
        col, f32, values, lo, hi, np.zeros(1, np.int64), cols,
    )  # fmt: skip
    return gather_rows(flat, kinds, code, limit, ids, values, n_obs)


@njit(cache=True)
def nd_query_rows(
    start, srows, svals, dims, glo, ginv, nc, ohead, orow, onext, ovals, n_ovf,
    values, lo, hi, f32, cols, kinds, code, limit, ids, n_obs,
):  # fmt: skip
    """One box answered from the N-D k-vector (:func:`nd_search_many`), its rows gathered
    (:func:`gather_rows`, same return), in one call."""
    flat, _ = nd_search_many(
        start, srows, svals, dims, glo, ginv, nc, ohead, orow, onext, ovals, n_ovf,
        values, lo, hi, f32, np.zeros(1, np.int64), cols,
    )  # fmt: skip
    return gather_rows(flat, kinds, code, limit, ids, values, n_obs)


# --------------------------------------------------------------------------------------------
# trim: the candidate closest in weighted distance, per query


@njit(cache=True)
def trim_many(values, rows, off, obs, w):
    """Per query ``i``: the row among ``rows[off[i]:off[i+1]]`` minimising
    ``sum_j (w[i, j] (obs[i, j] - values[r, j]))^2`` over the columns where ``obs`` is not
    NaN; ties go to the first (smallest) row; -1 for a query without candidates."""
    nq = off.shape[0] - 1
    ncols = values.shape[1]
    out = np.full(nq, -1, dtype=np.int64)
    for i in range(nq):
        best = np.inf
        for t in range(off[i], off[i + 1]):
            r = rows[t]
            d2 = 0.0
            for j in range(ncols):
                o = obs[i, j]
                if o != o:
                    continue
                e = w[i, j] * (o - values[r, j])
                d2 += e * e
            if d2 < best or (d2 == best and r < out[i]):
                best = d2
                out[i] = r
    return out


# --------------------------------------------------------------------------------------------
# brute force (truth of tests, fallback for unbounded queries)


@njit(cache=True)
def scan_many(values, alive, n_rows, lo, hi, qsel):
    """Every live row inside each box, by a full scan."""
    nq = qsel.shape[0]
    counts = np.zeros(nq, dtype=np.int64)
    out = np.empty(max(16, 4 * nq), dtype=np.int32)
    n_out = 0
    ncols = values.shape[1]
    for t in range(nq):
        qi = qsel[t]
        begin = n_out
        for r in range(n_rows):
            if not alive[r]:
                continue
            ok = True
            for j in range(ncols):
                v = values[r, j]
                if v < lo[qi, j] or v > hi[qi, j]:
                    ok = False
                    break
            if ok:
                out = _grow(out, n_out + 1)
                out[n_out] = r
                n_out += 1
        counts[t] = n_out - begin
    return out[:n_out], counts


@njit(cache=True)
def scatter_segments(flat, counts, qsel, nq):
    """Reorder per-subset results into query order: returns (flat rows, offsets (nq + 1))."""
    per = np.zeros(nq, dtype=np.int64)
    for t in range(qsel.shape[0]):
        per[qsel[t]] = counts[t]
    off = np.zeros(nq + 1, dtype=np.int64)
    for i in range(nq):
        off[i + 1] = off[i] + per[i]
    out = np.empty(off[nq], dtype=np.int32)
    src = 0
    for t in range(qsel.shape[0]):
        qi = qsel[t]
        c = counts[t]
        d = off[qi]
        for i in range(c):
            out[d + i] = flat[src + i]
        src += c
    return out, off


# --------------------------------------------------------------------------------------------
# float32 key bounds of a query (the compiled twin of kvector.key_lo / key_hi)

_F32MAX = np.float64(np.finfo(np.float32).max)


@njit(cache=True, inline="always")
def _f32_below(a):
    # the float32 number at or below a (-inf stays -inf), a clipped to the float32 range
    if a == -np.inf:
        return -np.inf
    k = np.float32(min(max(a, -_F32MAX), _F32MAX))
    if np.float64(k) > a:
        k = np.nextafter(k, np.float32(-np.inf))
    return np.float64(k)


@njit(cache=True, inline="always")
def _f32_above(b):
    # the float32 number at or above b (+inf stays +inf)
    if b == np.inf:
        return np.inf
    k = np.float32(min(max(b, -_F32MAX), _F32MAX))
    if np.float64(k) < b:
        k = np.nextafter(k, np.float32(np.inf))
    return np.float64(k)


@njit(cache=True)
def f32_key_bounds(lo, hi):
    """Float32 key range ``[a', b']`` bracketing each ``[a, b]`` (1-D float64, no NaN).

    ``a'`` is the float32 number at or below ``a`` (``-inf`` stays ``-inf``), ``b'`` the one
    at or above ``b`` (``+inf`` stays ``+inf``), values outside the float32 range clipped to
    it first: the same numbers as :func:`cans.kvdb.kvector.key_lo` and ``key_hi``.
    """
    n = lo.shape[0]
    ka = np.empty(n, dtype=np.float64)
    kb = np.empty(n, dtype=np.float64)
    for i in range(n):
        ka[i] = _f32_below(lo[i])
        kb[i] = _f32_above(hi[i])
    return ka, kb


@njit(cache=True)
def nd_key_box(lo, hi, dims, f32):
    """The bounds (q, m) of the columns ``dims`` as (q, D) arrays, as float32 key bounds
    (:func:`f32_key_bounds`) when ``f32``: the prefilter box of :func:`nd_search_many`."""
    nq = lo.shape[0]
    dim = dims.shape[0]
    klo = np.empty((nq, dim), dtype=np.float64)
    khi = np.empty((nq, dim), dtype=np.float64)
    for i in range(nq):
        for d in range(dim):
            a = lo[i, dims[d]]
            b = hi[i, dims[d]]
            if f32:
                a = _f32_below(a)
                b = _f32_above(b)
            klo[i, d] = a
            khi[i, d] = b
    return klo, khi


@njit(cache=True)
def scan_cols(values, alive, n_rows, lo, hi, cols):
    """Every live row inside each box (q, m), checking only the columns ``cols``.

    The direct scan of small tables: the other columns must be unbounded in every query.
    Returns flat rows (ascending per query) and per-query counts, like :func:`scan_many`.
    """
    nq = lo.shape[0]
    nc = cols.shape[0]
    counts = np.zeros(nq, dtype=np.int64)
    out = np.empty(max(16, 4 * nq), dtype=np.int32)
    n_out = 0
    for qi in range(nq):
        begin = n_out
        for r in range(n_rows):
            if not alive[r]:
                continue
            ok = True
            for t in range(nc):
                j = cols[t]
                v = values[r, j]
                if v < lo[qi, j] or v > hi[qi, j]:
                    ok = False
                    break
            if ok:
                if n_out >= out.shape[0]:
                    out = _grow(out, n_out + 1)
                out[n_out] = r
                n_out += 1
        counts[qi] = n_out - begin
    return out[:n_out], counts


@njit(cache=True)
def open_bounds(lo, hi):
    """Query bounds (q, m) with NaN sides opened to -inf / +inf.

    Returns ``(los, his, bounded, bad_q, bad_j)``: ``bounded`` (k,) int64 lists the columns
    with a finite side in some query; ``(bad_q, bad_j)`` is the first entry with ``lo > hi`` in
    row-major order, ``(-1, -1)`` when there is none.
    """
    nq, m = lo.shape
    los = np.empty((nq, m), dtype=np.float64)
    his = np.empty((nq, m), dtype=np.float64)
    bounded = np.zeros(m, dtype=np.bool_)
    bad_q = -1
    bad_j = -1
    for i in range(nq):
        for j in range(m):
            a = lo[i, j]
            b = hi[i, j]
            if a != a:
                a = -np.inf
            if b != b:
                b = np.inf
            los[i, j] = a
            his[i, j] = b
            if a > -np.inf or b < np.inf:
                bounded[j] = True
            if a > b and bad_q < 0:
                bad_q = i
                bad_j = j
    nb = 0
    for j in range(m):
        if bounded[j]:
            nb += 1
    cols = np.empty(nb, dtype=np.int64)
    nb = 0
    for j in range(m):
        if bounded[j]:
            cols[nb] = j
            nb += 1
    return los, his, cols, bad_q, bad_j


# --------------------------------------------------------------------------------------------
# the read-only view of a shared store (cans.kvdb.shm.StoreView): searches on memory another
# process may be rewriting. Every index read from shared memory is clamped or checked before it
# is used, so a torn read can only give a wrong answer (which the caller's seqlock check then
# throws away), never a read outside the arrays.


@njit(cache=True, inline="always")
def _safe_bracket(ys, k, m, q, a, upper):
    # kv_lower (upper=False: first ys >= a) / kv_upper (upper=True: first ys > a), with every
    # position read from k clamped to [0, n]
    n = ys.shape[0]
    if n == 0:
        return 0
    t = (a - q) / m
    if not t >= 1.0:
        j = 1
    elif t > n:
        j = n
    else:
        j = int(np.ceil(t)) if upper else int(np.floor(t))
    jl = j - 1 if j > 1 else 1
    jh = j + 1 if j < n else n
    lo = min(max(k[jl - 1], 0), n)
    hi = min(max(k[jh - 1], 0), n)
    if upper:
        if lo > 0 and ys[lo - 1] > a:
            lo = 0
        if hi < n and not ys[hi] > a:
            hi = n
    else:
        if lo > 0 and ys[lo - 1] >= a:
            lo = 0
        if hi < n and ys[hi] < a:
            hi = n
    if lo > hi:
        lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) >> 1
        if (ys[mid] > a) if upper else not (ys[mid] < a):
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True)
def view_search_many(ys, rows, k, mq, values, ids, lo, hi, bounded):
    """Box queries (q, m) on a published table and its static 1-D k-vectors (``ys rows k``
    (m, n), ``mq`` (m, 2) the line of each): per query the bounded metric with the fewest
    candidates by eqs. 4.1-4.4, then every candidate checked exactly on the bounded columns.
    Returns the ids (each query's ascending) and per-query counts. Safe on torn memory."""
    nq = lo.shape[0]
    n = ids.shape[0]
    counts = np.zeros(nq, dtype=np.int64)
    out = np.empty(max(16, 4 * nq), dtype=np.int64)
    n_out = 0
    for qi in range(nq):
        begin = n_out
        if n == 0:
            continue
        best = -1
        best_s = 0
        best_e = n
        for t in range(bounded.shape[0]):
            j = bounded[t]
            s = _safe_bracket(ys[j], k[j], mq[j, 0], mq[j, 1], lo[qi, j], False)
            e = _safe_bracket(ys[j], k[j], mq[j, 0], mq[j, 1], hi[qi, j], True)
            if best < 0 or e - s < best_e - best_s:
                best, best_s, best_e = j, s, e
        if best < 0:  # nothing bounded: every row
            out = _grow(out, n_out + n)
            for r in range(n):
                out[n_out] = ids[r]
                n_out += 1
        elif best_e > best_s:
            out = _grow(out, n_out + (best_e - best_s))
            rr = rows[best]
            for i in range(best_s, best_e):
                r = rr[i]
                if r < 0 or r >= n:
                    continue
                ok = True
                for t in range(bounded.shape[0]):
                    j = bounded[t]
                    v = values[r, j]
                    if not (v >= lo[qi, j] and v <= hi[qi, j]):
                        ok = False
                        break
                if ok:
                    out[n_out] = ids[r]
                    n_out += 1
        if n_out - begin > 1:
            out[begin:n_out].sort()
        counts[qi] = n_out - begin
    return out[:n_out], counts


@njit(cache=True, nogil=True)
def kv_fold(ys, rows, dys, drows, s, e):
    """Every live (key, row) of the static part and of the sorted run ``dys[s:e]``, sorted by
    key (ties: the static part first): the last step of the fold of a 1-D index, after its
    runs were merged into one. Keys keep the dtype of ``ys``.

    Branch-free: each step writes the smaller head and advances the output only when its row
    is live (tombstones, row -1, are overwritten by the next entry), so the loop has no
    data-dependent branch to mispredict; the k-way merge of every run at once that this
    replaces took a quarter longer at 2.1 * 10^6 entries (docs/kvdb.md).
    """
    live = 0
    for i in range(ys.shape[0]):
        live += rows[i] >= 0
    for i in range(s, e):
        live += drows[i] >= 0
    v = np.empty(live + 1, dtype=ys.dtype)  # one spare slot: a trailing tombstone's write
    r = np.empty(live + 1, dtype=np.int32)
    n = ys.shape[0]
    i = 0
    j = s
    w = 0
    while i < n and j < e:
        x = ys[i]
        y = dys[j]
        take = y < x
        row = drows[j] if take else rows[i]
        v[w] = y if take else x
        r[w] = row
        w += row >= 0
        j += take
        i += 1 - take
    while i < n:
        row = rows[i]
        v[w] = ys[i]
        r[w] = row
        w += row >= 0
        i += 1
    while j < e:
        row = drows[j]
        v[w] = dys[j]
        r[w] = row
        w += row >= 0
        j += 1
    return v[:live], r[:live]


@njit(cache=True, nogil=True)
def l0_insert_all(bkeys, brows, bcnt, bq0, bs0, vals, rws, f32):
    """:func:`l0_insert` of column ``j`` of ``vals`` (b, m) into the level-0 buckets of the
    ``j``-th 1-D index, for every ``j`` in one call (tuples of the indices' arrays). Returns
    per index the position of the first entry whose bucket was full (``b`` when all went
    in); the caller flushes that index and inserts the rest."""
    m = len(bkeys)
    b = vals.shape[0]
    stops = np.full(m, b, dtype=np.int64)
    for j in range(m):
        bk = bkeys[j]
        br = brows[j]
        bc = bcnt[j]
        nb = bc.shape[0]
        cap = bk.shape[0] // nb
        q0 = bq0[j]
        s0 = bs0[j]
        for i in range(b):
            y = vals[i, j]
            if f32:
                y = np.float64(np.float32(min(max(y, -_F32MAX), _F32MAX)))
            k = _bucket(y, q0, s0, nb)
            c = bc[k]
            if c == cap:
                stops[j] = i
                break
            w = k * cap + c
            bk[w] = y
            br[w] = rws[i]
            bc[k] = c + 1
    return stops
