"""Numba kernels of feature extraction (private; see cans.imaging.extraction).

Every kernel releases the GIL (``nogil``) so that imaging can run in a thread beside other work,
and uses numpy's error model (no division checks). ``fastmath`` is not used: the sums below are
accumulated in raster order in float64, exactly as a per-label computation over the label's
pixels in raster order would, and the ellipsoid method compares sums to pick regions, so
reassociated or contracted arithmetic would change results (measured: no speed gain here).

Point and channel arrays are passed as flat views ``(H * W, k)`` of the pipeline's channel stack
(any strides, float32 or float64); pixel ``i = row * W + col``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "count_nearby_invalid",
    "ellipsoid_fit",
    "fit_ellipsoids",
    "fit_plane_boxes",
    "label_stats",
    "projected_extents",
    "segment_deviations",
]

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def count_nearby_invalid(labels, valid, radius):
    """Copy of ``labels`` (H, W) where each invalid unlabelled pixel takes the largest label
    within the (2 radius + 1)² window around it, if any (a grey dilation of the label map).

    Row by row with branch-free, vectorisable loops: the column maxima over the window's rows
    into a padded row buffer, then their maxima over the window's columns. (Explicit loops:
    numba's slice assignments are several times slower here.)
    """
    h, w = labels.shape
    out = labels.copy()
    low = np.iinfo(labels.dtype).min
    colmax = np.full(w + 2 * radius, low, labels.dtype)
    win = np.empty(w, labels.dtype)
    for r in range(h):
        r0 = max(r - radius, 0)
        r1 = min(r + radius + 1, h)
        row = colmax[radius : radius + w]
        first = labels[r0]
        for c in range(w):
            row[c] = first[c]
        for rr in range(r0 + 1, r1):
            lr = labels[rr]
            for c in range(w):
                v = lr[c]
                m = row[c]
                row[c] = v if v > m else m
        for c in range(w):
            win[c] = colmax[c]
        for o in range(1, 2 * radius + 1):
            sh = colmax[o : o + w]
            for c in range(w):
                v = sh[c]
                m = win[c]
                win[c] = v if v > m else m
        lr = labels[r]
        vr = valid[r]
        orow = out[r]
        for c in range(w):
            take = (not vr[c]) & (lr[c] < 0) & (win[c] >= 0)
            orow[c] = win[c] if take else orow[c]
    return out


@njit(**_JIT)
def _run_end(labels, r, c, w):
    """End (exclusive) of the run of equal labels starting at ``labels[r, c]``."""
    lab = labels[r, c]
    e = c + 1
    while e < w and labels[r, e] == lab:
        e += 1
    return e


@njit(**_JIT)
def label_stats(labels, valid, points, chans, n):
    """One pass over the label map: per label 0..n-1 the pixels, the valid pixels, the sums of
    the valid points (n, 3) and of their channels (n, C). Labels < 0 are skipped.

    Runs of equal labels along a row keep the counts and point sums in registers (the same
    additions in the same order as pixel by pixel).
    """
    n_pix = np.zeros(n, np.int64)
    n_val = np.zeros(n, np.int64)
    nc = chans.shape[1]
    psum = np.zeros((n, 3))
    csum = np.zeros((n, nc))
    h, w = labels.shape
    for r in range(h):
        base = r * w
        c = 0
        while c < w:
            lab = labels[r, c]
            e = _run_end(labels, r, c, w)
            if lab >= 0:
                n_pix[lab] += e - c
                nv = n_val[lab]
                s0 = psum[lab, 0]
                s1 = psum[lab, 1]
                s2 = psum[lab, 2]
                for cc in range(c, e):
                    if valid[r, cc]:
                        i = base + cc
                        nv += 1
                        s0 += points[i, 0]
                        s1 += points[i, 1]
                        s2 += points[i, 2]
                        for k in range(nc):
                            csum[lab, k] += chans[i, k]
                n_val[lab] = nv
                psum[lab, 0] = s0
                psum[lab, 1] = s1
                psum[lab, 2] = s2
            c = e
    return n_pix, n_val, psum, csum


@njit(**_JIT)
def segment_deviations(labels, valid, points, chans, slot, pmean, cmean, starts):
    """Second pass over the label map, for the labels with ``slot[label] >= 0``.

    Returns the point covariance (k, 3, 3) and the channel standard deviations (k, C) about the
    given means (population normalisation by the valid-pixel counts ``starts[s + 1] -
    starts[s]``), and ``packed`` (starts[-1], 3): the valid points of slot ``s`` at rows
    ``starts[s]:starts[s + 1]`` in raster order (a counting sort; values copied exactly).
    """
    k = pmean.shape[0]
    nc = chans.shape[1]
    cov = np.zeros((k, 3, 3))
    cstd = np.zeros((k, nc))
    packed = np.empty((starts[-1], 3), points.dtype)
    pos = starts[:-1].copy()
    h, w = labels.shape
    for r in range(h):
        base = r * w
        c = 0
        while c < w:
            lab = labels[r, c]
            e = _run_end(labels, r, c, w)
            s = slot[lab] if lab >= 0 else -1
            if s >= 0:
                p = pos[s]
                m0 = pmean[s, 0]
                m1 = pmean[s, 1]
                m2 = pmean[s, 2]
                c00 = cov[s, 0, 0]
                c01 = cov[s, 0, 1]
                c02 = cov[s, 0, 2]
                c11 = cov[s, 1, 1]
                c12 = cov[s, 1, 2]
                c22 = cov[s, 2, 2]
                for cc in range(c, e):
                    if not valid[r, cc]:
                        continue
                    i = base + cc
                    x = points[i, 0]
                    y = points[i, 1]
                    z = points[i, 2]
                    packed[p, 0] = x
                    packed[p, 1] = y
                    packed[p, 2] = z
                    p += 1
                    d0 = x - m0
                    d1 = y - m1
                    d2 = z - m2
                    c00 += d0 * d0
                    c01 += d0 * d1
                    c02 += d0 * d2
                    c11 += d1 * d1
                    c12 += d1 * d2
                    c22 += d2 * d2
                    for q in range(nc):
                        g = chans[i, q] - cmean[s, q]
                        cstd[s, q] += g * g
                cov[s, 0, 0] = c00
                cov[s, 0, 1] = c01
                cov[s, 0, 2] = c02
                cov[s, 1, 1] = c11
                cov[s, 1, 2] = c12
                cov[s, 2, 2] = c22
                pos[s] = p
            c = e
    for s in range(k):
        m = starts[s + 1] - starts[s]
        if m == 0:
            continue
        for u in range(3):
            for v in range(u, 3):
                cov[s, u, v] /= m
                cov[s, v, u] = cov[s, u, v]
        for q in range(nc):
            cstd[s, q] = np.sqrt(cstd[s, q] / m)
    return cov, cstd, packed


@njit(**_JIT)
def projected_extents(packed, starts, mean, vecs):
    """Min and max (k, 3) of the points ``packed[starts[s]:starts[s + 1]]`` of segment ``s``
    projected on the axes ``vecs[s]`` (columns) about ``mean[s]``."""
    k = mean.shape[0]
    lo = np.full((k, 3), np.inf)
    hi = np.full((k, 3), -np.inf)
    for s in range(k):
        m0 = mean[s, 0]
        m1 = mean[s, 1]
        m2 = mean[s, 2]
        v00 = vecs[s, 0, 0]
        v10 = vecs[s, 1, 0]
        v20 = vecs[s, 2, 0]
        v01 = vecs[s, 0, 1]
        v11 = vecs[s, 1, 1]
        v21 = vecs[s, 2, 1]
        v02 = vecs[s, 0, 2]
        v12 = vecs[s, 1, 2]
        v22 = vecs[s, 2, 2]
        l0 = np.inf
        l1 = np.inf
        l2 = np.inf
        h0 = -np.inf
        h1 = -np.inf
        h2 = -np.inf
        for i in range(starts[s], starts[s + 1]):
            d0 = packed[i, 0] - m0
            d1 = packed[i, 1] - m1
            d2 = packed[i, 2] - m2
            p = d0 * v00 + d1 * v10 + d2 * v20
            l0 = min(l0, p)
            h0 = max(h0, p)
            p = d0 * v01 + d1 * v11 + d2 * v21
            l1 = min(l1, p)
            h1 = max(h1, p)
            p = d0 * v02 + d1 * v12 + d2 * v22
            l2 = min(l2, p)
            h2 = max(h2, p)
        lo[s, 0] = l0
        lo[s, 1] = l1
        lo[s, 2] = l2
        hi[s, 0] = h0
        hi[s, 1] = h1
        hi[s, 2] = h2
    return lo, hi


@njit(**_JIT)
def _swap(a, i, j):
    t = a[i]
    a[i] = a[j]
    a[j] = t


@njit(**_JIT)
def _select(a, n, kth):
    """The ``kth`` smallest (0-based) of ``a[:n]``, reordering ``a`` in place (Hoare's
    quickselect, median-of-three pivot)."""
    lo = 0
    hi = n - 1
    while hi > lo:
        mid = (lo + hi) >> 1
        if a[mid] < a[lo]:
            _swap(a, mid, lo)
        if a[hi] < a[lo]:
            _swap(a, hi, lo)
        if a[hi] < a[mid]:
            _swap(a, hi, mid)
        pivot = a[mid]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                _swap(a, i, j)
                i += 1
                j -= 1
        if kth <= j:
            hi = j
        elif kth >= i:
            lo = i
        else:
            return a[kth]
    return a[kth]


@njit(**_JIT)
def _median(a, n):
    """The median of ``a[:n]`` (mean of the two middle values for even n), reordering ``a``."""
    half = n >> 1
    hi = _select(a, n, half)
    if n & 1:
        return hi
    lo = a[0]  # after the selection a[:half] holds the half smallest: its maximum
    for i in range(1, half):
        if a[i] > lo:
            lo = a[i]
    return (lo + hi) / 2


@njit(inline="always", **_JIT)
def _add_to_region(sums, counts, vsum, r, w, x, y, z):
    """Region ``r`` of a point (x, y, z) with weight ``w`` (its squared distance): the sum of
    weights, the count and the vector sum."""
    sums[r] += w
    counts[r] += 1
    vsum[r, 0] += x
    vsum[r, 1] += y
    vsum[r, 2] += z


@njit(inline="always", **_JIT)
def _largest_region(sums, counts):
    """The region with the largest sum of weights among the non-empty ones (the first of
    equals), -1 when all are empty."""
    best = -1
    for r in range(sums.shape[0]):
        if counts[r] > 0 and (best < 0 or sums[r] > sums[best]):
            best = r
    return best


@njit(**_JIT)
def _octant(x, y, z):
    return (1 if x >= 0 else 0) + (2 if y >= 0 else 0) + (4 if z >= 0 else 0)


@njit(**_JIT)
def _fit_one(pts, m_all, fraction, R2, buf, d2, d, code, qcode):
    """The thesis's ellipsoid method on ``pts[:m_all]`` (float64 (m, 3)); see ellipsoid_fit.

    ``buf``, ``d2`` (m,), ``d`` (m, 3), ``code`` and ``qcode`` (m, 2) are scratch arrays.
    Returns ``(centroid (3,), frame (3, 3), rms (3,), ok)``.
    """
    n = m_all
    c = np.zeros(3)
    if fraction > 0 and n >= 8:
        keep = max(4, int(np.ceil(n * (1.0 - fraction))))
        med = np.empty(3)
        for k in range(3):
            for i in range(n):
                buf[i] = pts[i, k]
            med[k] = _median(buf, n)
        for i in range(n):
            s = 0.0
            for k in range(3):
                e = pts[i, k] - med[k]
                s += e * e
            d2[i] = s
            buf[i] = s
        thr = _select(buf, n, keep - 1)
        # kept: the points nearer than the threshold in order, then ties in order, up to keep
        m = 0
        for i in range(n):
            if d2[i] < thr and m < keep:
                for k in range(3):
                    d[m, k] = pts[i, k]
                m += 1
        for i in range(n):
            if m >= keep:
                break
            if d2[i] == thr:
                for k in range(3):
                    d[m, k] = pts[i, k]
                m += 1
    else:
        m = n
        for i in range(n):
            for k in range(3):
                d[i, k] = pts[i, k]
    for i in range(m):
        for k in range(3):
            c[k] += d[i, k]
    for k in range(3):
        c[k] /= m
    for i in range(m):
        for k in range(3):
            d[i, k] -= c[k]
    # 16 overlapping regions: the octants of d, then of R2 d
    sums = np.zeros(16)
    counts = np.zeros(16, np.int64)
    vsum = np.zeros((16, 3))
    for i in range(m):
        x = d[i, 0]
        y = d[i, 1]
        z = d[i, 2]
        r2 = x * x + y * y + z * z
        a = _octant(x, y, z)
        rx = R2[0, 0] * x + R2[0, 1] * y + R2[0, 2] * z
        ry = R2[1, 0] * x + R2[1, 1] * y + R2[1, 2] * z
        rz = R2[2, 0] * x + R2[2, 1] * y + R2[2, 2] * z
        b = 8 + _octant(rx, ry, rz)
        code[i, 0] = a
        code[i, 1] = b
        _add_to_region(sums, counts, vsum, a, r2, x, y, z)
        _add_to_region(sums, counts, vsum, b, r2, x, y, z)
    best = _largest_region(sums, counts)
    frame = np.eye(3)
    rms = np.zeros(3)
    e10 = vsum[best, 0] / counts[best]
    e11 = vsum[best, 1] / counts[best]
    e12 = vsum[best, 2] / counts[best]
    n1 = np.sqrt(e10 * e10 + e11 * e11 + e12 * e12)
    if n1 <= 1e-12:
        return c, frame, rms, False
    e10 /= n1
    e11 /= n1
    e12 /= n1
    # a perpendicular u = e1 x h and w = e1 x u
    hx = 1.0 if abs(e10) < 0.9 else 0.0
    hy = 0.0 if abs(e10) < 0.9 else 1.0
    u0 = e11 * 0.0 - e12 * hy
    u1 = e12 * hx - e10 * 0.0
    u2 = e10 * hy - e11 * hx
    nu = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0 /= nu
    u1 /= nu
    u2 /= nu
    w0 = e11 * u2 - e12 * u1
    w1 = e12 * u0 - e10 * u2
    w2 = e10 * u1 - e11 * u0
    s2 = np.zeros(8)
    c2 = np.zeros(8, np.int64)
    v2 = np.zeros((8, 3))
    r2inv = 1.0 / np.sqrt(2.0)
    for i in range(m):
        x = d[i, 0]
        y = d[i, 1]
        z = d[i, 2]
        pu = x * u0 + y * u1 + z * u2
        pw = x * w0 + y * w1 + z * w2
        su = (pu + pw) * r2inv
        sw = (pw - pu) * r2inv
        a = (1 if pu >= 0 else 0) + (2 if pw >= 0 else 0)
        b = 4 + (1 if su >= 0 else 0) + (2 if sw >= 0 else 0)
        qcode[i, 0] = a
        qcode[i, 1] = b
        p2 = pu * pu + pw * pw
        _add_to_region(s2, c2, v2, a, p2, x, y, z)
        _add_to_region(s2, c2, v2, b, p2, x, y, z)
    best2 = _largest_region(s2, c2)
    g0 = v2[best2, 0] / c2[best2]
    g1 = v2[best2, 1] / c2[best2]
    g2 = v2[best2, 2] / c2[best2]
    ge = g0 * e10 + g1 * e11 + g2 * e12
    e20 = g0 - ge * e10
    e21 = g1 - ge * e11
    e22 = g2 - ge * e12
    n2 = np.sqrt(e20 * e20 + e21 * e21 + e22 * e22)
    if n2 <= 1e-12:
        e20 = u0
        e21 = u1
        e22 = u2
    else:
        e20 /= n2
        e21 /= n2
        e22 /= n2
    e30 = e11 * e22 - e12 * e21
    e31 = e12 * e20 - e10 * e22
    e32 = e10 * e21 - e11 * e20
    frame[0, 0] = e10
    frame[1, 0] = e11
    frame[2, 0] = e12
    frame[0, 1] = e20
    frame[1, 1] = e21
    frame[2, 1] = e22
    frame[0, 2] = e30
    frame[1, 2] = e31
    frame[2, 2] = e32
    a1 = 0.0
    k1 = 0
    a2 = 0.0
    k2 = 0
    a3 = 0.0
    for i in range(m):
        x = d[i, 0]
        y = d[i, 1]
        z = d[i, 2]
        if code[i, 0] == best or code[i, 1] == best:
            p = x * e10 + y * e11 + z * e12
            a1 += p * p
            k1 += 1
        if qcode[i, 0] == best2 or qcode[i, 1] == best2:
            p = x * e20 + y * e21 + z * e22
            a2 += p * p
            k2 += 1
        p = x * e30 + y * e31 + z * e32
        a3 += p * p
    rms[0] = np.sqrt(a1 / max(k1, 1))
    rms[1] = np.sqrt(a2 / max(k2, 1))
    rms[2] = np.sqrt(a3 / m)
    return c, frame, rms, True


@njit(**_JIT)
def ellipsoid_fit(pts, fraction, R2):
    """The thesis's ellipsoid method (see cans.imaging.extraction) on (n, 3) points.

    Returns ``(centroid (3,), frame (3, 3) with the primary, secondary, tertiary axes as
    columns, rms (3,) extents along them, ok)``; ``ok`` is False when every point sits at the
    centroid. ``R2`` rotates ``d`` into the second octant set (45° about x, then about y).
    """
    n = pts.shape[0]
    p = np.empty((n, 3))
    for i in range(n):
        for k in range(3):
            p[i, k] = pts[i, k]
    return _fit_one(
        p,
        n,
        fraction,
        R2,
        np.empty(n),
        np.empty(n),
        np.empty((n, 3)),
        np.empty((n, 2), np.int64),
        np.empty((n, 2), np.int64),
    )


@njit(**_JIT)
def fit_ellipsoids(packed, starts, max_fit_points, fraction, alpha, R2):
    """Ellipsoids of many segments in one call.

    Segment ``j`` owns the points ``packed[starts[j]:starts[j + 1]]`` (in raster order);
    segments with more than ``max_fit_points`` of them are fitted to every
    ``ceil(n / max_fit_points)``-th (a regular subsample).

    Returns centroids (k, 3), semi-axes (k, 3) descending (``alpha`` × the RMS extents) and
    right-handed frames (k, 3, 3) with those axes as columns; a degenerate segment (all points
    at the centroid) gets zero axes and the identity frame.
    """
    k = starts.shape[0] - 1
    cen = np.zeros((k, 3))
    axes = np.zeros((k, 3))
    frames = np.zeros((k, 3, 3))
    cap = 0
    for j in range(k):
        cap = max(cap, min(starts[j + 1] - starts[j], max_fit_points))
    pts = np.empty((cap, 3))
    buf = np.empty(cap)
    d2 = np.empty(cap)
    d = np.empty((cap, 3))
    code = np.empty((cap, 2), np.int64)
    qcode = np.empty((cap, 2), np.int64)
    ax = np.empty(3)
    for j in range(k):
        a = starts[j]
        n = starts[j + 1] - a
        step = 1
        if n > max_fit_points:
            step = int(math.ceil(n / max_fit_points))
        m = 0
        for t in range(a, a + n, step):
            for q in range(3):
                pts[m, q] = packed[t, q]
            m += 1
        c, frame, rms, ok = _fit_one(pts, m, fraction, R2, buf, d2, d, code, qcode)
        for q in range(3):
            cen[j, q] = c[q]
        if not ok:
            for q in range(3):
                frames[j, q, q] = 1.0
            continue
        for q in range(3):
            ax[q] = alpha * rms[q]
        # descending, stable: the first of equal axes stays first
        o0 = 0
        o1 = 1
        o2 = 2
        if ax[o1] > ax[o0]:
            o0, o1 = o1, o0
        if ax[o2] > ax[o1]:
            o1, o2 = o2, o1
            if ax[o1] > ax[o0]:
                o0, o1 = o1, o0
        order = (o0, o1, o2)
        for t in range(3):
            axes[j, t] = ax[order[t]]
            for q in range(3):
                frames[j, q, t] = frame[q, order[t]]
        f = frames[j]
        det = (
            f[0, 0] * (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1])
            - f[0, 1] * (f[1, 0] * f[2, 2] - f[1, 2] * f[2, 0])
            + f[0, 2] * (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0])
        )
        if det < 0:
            for q in range(3):
                frames[j, q, 2] = -frames[j, q, 2]
    return cen, axes, frames


@njit(inline="always", **_JIT)
def _noise_sigma(z, sig_a, sig_b, sig_z0):
    """Axial depth noise (1 σ, metres) at depth ``z``: ``a + b (max(z, z0) - z0)^2``."""
    dz = max(z, sig_z0) - sig_z0
    return sig_a + sig_b * dz * dz


@njit(**_JIT)
def _percentile_span(buf, n, frac):
    """``(lo, hi)``: the ``frac`` and ``1 - frac`` order statistics of ``buf[:n]`` (reordered)."""
    k_lo = int(frac * (n - 1))
    k_hi = n - 1 - k_lo
    lo = _select(buf, n, k_lo)
    hi = _select(buf, n, k_hi)
    return lo, hi


@njit(**_JIT)
def _plane_pca(packed, a0, idx, na, tol, stride, n0, n1, n2, d):
    """Mean (3,), principal axes (3, 3; columns by ascending eigenvalue) and count of the
    points ``idx[::stride]`` within ``tol`` of the plane ``n . x = d``."""
    m = np.zeros(3)
    cov = np.zeros((3, 3))
    ni = 0
    for t in range(0, na, stride):
        i = idx[t]
        x0 = np.float64(packed[a0 + i, 0])
        x1 = np.float64(packed[a0 + i, 1])
        x2 = np.float64(packed[a0 + i, 2])
        if abs(n0 * x0 + n1 * x1 + n2 * x2 - d) < tol[i]:
            ni += 1
            m[0] += x0
            m[1] += x1
            m[2] += x2
            cov[0, 0] += x0 * x0
            cov[0, 1] += x0 * x1
            cov[0, 2] += x0 * x2
            cov[1, 1] += x1 * x1
            cov[1, 2] += x1 * x2
            cov[2, 2] += x2 * x2
    if ni < 3:
        return m, np.eye(3), ni
    m /= ni
    for u in range(3):
        for v in range(u, 3):
            cov[u, v] = cov[u, v] / ni - m[u] * m[v]
            cov[v, u] = cov[u, v]
    _, vecs = np.linalg.eigh(cov)
    return m, vecs, ni


@njit(**_JIT)
def fit_plane_boxes(
    packed, starts, max_planes, min_points, iterations, tol_sigmas, tol_floor, sig_a, sig_b,
    sig_z0, frac, min_half,
):  # fmt: skip
    """Thin boxes on the planar parts of each segment (see ``extraction._fit_plane_boxes``).

    For segment ``s`` (points ``packed[starts[s]:starts[s + 1]]``, camera frame) up to
    ``max_planes`` planes are taken in turn from the points no earlier plane took:

    1. RANSAC on a regular subsample of at most 256 of those points: ``iterations`` planes
       through three of them (a fixed linear congruential sequence: deterministic), scored by
       the samples within ``tol_sigmas`` x the axial noise at their depth (plus ``tol_floor``);
    2. the best plane refined twice on a regular subsample of at most 4096 points: principal
       axes of its inliers;
    3. one pass over the remaining points takes the plane's inliers; the box: in-plane axes
       the two largest principal axes, half extents half the ``frac`` .. ``1 - frac``
       quantile span (of a regular subsample of at most about 4096 inliers) (divided by ``1 - 2 frac``: the span of uniform samples), centred between
       them; half thickness ``sqrt(3 max(var_r - var_n, 0))`` (at least ``min_half``),
       ``var_r`` the mean squared residual of the inliers and ``var_n`` the mean squared axial
       noise projected on the normal (``sigma(z) |cos|``): the spread the sensor adds is taken
       out, so a flat surface stays thin.

    Points are read as float64 (``np.float64``: numba's ``float()`` leaves a float32 as it is,
    and a product of two float32 values is rounded to float32), so float32 and float64 copies of
    the same points give the same boxes.

    Returns ``centres (k*P, 3)``, ``half (k*P, 3)`` (unsorted: in-plane, in-plane, normal),
    ``frames (k*P, 3, 3)`` (columns: the axes), ``owner (k*P,)`` (segment, -1 = unused) and
    ``count (k*P,)`` (inlier points), ``P = max_planes``.
    """
    k = starts.shape[0] - 1
    P = max_planes
    centres = np.zeros((k * P, 3))
    half = np.zeros((k * P, 3))
    frames = np.zeros((k * P, 3, 3))
    owner = np.full(k * P, -1, np.int64)
    count = np.zeros(k * P, np.int64)
    nmax = 0
    for s in range(k):
        nmax = max(nmax, starts[s + 1] - starts[s])
    idx = np.zeros(nmax, np.int64)
    tol = np.zeros(nmax)
    b0 = np.zeros(nmax)
    b1 = np.zeros(nmax)
    samp = np.zeros(256, np.int64)
    for s in range(k):
        a0 = starts[s]
        n = starts[s + 1] - a0
        for i in range(n):
            idx[i] = i
            tol[i] = (
                tol_sigmas * _noise_sigma(np.float64(packed[a0 + i, 2]), sig_a, sig_b, sig_z0)
                + tol_floor
            )
        na = n
        seed = np.uint64(2654435761) * np.uint64(n + 1) + np.uint64(s)
        for p in range(P):
            if na < min_points:
                break
            stride = max(1, (na + 255) // 256)
            ns = 0
            for t in range(0, na, stride):
                if ns < 256:
                    samp[ns] = idx[t]
                    ns += 1
            best = -1
            bn0 = 0.0
            bn1 = 0.0
            bn2 = 1.0
            bd = 0.0
            for _ in range(iterations):
                i0 = 0
                i1 = 0
                i2 = 0
                for t in range(3):
                    seed = seed * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
                    j = samp[int((seed >> np.uint64(33)) % np.uint64(ns))]
                    if t == 0:
                        i0 = j
                    elif t == 1:
                        i1 = j
                    else:
                        i2 = j
                u0 = np.float64(packed[a0 + i1, 0]) - np.float64(packed[a0 + i0, 0])
                u1 = np.float64(packed[a0 + i1, 1]) - np.float64(packed[a0 + i0, 1])
                u2 = np.float64(packed[a0 + i1, 2]) - np.float64(packed[a0 + i0, 2])
                v0 = np.float64(packed[a0 + i2, 0]) - np.float64(packed[a0 + i0, 0])
                v1 = np.float64(packed[a0 + i2, 1]) - np.float64(packed[a0 + i0, 1])
                v2 = np.float64(packed[a0 + i2, 2]) - np.float64(packed[a0 + i0, 2])
                c0 = u1 * v2 - u2 * v1
                c1 = u2 * v0 - u0 * v2
                c2 = u0 * v1 - u1 * v0
                nn = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
                if nn < 1e-12:
                    continue
                c0 /= nn
                c1 /= nn
                c2 /= nn
                d = (
                    c0 * np.float64(packed[a0 + i0, 0])
                    + c1 * np.float64(packed[a0 + i0, 1])
                    + c2 * np.float64(packed[a0 + i0, 2])
                )
                score = 0
                for t in range(ns):
                    q = samp[t]
                    r = (
                        c0 * np.float64(packed[a0 + q, 0])
                        + c1 * np.float64(packed[a0 + q, 1])
                        + c2 * np.float64(packed[a0 + q, 2])
                    )
                    if abs(r - d) < tol[q]:
                        score += 1
                if score > best:
                    best = score
                    bn0 = c0
                    bn1 = c1
                    bn2 = c2
                    bd = d
            if best < 3:
                break
            sub = max(1, (na + 4095) // 4096)
            m = np.zeros(3)
            vecs = np.eye(3)
            ok = True
            for _ in range(2):
                m, vecs, ni = _plane_pca(packed, a0, idx, na, tol, sub, bn0, bn1, bn2, bd)
                if ni < 3:
                    ok = False
                    break
                bn0 = vecs[0, 0]
                bn1 = vecs[1, 0]
                bn2 = vecs[2, 0]
                bd = bn0 * m[0] + bn1 * m[1] + bn2 * m[2]
            if not ok:
                break
            e00 = vecs[0, 2]
            e01 = vecs[1, 2]
            e02 = vecs[2, 2]
            e10 = vecs[0, 1]
            e11 = vecs[1, 1]
            e12 = vecs[2, 1]
            # one pass takes the plane's inliers (keeping the rest for the next plane); the
            # quantiles and the noise are read on a regular subsample of them (at most about
            # 4096 points, every ``sub``-th inlier), which costs a fraction of a full pass
            ni = 0
            nb = 0
            keep = 0
            var_r = 0.0
            var_n = 0.0
            sum_r = 0.0
            for t in range(na):
                i = idx[t]
                x0 = np.float64(packed[a0 + i, 0])
                x1 = np.float64(packed[a0 + i, 1])
                x2 = np.float64(packed[a0 + i, 2])
                r = bn0 * x0 + bn1 * x1 + bn2 * x2 - bd
                if abs(r) < tol[i]:
                    if ni % sub == 0:
                        d0 = x0 - m[0]
                        d1 = x1 - m[1]
                        d2 = x2 - m[2]
                        b0[nb] = d0 * e00 + d1 * e01 + d2 * e02
                        b1[nb] = d0 * e10 + d1 * e11 + d2 * e12
                        nb += 1
                        rr = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
                        cs = abs(r + bd) / max(rr, 1e-12)
                        sn = _noise_sigma(x2, sig_a, sig_b, sig_z0) * cs
                        var_n += sn * sn
                    ni += 1
                    sum_r += r
                    var_r += r * r
                else:
                    idx[keep] = i
                    keep += 1
            na = keep
            if ni < min_points:
                continue  # these points are used up; try the rest
            mr = sum_r / ni
            var_r = var_r / ni - mr * mr
            var_n /= nb
            row = s * P + p
            lo0, hi0 = _percentile_span(b0, nb, frac)
            lo1, hi1 = _percentile_span(b1, nb, frac)
            scale = 0.5 / (1.0 - 2.0 * frac)
            half[row, 0] = scale * (hi0 - lo0)
            half[row, 1] = scale * (hi1 - lo1)
            half[row, 2] = max(math.sqrt(3.0 * max(var_r - var_n, 0.0)), min_half)
            c0 = 0.5 * (hi0 + lo0)
            c1 = 0.5 * (hi1 + lo1)
            centres[row, 0] = m[0] + c0 * e00 + c1 * e10 + mr * bn0
            centres[row, 1] = m[1] + c0 * e01 + c1 * e11 + mr * bn1
            centres[row, 2] = m[2] + c0 * e02 + c1 * e12 + mr * bn2
            frames[row, 0, 0] = e00
            frames[row, 1, 0] = e01
            frames[row, 2, 0] = e02
            frames[row, 0, 1] = e10
            frames[row, 1, 1] = e11
            frames[row, 2, 1] = e12
            frames[row, 0, 2] = bn0
            frames[row, 1, 2] = bn1
            frames[row, 2, 2] = bn2
            owner[row] = s
            count[row] = ni
    return centres, half, frames, owner, count
