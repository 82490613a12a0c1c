"""Private numba kernels behind :mod:`cans.imaging.gis` and :mod:`cans.imaging.channels`.

No input validation here: the public functions validate and then call these. Every GIS kernel
takes C-contiguous float32 or float64 (H, W) fields of one organised point cloud: ``x`` and ``y``
(the planimetric coordinates) and ``h`` (the elevation), bool masks and the stencil spacing ``k``
in pixels. A 3×3 stencil at spacing ``k`` reads the pixel and its 8 neighbours at ``±k`` rows and
columns. Derivatives are computed in float64 from the stored values, stored fields are float32.

Every kernel releases the GIL (``nogil``), uses the numpy error model (no zero-division checks,
so the loops vectorise) and fast-math flags that keep NaN/inf tests working. The inner loops are
straight-line code: values are computed for every interior pixel and then replaced by 0 where the
mask says invalid, so nothing computed from an invalid point reaches a valid output and no NaN or
inf is ever stored. Each kernel fuses what one output needs into one pass over the image (the
stencil validity, depth-edge test and gradient in one; the three slope-azimuth indices in one).

The formulas are documented in :mod:`cans.imaging.gis` and ``docs/gis.md``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Fast-math flags without "nnan"/"ninf": NaN and inf tests keep working.
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}
_JIT = {"cache": True, "nogil": True, "fastmath": _FM, "error_model": "numpy"}
_INLINE = {**_JIT, "inline": "always"}
# For the kernels computing in the fields' own precision (float32): no reassociation, so that the
# differences of neighbouring values are taken first (exact for close float32 values) and not
# rearranged into sums of large values that cancel.
_FM32 = {"nsz", "arcp", "contract", "afn"}
_JIT32 = {**_JIT, "fastmath": _FM32}
_INLINE32 = {**_JIT32, "inline": "always"}

# atan(a) ≈ a·P(a²) on [0, 1]; least-squares fit with minimax reweighting, max error 1.7e-6 rad.
_A0 = 0.9999772313
_A1 = -0.3326231229
_A2 = 0.1935422994
_A3 = -0.1164314743
_A4 = 0.05265292
_A5 = -0.0117213639

#: Squared gradient below which a point is treated as flat (no slope azimuth).
FLAT_G2 = 1e-16

# Curvature codes of curvatures_kernel (the order of gis.CURVATURE_METRICS).
KH, KP, KV, KM, KE, KMIN, KMAX, KHE, KVE, KMEAN = range(10)


@njit(**_INLINE)
def _atan2_pos(y: float, x: float) -> float:
    """atan2(y, x) for y >= 0, in [0, pi], to 1.7e-6 rad (0 for y = x = 0)."""
    ax = abs(x)
    big = max(ax, y)
    small = min(ax, y)
    a = small / big if big > 0.0 else 0.0
    s = a * a
    phi = a * (_A0 + s * (_A1 + s * (_A2 + s * (_A3 + s * (_A4 + s * _A5)))))
    phi = 0.5 * math.pi - phi if y > ax else phi
    return math.pi - phi if x < 0.0 else phi


# The same polynomial in float32 (8 lanes per AVX2 instruction instead of 4): error < 2e-6 rad.
_F0, _F1, _F2, _F3, _F4, _F5 = (np.float32(a) for a in (_A0, _A1, _A2, _A3, _A4, _A5))
_HALF_PI32 = np.float32(0.5 * math.pi)
_PI32 = np.float32(math.pi)


@njit(**_INLINE)
def _atan2_pos32(y, x):
    """:func:`_atan2_pos` in float32 arithmetic (float32 y >= 0 and x)."""
    ax = abs(x)
    big = max(ax, y)
    small = min(ax, y)
    a = small / big if big > np.float32(0.0) else np.float32(0.0)
    s = a * a
    phi = a * (_F0 + s * (_F1 + s * (_F2 + s * (_F3 + s * (_F4 + s * _F5)))))
    phi = _HALF_PI32 - phi if y > ax else phi
    return _PI32 - phi if x < np.float32(0.0) else phi


@njit(cache=True, nogil=True)
def atan2_pos(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Vectorised :func:`_atan2_pos` over 1-D arrays (for tests of the approximation)."""
    out = np.empty(y.shape[0])
    for i in range(y.shape[0]):
        out[i] = _atan2_pos(y[i], x[i])
    return out


@njit(cache=True, nogil=True)
def atan2_pos32(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Vectorised :func:`_atan2_pos32` over 1-D float32 arrays (for tests)."""
    out = np.empty(y.shape[0], dtype=np.float32)
    for i in range(y.shape[0]):
        out[i] = _atan2_pos32(y[i], x[i])
    return out


# Stencil helpers read three row views (row i − k, i, i + k) at the columns jm = j − k, j and
# jp = j + k. The columns are unsigned so that numba emits no negative-index wraparound, which
# would keep LLVM from vectorising the loops (see _cols).


@njit(**_INLINE)
def _cols(jj, k):
    """Unsigned (j − k, j, j + k) for the loop index jj = j − k >= 0."""
    return np.uint64(jj), np.uint64(jj + k), np.uint64(jj + 2 * k)


@njit(**_INLINE)
def _d1(a, b, c, jm, j, jp):
    """Evans–Young 3×3 first derivatives (d/dcol, d/drow), in stencil units (×6), float64."""
    ctr = np.float64(b[j])
    nw = np.float64(a[jm]) - ctr
    n = np.float64(a[j]) - ctr
    ne = np.float64(a[jp]) - ctr
    w = np.float64(b[jm]) - ctr
    e = np.float64(b[jp]) - ctr
    sw = np.float64(c[jm]) - ctr
    s = np.float64(c[j]) - ctr
    se = np.float64(c[jp]) - ctr
    return (ne + e + se) - (nw + w + sw), (sw + s + se) - (nw + n + ne)


@njit(**_INLINE)
def _d2(a, b, c, jm, j, jp):
    """Evans–Young 3×3 second derivatives (cc, cr, rr), in stencil units, float64."""
    ctr = np.float64(b[j])
    nw = np.float64(a[jm]) - ctr
    n = np.float64(a[j]) - ctr
    ne = np.float64(a[jp]) - ctr
    w = np.float64(b[jm]) - ctr
    e = np.float64(b[jp]) - ctr
    sw = np.float64(c[jm]) - ctr
    s = np.float64(c[j]) - ctr
    se = np.float64(c[jp]) - ctr
    corners = nw + ne + sw + se
    fcc = (corners + w + e - 2.0 * (n + s)) / 3.0
    frr = (corners + n + s - 2.0 * (w + e)) / 3.0
    fcr = (se + nw - ne - sw) / 4.0
    return fcc, fcr, frr


@njit(**_INLINE)
def _jinv(xa, xb, xc, ya, yb, yc, jm, j, jp):
    """Inverse pixel Jacobian J⁻¹ = (∂(x, y)/∂(col, row))⁻¹ per one stencil step, and det."""
    xcol, xrow = _d1(xa, xb, xc, jm, j, jp)
    ycol, yrow = _d1(ya, yb, yc, jm, j, jp)
    det = (xcol * yrow - xrow * ycol) / 36.0
    inv = 1.0 / det if det != 0.0 else 0.0
    return yrow * inv / 6.0, -xrow * inv / 6.0, -ycol * inv / 6.0, xcol * inv / 6.0, det


@njit(**_INLINE32)
def _d1n(a, b, c, jm, j, jp):
    """:func:`_d1` in the fields' own precision (float32 for float32 fields)."""
    ctr = b[j]
    nw = a[jm] - ctr
    n = a[j] - ctr
    ne = a[jp] - ctr
    w = b[jm] - ctr
    e = b[jp] - ctr
    sw = c[jm] - ctr
    s = c[j] - ctr
    se = c[jp] - ctr
    return (ne + e + se) - (nw + w + sw), (sw + s + se) - (nw + n + ne)


@njit(**_INLINE32)
def _jinvn(xa, xb, xc, ya, yb, yc, jm, j, jp):
    """:func:`_jinv` in the fields' own precision."""
    xcol, xrow = _d1n(xa, xb, xc, jm, j, jp)
    ycol, yrow = _d1n(ya, yb, yc, jm, j, jp)
    det = (xcol * yrow - xrow * ycol) / np.float32(36.0)
    inv = np.float32(1.0) / det if det != np.float32(0.0) else np.float32(0.0) * det
    s6 = np.float32(1.0 / 6.0)
    return yrow * inv * s6, -xrow * inv * s6, -ycol * inv * s6, xcol * inv * s6, det


@njit(**_INLINE)
def _and9(a, b, c, jm, j, jp):
    return a[jm] & a[j] & a[jp] & b[jm] & b[j] & b[jp] & c[jm] & c[j] & c[jp]


@njit(**_INLINE)
def _near(a, b, c, jm, j, jp, lim):
    """No neighbour of the centre b[j] differs from it by more than lim."""
    ctr = b[j]
    return (
        (abs(a[jm] - ctr) <= lim)
        & (abs(a[j] - ctr) <= lim)
        & (abs(a[jp] - ctr) <= lim)
        & (abs(b[jm] - ctr) <= lim)
        & (abs(b[jp] - ctr) <= lim)
        & (abs(c[jm] - ctr) <= lim)
        & (abs(c[j] - ctr) <= lim)
        & (abs(c[jp] - ctr) <= lim)
    )


@njit(**_JIT)
def stencil_ok(valid, ej, tol, k, sok):
    """True where the pixel and its 8 neighbours are valid and no neighbour is across an edge.

    A neighbour n is across a depth edge when ``|ej[n] − ej[c]| > k · tol[c]`` (float32).
    Interior only, ``sok`` zeroed.
    """
    H, W = valid.shape
    kf = np.float32(k)
    for i in range(k, H - k):
        va, vb, vc = valid[i - k], valid[i], valid[i + k]
        ea, eb, ec = ej[i - k], ej[i], ej[i + k]
        tolr = tol[i]
        sok_ = sok[i]
        for jj in range(W - 2 * k):
            jm, j, jp = _cols(jj, k)
            sok_[j] = _and9(va, vb, vc, jm, j, jp) & _near(ea, eb, ec, jm, j, jp, kf * tolr[j])


# The gradient kernels keep to three output arrays: with more, LLVM gives up the runtime alias
# checks between the (possibly overlapping) numba arrays and does not vectorise the loop.


@njit(**_INLINE)
def _pq(xa, xb, xc, ya, yb, yc, ha, hb, hc, sok_, jm, j, jp):
    """p, q by the chain rule and whether they are valid (0, 0 where not)."""
    b00, b01, b10, b11, det = _jinv(xa, xb, xc, ya, yb, yc, jm, j, jp)
    hcol, hrow = _d1(ha, hb, hc, jm, j, jp)
    pp = (hcol * b00 + hrow * b10) / 6.0
    qq = (hcol * b01 + hrow * b11) / 6.0
    good = sok_[j] & (det != 0.0) & math.isfinite(pp + qq)
    return (pp if good else 0.0), (qq if good else 0.0), good


@njit(**_JIT32)
def downslope(x, y, h, sok, k, ux, uy, dok):
    """The unit downslope vector ``u = −(p, q)/|(p, q)|`` (0 where flat or not ``dok``).

    ``dok``: ``sok``, a regular Jacobian and finite p, q. Computed in the fields' precision
    (float32 for the camera terrain: the differences of neighbouring values are exact, the
    vector is within a few float32 ulps of the float64 result). Interior only, outputs zeroed.
    """
    H, W = h.shape
    s6 = np.float32(1.0 / 6.0)
    zero = np.float32(0.0)
    for i in range(k, H - k):
        xa, xb, xc = x[i - k], x[i], x[i + k]
        ya, yb, yc = y[i - k], y[i], y[i + k]
        ha, hb, hc = h[i - k], h[i], h[i + k]
        sok_, ux_, uy_, dok_ = sok[i], ux[i], uy[i], dok[i]
        for jj in range(W - 2 * k):
            jm, j, jp = _cols(jj, k)
            b00, b01, b10, b11, det = _jinvn(xa, xb, xc, ya, yb, yc, jm, j, jp)
            hcol, hrow = _d1n(ha, hb, hc, jm, j, jp)
            pp = (hcol * b00 + hrow * b10) * s6
            qq = (hcol * b01 + hrow * b11) * s6
            good = sok_[j] & (det != zero) & math.isfinite(pp + qq)
            pp = pp if good else zero * pp
            qq = qq if good else zero * qq
            g2 = pp * pp + qq * qq
            inv = np.float32(-1.0) / math.sqrt(g2) if g2 > FLAT_G2 else zero * g2
            ux_[j] = pp * inv
            uy_[j] = qq * inv
            dok_[j] = good


@njit(**_JIT)
def slopes(x, y, h, sok, k, p, q, dok):
    """p, q (0 where not ``dok``: ``sok``, a regular Jacobian and finite p, q). Interior only."""
    H, W = h.shape
    for i in range(k, H - k):
        xa, xb, xc = x[i - k], x[i], x[i + k]
        ya, yb, yc = y[i - k], y[i], y[i + k]
        ha, hb, hc = h[i - k], h[i], h[i + k]
        sok_, p_, q_, dok_ = sok[i], p[i], q[i], dok[i]
        for jj in range(W - 2 * k):
            jm, j, jp = _cols(jj, k)
            pp, qq, good = _pq(xa, xb, xc, ya, yb, yc, ha, hb, hc, sok_, jm, j, jp)
            p_[j] = pp
            q_[j] = qq
            dok_[j] = good


@njit(**_JIT)
def hessian(x, y, h, p, q, dok, k, r, s, t, hok):
    """r, s, t by the chain rule; ``hok = dok`` and finite. Interior only, outputs zeroed."""
    H, W = h.shape
    for i in range(k, H - k):
        xa, xb, xc = x[i - k], x[i], x[i + k]
        ya, yb, yc = y[i - k], y[i], y[i + k]
        ha, hb, hc = h[i - k], h[i], h[i + k]
        p_, q_, dok_, r_, s_, t_, hok_ = p[i], q[i], dok[i], r[i], s[i], t[i], hok[i]
        for jj in range(W - 2 * k):
            jm, j, jp = _cols(jj, k)
            pp = np.float64(p_[j])
            qq = np.float64(q_[j])
            b00, b01, b10, b11, det = _jinv(xa, xb, xc, ya, yb, yc, jm, j, jp)
            xcc, xcr, xrr = _d2(xa, xb, xc, jm, j, jp)
            ycc, ycr, yrr = _d2(ya, yb, yc, jm, j, jp)
            hcc, hcr, hrr = _d2(ha, hb, hc, jm, j, jp)
            mcc = hcc - pp * xcc - qq * ycc
            mcr = hcr - pp * xcr - qq * ycr
            mrr = hrr - pp * xrr - qq * yrr
            rr = b00 * b00 * mcc + 2.0 * b00 * b10 * mcr + b10 * b10 * mrr
            ss = b00 * b01 * mcc + (b00 * b11 + b10 * b01) * mcr + b10 * b11 * mrr
            tt = b01 * b01 * mcc + 2.0 * b01 * b11 * mcr + b11 * b11 * mrr
            good = dok_[j] & math.isfinite(rr + ss + tt)
            r_[j] = rr if good else 0.0
            s_[j] = ss if good else 0.0
            t_[j] = tt if good else 0.0
            hok_[j] = good


def terrain_derivatives(x, y, h, valid, ej, tol, k, second, unit=True):
    """p q (r s t) of h(x, y) by the chain rule from pixel derivatives.

    With ``J = [[x_c, x_r], [y_c, y_r]]`` (c = column, r = row), ``[p, q] = [h_c, h_r] J⁻¹`` and
    ``[[r, s], [s, t]] = J⁻ᵀ (H_h − p H_x − q H_y) J⁻¹``, all pixel derivatives from the
    Evans–Young 3×3 fit at the stencil spacing.

    Returns ``p, q, r, s, t, hok, ux, uy, sok, dok``: float32 (H, W) fields and bool (H, W)
    masks: ``sok`` the complete stencil, ``dok`` a valid gradient, ``hok`` valid second
    derivatives; ``ux, uy`` the unit downslope vector (0 where flat). Only what is asked for is
    computed: p q r s t hok need ``second``, ux uy need ``unit`` (None otherwise).
    """
    H, W = h.shape
    sok = np.zeros((H, W), dtype=np.bool_)
    stencil_ok(valid, ej, tol, k, sok)
    dok = np.zeros((H, W), dtype=np.bool_)
    p = q = r = s = t = hok = ux = uy = None
    if unit:
        ux = np.zeros((H, W), dtype=np.float32)
        uy = np.zeros((H, W), dtype=np.float32)
        downslope(x, y, h, sok, k, ux, uy, dok)
    if second:
        p = np.zeros((H, W), dtype=np.float32)
        q = np.zeros((H, W), dtype=np.float32)
        slopes(x, y, h, sok, k, p, q, dok)
        r = np.zeros((H, W), dtype=np.float32)
        s = np.zeros((H, W), dtype=np.float32)
        t = np.zeros((H, W), dtype=np.float32)
        hok = np.zeros((H, W), dtype=np.bool_)
        hessian(x, y, h, p, q, dok, k, r, s, t, hok)
    return p, q, r, s, t, hok, ux, uy, sok, dok


@njit(**_INLINE)
def _tri(ux, uy, uz, vx, vy, vz):
    """(3-D area, planimetric area) × 2 of the triangle spanned by u and v."""
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    return math.sqrt(nx * nx + ny * ny + nz * nz), abs(nz)


@njit(**_INLINE)
def _add_tri(a3, a2, ux, uy, uz, vx, vy, vz):
    """``(a3, a2)`` plus :func:`_tri` of u and v."""
    t3, t2 = _tri(ux, uy, uz, vx, vy, vz)
    return a3 + t3, a2 + t2


@njit(**_JIT)
def roughness(x, y, h, sok, k, out, vok):
    """Jenness (2004) surface-area ratio of the 8 triangles around each pixel.

    The triangles join the centre to consecutive ring neighbours (N, NE, E, SE, S, SW, W, NW);
    float32 arithmetic on the offsets from the centre. Interior only, outputs zeroed.
    """
    H, W = h.shape
    for i in range(k, H - k):
        xa, xb, xc = x[i - k], x[i], x[i + k]
        ya, yb, yc = y[i - k], y[i], y[i + k]
        ha, hb, hc = h[i - k], h[i], h[i + k]
        sok_, out_, vok_ = sok[i], out[i], vok[i]
        for jj in range(W - 2 * k):
            jm, j, jp = _cols(jj, k)
            cx = xb[j]
            cy = yb[j]
            cz = hb[j]
            nx_, ny_, nz_ = xa[j] - cx, ya[j] - cy, ha[j] - cz
            nex, ney, nez = xa[jp] - cx, ya[jp] - cy, ha[jp] - cz
            ex, ey, ez = xb[jp] - cx, yb[jp] - cy, hb[jp] - cz
            sex, sey, sez = xc[jp] - cx, yc[jp] - cy, hc[jp] - cz
            sx, sy, sz = xc[j] - cx, yc[j] - cy, hc[j] - cz
            swx, swy, swz = xc[jm] - cx, yc[jm] - cy, hc[jm] - cz
            wx, wy, wz = xb[jm] - cx, yb[jm] - cy, hb[jm] - cz
            nwx, nwy, nwz = xa[jm] - cx, ya[jm] - cy, ha[jm] - cz
            a3, a2 = _tri(nx_, ny_, nz_, nex, ney, nez)
            a3, a2 = _add_tri(a3, a2, nex, ney, nez, ex, ey, ez)
            a3, a2 = _add_tri(a3, a2, ex, ey, ez, sex, sey, sez)
            a3, a2 = _add_tri(a3, a2, sex, sey, sez, sx, sy, sz)
            a3, a2 = _add_tri(a3, a2, sx, sy, sz, swx, swy, swz)
            a3, a2 = _add_tri(a3, a2, swx, swy, swz, wx, wy, wz)
            a3, a2 = _add_tri(a3, a2, wx, wy, wz, nwx, nwy, nwz)
            a3, a2 = _add_tri(a3, a2, nwx, nwy, nwz, nx_, ny_, nz_)
            good = sok_[j] & (a2 > 0.0)
            v = a3 / a2 if good else np.float32(0.0)
            good = good & math.isfinite(v)
            out_[j] = v if good else np.float32(0.0)
            vok_[j] = good


@njit(**_INLINE)
def _ci_term(x0, y0, xn, yn, vx, vy):
    """Angle between the neighbour's downslope direction v and the direction neighbour→centre.

    Float32 arithmetic (the fields are float32): the angle to about 2e-6 rad.
    """
    ex = np.float32(x0 - xn)
    ey = np.float32(y0 - yn)
    vx = np.float32(vx)
    vy = np.float32(vy)
    return _atan2_pos32(abs(vx * ey - vy * ex), vx * ex + vy * ey)


@njit(**_INLINE)
def _has(ux, uy, j):
    """1 where the point has a slope azimuth (|u| = 1), 0 where flat (u = 0); float32."""
    return np.float32(1.0) if ux[j] * ux[j] + uy[j] * uy[j] > np.float32(0.5) else np.float32(0.0)


@njit(**_JIT32)
def azimuth(
    x, y, ux, uy, dok, k, want_div, want_conv, want_hom, div, div_ok, conv, conv_ok, hom, hom_ok
):
    """Slope-azimuth divergence, convergence and homogeneity in one pass over the image.

    All three need the gradients of the 9 stencil points (``dok``). Flat points (``u = 0``) are
    skipped by the convergence and count as zero vectors in the homogeneity; the divergence is
    invalid if one is flat. Interior only, outputs zeroed; the unwanted ones are not written.
    """
    H, W = ux.shape
    scale = np.float32(200.0 / math.pi)
    for i in range(k, H - k):
        xa, xb, xc = x[i - k], x[i], x[i + k]
        ya, yb, yc = y[i - k], y[i], y[i + k]
        uxa, uxb, uxc = ux[i - k], ux[i], ux[i + k]
        uya, uyb, uyc = uy[i - k], uy[i], uy[i + k]
        da, db, dc = dok[i - k], dok[i], dok[i + k]
        if want_conv:
            conv_, conv_ok_ = conv[i], conv_ok[i]
            for jj in range(W - 2 * k):
                jm, j, jp = _cols(jj, k)
                okn = _and9(da, db, dc, jm, j, jp)
                cnt = (
                    (_has(uxa, uya, jm) + _has(uxa, uya, j) + _has(uxa, uya, jp))
                    + (_has(uxb, uyb, jm) + _has(uxb, uyb, jp))
                    + (_has(uxc, uyc, jm) + _has(uxc, uyc, j) + _has(uxc, uyc, jp))
                )
                x0 = xb[j]
                y0 = yb[j]
                acc = _ci_term(x0, y0, xa[jm], ya[jm], uxa[jm], uya[jm])
                acc += _ci_term(x0, y0, xa[j], ya[j], uxa[j], uya[j])
                acc += _ci_term(x0, y0, xa[jp], ya[jp], uxa[jp], uya[jp])
                acc += _ci_term(x0, y0, xb[jm], yb[jm], uxb[jm], uyb[jm])
                acc += _ci_term(x0, y0, xb[jp], yb[jp], uxb[jp], uyb[jp])
                acc += _ci_term(x0, y0, xc[jm], yc[jm], uxc[jm], uyc[jm])
                acc += _ci_term(x0, y0, xc[j], yc[j], uxc[j], uyc[j])
                acc += _ci_term(x0, y0, xc[jp], yc[jp], uxc[jp], uyc[jp])
                v = (acc / cnt - _HALF_PI32) * scale if cnt > 0.0 else np.float32(0.0)
                conv_[j] = v if okn else np.float32(0.0)
                conv_ok_[j] = okn
        if want_hom:
            hom_, hom_ok_ = hom[i], hom_ok[i]
            for jj in range(W - 2 * k):
                jm, j, jp = _cols(jj, k)
                okn = _and9(da, db, dc, jm, j, jp)
                sx = (uxa[jm] + uxa[j] + uxa[jp] + uxb[jm] + uxb[j]) + (
                    uxb[jp] + uxc[jm] + uxc[j] + uxc[jp]
                )
                sy = (uya[jm] + uya[j] + uya[jp] + uyb[jm] + uyb[j]) + (
                    uyb[jp] + uyc[jm] + uyc[j] + uyc[jp]
                )
                v = math.sqrt(sx * sx + sy * sy) / 9.0
                hom_[j] = v if okn else 0.0
                hom_ok_[j] = okn
        if want_div:
            div_, div_ok_ = div[i], div_ok[i]
            for jj in range(W - 2 * k):
                jm, j, jp = _cols(jj, k)
                okn = _and9(da, db, dc, jm, j, jp)
                cnt9 = (
                    (_has(uxa, uya, jm) + _has(uxa, uya, j) + _has(uxa, uya, jp))
                    + (_has(uxb, uyb, jm) + _has(uxb, uyb, jp))
                    + (_has(uxc, uyc, jm) + _has(uxc, uyc, j) + _has(uxc, uyc, jp))
                )
                cnt9 += _has(uxb, uyb, j)
                b00, b01, b10, b11, det = _jinvn(xa, xb, xc, ya, yb, yc, jm, j, jp)
                uxcol, uxrow = _d1n(uxa, uxb, uxc, jm, j, jp)
                uycol, uyrow = _d1n(uya, uyb, uyc, jm, j, jp)
                v = ((uxcol * b00 + uxrow * b10) + (uycol * b01 + uyrow * b11)) * np.float32(
                    1.0 / 6.0
                )
                good = okn & (cnt9 == 9.0) & math.isfinite(v)
                div_[j] = v if good else 0.0
                div_ok_[j] = good


@njit(**_JIT)
def curvatures(p, q, r, s, t, dok, codes):
    """The curvatures named by ``codes`` (KH … KMEAN) from p q r s t (Florinsky 2017).

    Returns ``values`` float32 (len(codes), H, W) and ``valid`` bool of the same shape.
    """
    H, W = p.shape
    nc = codes.shape[0]
    out = np.zeros((nc, H, W), dtype=np.float32)
    oko = np.zeros((nc, H, W), dtype=np.bool_)
    for c in range(nc):
        code = codes[c]
        sloped_only = not (code == KMEAN or code == KM or code == KMIN or code == KMAX)
        for i in range(H):
            for j in range(W):
                pp = p[i, j]
                qq = q[i, j]
                rr = r[i, j]
                ss = s[i, j]
                tt = t[i, j]
                p2 = pp * pp
                q2 = qq * qq
                g2 = p2 + q2
                w = 1.0 + g2
                sw = math.sqrt(w)
                w32 = w * sw
                mean = -((1.0 + q2) * rr - 2.0 * pp * qq * ss + (1.0 + p2) * tt) / (2.0 * w32)
                gauss = (rr * tt - ss * ss) / (w * w)
                d = mean * mean - gauss
                m = math.sqrt(d) if d > 0.0 else 0.0
                sloped = g2 > FLAT_G2
                gs = g2 if sloped else 1.0
                num_h = q2 * rr - 2.0 * pp * qq * ss + p2 * tt
                kh = -num_h / (gs * sw)
                kv = -(p2 * rr + 2.0 * pp * qq * ss + q2 * tt) / (gs * w32)
                if code == KMEAN:
                    v = mean
                elif code == KM:
                    v = m
                elif code == KMIN:
                    v = mean - m
                elif code == KMAX:
                    v = mean + m
                elif code == KH:
                    v = kh
                elif code == KV:
                    v = kv
                elif code == KP:
                    v = -num_h / (gs * math.sqrt(gs))
                elif code == KE:
                    v = 0.5 * (kv - kh)
                elif code == KHE:
                    v = kh - (mean - m)
                else:
                    v = kv - (mean - m)
                good = dok[i, j] & math.isfinite(v)
                if sloped_only:
                    good = good & sloped
                out[c, i, j] = v if good else 0.0
                oko[c, i, j] = good
    return out, oko


# ---------------------------------------------------------------------------------------------
# Channel kernels (cans.imaging.channels)


@njit(cache=True, nogil=True, error_model="numpy")
def decimate(depth, dmin, dmax, n, dvalid, dd, vd, blur):
    """Depth validity and block means of the depth on the n×n grid, in one pass.

    ``dvalid`` bool (H, W): ``depth > 0`` and ``dmin <= depth <= dmax`` (depth float32, finite,
    >= 0). ``dd`` float32 (hd, wd) the mean depth of each whole block (0 where a pixel of it is
    invalid), ``vd`` bool its validity, ``blur`` float32 (hd, wd, 2) the inputs of the
    mask-normalised smoothing: ``(dd · vd, vd)``. Strict IEEE order (no fast-math): for n = 2
    the sum is ``((a + b) + (c + d)) / 4`` as OpenCV's ``INTER_AREA`` computes it, so the grid is
    the one ``cv2.resize`` gives. Each block row is tested for validity and then averaged while
    its depth rows are still in cache.
    """
    H, W = depth.shape
    hd, wd = dd.shape
    inv = np.float32(1.0 / (n * n))
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for bi in range(hd + 1):
        i0 = bi * n
        i1 = min(i0 + n, H) if bi < hd else H
        for i in range(i0, i1):
            d = depth[i]
            v = dvalid[i]
            for jj in range(W):
                j = np.uint64(jj)
                z = d[j]
                v[j] = (z > zero) & (z >= dmin) & (z <= dmax)
        if bi == hd:
            break
        if n == 2:
            da, db = depth[i0], depth[i0 + 1]
            va, vb = dvalid[i0], dvalid[i0 + 1]
            dd_, vd_, bl = dd[bi], vd[bi], blur[bi]
            for bj in range(wd):
                j0 = np.uint64(2 * bj)
                j1 = np.uint64(2 * bj + 1)
                acc = (da[j0] + da[j1]) + (db[j0] + db[j1])
                ok = va[j0] & va[j1] & vb[j0] & vb[j1]
                z = acc * inv if ok else zero
                dd_[bj] = z
                vd_[bj] = ok
                bl[bj, 0] = z
                bl[bj, 1] = one if ok else zero
        else:
            for bj in range(wd):
                j0 = bj * n
                acc = zero
                ok = True
                for a in range(n):
                    for b in range(n):
                        acc += depth[i0 + a, j0 + b]
                        ok &= dvalid[i0 + a, j0 + b]
                z = acc * inv if ok else zero
                dd[bi, bj] = z
                vd[bi, bj] = ok
                blur[bi, bj, 0] = z
                blur[bi, bj, 1] = one if ok else zero


@njit(**_JIT)
def terrain(blur, vd, dd, xd, yd, tol_scale, x, y, h, tol):
    """The terrain h = −Z over (X, Y) from the smoothed depth ``num/den`` (valid points only).

    ``blur`` float32 (hd, wd, 2): the smoothed ``(depth · valid, valid)``; ``tol = tol_scale · dd``
    (the depth-edge limit per pixel of offset, from the unsmoothed block depth).
    """
    hd, wd = vd.shape
    for i in range(hd):
        y0 = yd[i]
        for j in range(wd):
            den = blur[i, j, 1]
            good = vd[i, j] & (den > np.float32(1e-6))
            z = blur[i, j, 0] / den if good else np.float32(0.0)
            x[i, j] = xd[j] * z
            y[i, j] = y0 * z
            h[i, j] = -z
            tol[i, j] = tol_scale * dd[i, j]


@njit(**_JIT)
def apply_limits(vals, ok, lo, hi, noise):
    """In place: clip to [lo, hi], ``|v| <= noise`` → 0, then 0 where not ``ok``."""
    H, W = vals.shape
    for i in range(H):
        for j in range(W):
            v = min(max(vals[i, j], lo), hi)
            v = v if abs(v) > noise else np.float32(0.0)
            vals[i, j] = v if ok[i, j] else np.float32(0.0)


@njit(**_JIT)
def fill_stack(out, pos, depth, dvalid, rgb, luv, xn, yn, gis, rowmap, colmap, rowin, colin):
    """Write every channel of a frame straight into the (H, W, C) float32 stack ``out``.

    ``pos[0..8]``: the stack positions of X Y Z R G B L u v (−1 = not asked for); ``pos[9 + g]``
    the position of the GIS plane ``gis[g]`` (float32 (G, hd, wd), 0 where invalid).
    Full-resolution pixel (i, j) reads ``gis[g, rowmap[i], colmap[j]]``; it is 0 where the depth
    is invalid or the pixel is in no whole block (``rowin[i] & colin[j]`` False). The columns
    are unsigned (no negative-index wraparound in the inner loop).
    """
    H, W, C = out.shape
    has = np.empty(9, dtype=np.bool_)
    at = np.empty(9, dtype=np.uint64)
    for c in range(9):
        has[c] = pos[c] >= 0
        at[c] = np.uint64(max(pos[c], 0))
    hx, hy, hz, hr, hg, hb, hl, hu, hv = has
    px, py, pz, pr, pg, pb, pl, pu, pv = at
    G = gis.shape[0]
    zero = np.float32(0.0)
    u0 = np.uint64(0)
    u1 = np.uint64(1)
    u2 = np.uint64(2)
    for i in range(H):
        y0 = yn[i]
        bi = rowmap[i]
        rin = rowin[i]
        o = out[i]
        d = depth[i]
        dv = dvalid[i]
        c = rgb[i] if rgb.shape[0] > 1 else rgb[0]
        lu = luv[i] if luv.shape[0] > 1 else luv[0]
        for jj in range(W):
            j = np.uint64(jj)
            ok = dv[j]
            z = d[j] if ok else zero
            if hx:
                o[j, px] = z * xn[j]
            if hy:
                o[j, py] = z * y0
            if hz:
                o[j, pz] = z
            if hr:
                o[j, pr] = c[j, u0]
            if hg:
                o[j, pg] = c[j, u1]
            if hb:
                o[j, pb] = c[j, u2]
            if hl:
                o[j, pl] = lu[j, u0]
            if hu:
                o[j, pu] = lu[j, u1]
            if hv:
                o[j, pv] = lu[j, u2]
            okg = ok & rin & colin[j]
            bj = colmap[j]
            for g in range(G):
                o[j, np.uint64(pos[9 + g])] = gis[g, bi, bj] if okg else zero


@njit(**_INLINE)
def _base9(o, j, d, dv, c, lu, xj, y0):
    """X Y Z R G B L u v of pixel j of one row at positions 0..8; returns its depth validity."""
    zero = np.float32(0.0)
    ok = dv[j]
    z = d[j] if ok else zero
    o[j, 0] = z * xj
    o[j, 1] = z * y0
    o[j, 2] = z
    o[j, 3] = c[j, np.uint64(0)]
    o[j, 4] = c[j, np.uint64(1)]
    o[j, 5] = c[j, np.uint64(2)]
    o[j, 6] = lu[j, np.uint64(0)]
    o[j, 7] = lu[j, np.uint64(1)]
    o[j, 8] = lu[j, np.uint64(2)]
    return ok


@njit(**_JIT)
def fill_stack_canonical(out, depth, dvalid, rgb, luv, xn, yn, gis, rowmap, colmap, rowin, colin):
    """:func:`fill_stack` for the stack ``X Y Z R G B L u v`` then 4 GIS planes in order.

    The pipeline's default stack (Table III.4's four GIS metrics). The constant positions let
    LLVM schedule the 13 stores of a pixel without position lookups or guards, and the pixels
    outside every whole block (the last rows and columns) get their own loop: about 30 %
    faster than the general kernel.
    """
    H, W, C = out.shape
    zero = np.float32(0.0)
    zrow = np.zeros(gis.shape[2], dtype=np.float32)
    win = 0
    for j in range(W):
        win += 1 if colin[j] else 0
    for i in range(H):
        y0 = yn[i]
        bi = rowmap[i]
        rin = rowin[i]
        o = out[i]
        d = depth[i]
        dv = dvalid[i]
        c = rgb[i]
        lu = luv[i]
        g0 = gis[0, bi] if rin else zrow
        g1 = gis[1, bi] if rin else zrow
        g2 = gis[2, bi] if rin else zrow
        g3 = gis[3, bi] if rin else zrow
        for jj in range(win):
            j = np.uint64(jj)
            ok = _base9(o, j, d, dv, c, lu, xn[j], y0)
            bj = colmap[j]
            o[j, 9] = g0[bj] if ok else zero
            o[j, 10] = g1[bj] if ok else zero
            o[j, 11] = g2[bj] if ok else zero
            o[j, 12] = g3[bj] if ok else zero
        for jj in range(win, W):
            j = np.uint64(jj)
            _base9(o, j, d, dv, c, lu, xn[j], y0)
            o[j, 9] = zero
            o[j, 10] = zero
            o[j, 11] = zero
            o[j, 12] = zero


@njit(**_JIT)
def upsample_mask(okd, dvalid, rowmap, colmap, rowin, colin, out):
    """Full-resolution mask of one GIS plane: ``okd[rowmap[i], colmap[j]]``, the pixel in a
    whole block (``rowin[i] & colin[j]``) and its depth valid."""
    H, W = out.shape
    for i in range(H):
        bi = rowmap[i]
        rin = rowin[i]
        o = out[i]
        dv = dvalid[i]
        od = okd[bi]
        for jj in range(W):
            j = np.uint64(jj)
            o[j] = od[colmap[j]] & dv[j] & rin & colin[j]
