"""Numba kernels of the graph segmentation (Felzenszwalb & Huttenlocher 2004, thesis eqs. 3.16–3.19).

Private: :func:`cans.imaging.segmentation.segment` validates the input and calls these. Layout:
channel-major float32 stacks ``(C, H, W)``, edge weights ``(D, H, W)`` for the first D forward
neighbours of every pixel (right, down, down-right, down-left): D = 4 with the four backward
ones of the neighbours gives the 8-connected grid, D = 2 (right, down) the 4-connected one. The
kernels take D from the shape of the weight array.

Speed notes (what is exact and what is not):

- :func:`graph_weights` streams the rows once: usable mask, the 2r + 1-tap Gaussian along rows
  and columns (mask-normalised, exact division), and the weights of row i as soon as the smoothed
  rows i and i + 1 exist, so no (C, H, W) stack is written. Equal to ``prepare_stack`` + cv2
  smoothing + :func:`edge_weights` to float32 rounding (summation order); bit for bit at σ = 0.
- The weights are computed in row loops that LLVM vectorises (``error_model="numpy"`` drops the
  division-by-zero checks that would prevent it). The sigmoid needs one exponential per channel
  and edge; it is evaluated as ``2**y`` with ``y`` split into an integer part (written into the
  float's exponent bits) and a fraction in [-0.5, 0.5) (a degree-5 polynomial, relative error
  2.5e-7 in float32, a few float32 ulps), so it vectorises too; each sigmoid term is then within
  1e-7 of float64.
- Sorting, two variants. :func:`sorted_edges` (exact): an LSD radix sort on the bit patterns of
  the non-negative float32 weights, two passes of 16 bits with weight and id packed in one 8-byte
  word; identical to a stable sort of the float32 values. :func:`sorted_edges_quantised` (the
  default): one counting pass on a 17-bit logarithmic key (weights within 2**-13 of each other
  may share a key and then keep their generation order): one pass instead of two (the
  figures are in docs/segmentation.md).
- :func:`fh_segment_work`: quick-find with union by size and a branch-free block filter that
  drops the edges already inside one component (two loads, no find loop); the second (min-size)
  pass visits only the edges the first rejected; its state lives in the spent weight image,
  component id and member-list link of a pixel side by side (one cache line per relabelled
  member rather than two arrays; the same labels).
  Labels equal a plain sequential union-find over the same order.
- Fast-math: the weight loops use it; the mask, the finiteness test (on bit patterns) and the
  normalising division do not, and the sort key is computed without it, so counting and
  scattering agree bit for bit. All kernels release the GIL (``nogil``).
"""

from __future__ import annotations

import numpy as np
from numba import float32, int32, njit, uint32, uint64

__all__ = [
    "DIRS",
    "edge_weights",
    "fh_segment",
    "fh_segment_work",
    "graph_weights",
    "quantised_keys_scale",
    "sorted_edges_quantised",
    "sorted_edges",
    "unpack_edges",
]

#: Forward neighbour offsets (drow, dcol): right, down, down-right, down-left.
DIRS = ((0, 1), (1, 0), (1, 1), (1, -1))

_LOG2E = float32(1.4426950408889634)
_OPTS = {
    "cache": True,
    "fastmath": True,
    "error_model": "numpy",
    "boundscheck": False,
    "nogil": True,
}


#: graph_weights: no fast-math flags that assume finite values or allow approximate division
#: (the mask normalisation divides exactly, as the separate smoothing did).
_OPTS_EXACT = {**_OPTS, "fastmath": {"nsz", "contract"}}


@njit(**_OPTS)
def _row_abs(a, b, out, wk):  # pragma: no cover - compiled
    for t in range(out.shape[0]):
        out[t] += wk * abs(a[t] - b[t])


@njit(**_OPTS)
def _row_sigmoid(a, b, out, buf_f, buf_i, ln_a, neg_om, c, cz, lc, wk):  # pragma: no cover
    # S(d) = C / (1 + A exp(-Omega d)) - C Z with d = min(|a - b|, L) and exp(ln A - Omega d)
    # evaluated as 2**y, y = (ln A - Omega d) log2(e), split into round(y) and a fraction.
    m = out.shape[0]
    for t in range(m):
        d = min(abs(a[t] - b[t]), lc)
        y = (ln_a + neg_om * d) * _LOG2E
        y = max(min(y, float32(125.0)), float32(-125.0))
        n = np.floor(y + float32(0.5))
        f = y - n
        # degree-5 fit of 2**f on [-0.5, 0.5] (Chebyshev nodes): relative error 2.5e-7
        p = float32(1.0000001) + f * (
            float32(0.6931472)
            + f
            * (
                float32(0.24022107)
                + f * (float32(0.05550327) + f * (float32(0.009676047) + f * float32(0.0013400442)))
            )
        )
        buf_f[t] = p
        buf_i[m + t] = (int32(n) + int32(127)) << int32(23)
    for t in range(m):
        e = buf_f[t] * buf_f[m + t]
        # S >= 0 (S(0) = 0, increasing); rounding must not make a weight negative (= dropped)
        out[t] += wk * max(c / (float32(1.0) + e) - cz, float32(0.0))


@njit(**_OPTS)
def _row_mask(va, vb, out):  # pragma: no cover - compiled
    for t in range(out.shape[0]):
        if not (va[t] and vb[t]):
            out[t] = -1.0


@njit(**_OPTS)
def edge_weights(chm, wts, sigmoid, ln_a, neg_om, cs, czs, lcs, valid, out):  # pragma: no cover
    """Fill ``out[d, i, j]`` with the weight of the edge from (i, j) to its d-th forward neighbour.

    ``out`` is (D, H, W): D = 4 directions (8-connected grid) or 2 (right and down: 4-connected).

    ``sigmoid[k]`` selects eq. 3.19 for channel k (parameters ``ln_a`` = ln(P) + Omega L / 2,
    ``neg_om`` = -Omega, ``cs`` = C, ``czs`` = C Z, ``lcs`` = L, the clamp) or the absolute
    difference of eq. 3.17. Edges that leave the image or touch a pixel where ``valid`` is false
    get -1.
    """
    nc, h, w = chm.shape
    out[:] = -1.0
    cf = chm.ravel()
    of = out.ravel()
    vf = valid.ravel()
    buf_i = np.empty(2 * w, dtype=np.int32)
    buf_f = buf_i.view(np.float32)
    for d in range(out.shape[0]):
        di = DIRS[d][0]
        dj = DIRS[d][1]
        j0 = max(0, -dj)
        m = w - abs(dj)
        for i in range(h - di):
            o0 = (d * h + i) * w + j0
            of[o0 : o0 + m] = 0.0
        for k in range(nc):
            wk = wts[k]
            if wk == 0.0:
                continue
            for i in range(h - di):
                a0 = (k * h + i) * w + j0
                b0 = (k * h + i + di) * w + j0 + dj
                o0 = (d * h + i) * w + j0
                a = cf[a0 : a0 + m]
                b = cf[b0 : b0 + m]
                o = of[o0 : o0 + m]
                if sigmoid[k]:
                    _row_sigmoid(
                        a, b, o, buf_f, buf_i, ln_a[k], neg_om[k], cs[k], czs[k], lcs[k], wk
                    )
                else:
                    _row_abs(a, b, o, wk)
        for i in range(h - di):
            a0 = i * w + j0
            b0 = (i + di) * w + j0 + dj
            o0 = (d * h + i) * w + j0
            _row_mask(vf[a0 : a0 + m], vf[b0 : b0 + m], of[o0 : o0 + m])


#: Bit patterns below this are non-negative finite float32 values (sign bit clear, not inf/NaN).
_FINITE_POS = uint32(0x7F800000)


@njit(**_OPTS_EXACT)
def _reflect(j, n):  # pragma: no cover - compiled
    # index of a reflected border ("fedcba|abcdef|fedcba"), repeated for tiny images
    while j < 0 or j >= n:
        j = -j - 1 if j < 0 else 2 * n - j - 1
    return j


@njit(**_OPTS_EXACT)
def _prepare_row(arr, bits, idx, valid, big, i, use, prow, r):  # pragma: no cover - compiled
    # channels idx of row i into prow[:, r:r + w] (unusable pixels 0), the usable mask into
    # prow[nc] (1 / 0) and use[i]; then the reflected borders of width r. Finiteness is tested
    # on the bit patterns (``bits`` is ``arr`` viewed as uint32: exponent not all ones), which
    # fastmath cannot assume away.
    _, w, _ = arr.shape
    nc = idx.shape[0]
    for j in range(w):
        ok = valid[i, j]
        if ok:
            for t in range(nc):
                if (bits[i, j, idx[t]] & uint32(0x7F800000)) == uint32(0x7F800000):
                    ok = False
                    break
        use[i, j] = ok
        if ok:
            for t in range(nc):
                prow[t, r + j] = min(max(arr[i, j, idx[t]], -big), big)
            prow[nc, r + j] = float32(1.0)
        else:
            for t in range(nc + 1):
                prow[t, r + j] = float32(0.0)
    for c in range(nc + 1):
        for jj in range(-r, 0):
            prow[c, r + jj] = prow[c, r + _reflect(jj, w)]
        for jj in range(w, w + r):
            prow[c, r + jj] = prow[c, r + _reflect(jj, w)]


#: Quantised sort keys: the float32 bit pattern of ``w * scale + 2**-13`` shifted right by 10
#: (8 exponent bits, 13 mantissa bits), minus that of 2**-13, covers [0, 8) in 17 bits.
_Q_SHIFT = 10
_Q_BITS = 17
_Q_BUCKETS = 1 << _Q_BITS
_Q_BASE = int32(114 << 13)
_Q_OFFSET = float32(2.0**-13)


@njit(cache=True, nogil=True, boundscheck=False, error_model="numpy")
def _qkey(v, scale):  # pragma: no cover - compiled
    # no fast-math: the counting and the scattering pass must compute the same key bit for bit
    x = np.float32(v * scale + _Q_OFFSET)
    k = (np.int32(np.uint32(x.view(np.uint32))) >> int32(_Q_SHIFT)) - _Q_BASE
    return min(max(k, int32(0)), int32(_Q_BUCKETS - 1))


@njit(**_OPTS_EXACT)
def graph_weights(
    arr, idx, valid, big, taps, wts, sigmoid, ln_a, neg_om, cs, czs, lcs, out
):  # pragma: no cover - compiled
    """Usable mask, smoothing and edge weights in one streaming pass over the rows.

    Does what ``prepare_stack``, a mask-normalised Gaussian smoothing and :func:`edge_weights`
    do one after the other, without the intermediate (C, H, W) stacks: ``arr`` (H, W, C') is the
    channel stack, ``idx`` the channels used, a pixel is usable where ``valid`` is true and every
    used channel is finite (values clipped to +-``big``, 0 where unusable). ``taps`` (2r + 1,) is
    the normalised 1-D Gaussian; each channel is convolved with it along rows, then columns
    (reflected borders, ``BORDER_REFLECT``), as is the usable mask, and the smoothed channels are
    divided by the smoothed mask on usable pixels (``smooth(M * use) / smooth(use)``). Rows are
    produced into a ring of 2r + 1 horizontally smoothed rows and two smoothed rows, which stay
    in cache; the weights of row i are computed as soon as the smoothed rows i and i + 1 exist
    (parameters and the -1 convention as in :func:`edge_weights`) into ``out`` (D, H, W), D = 4
    (8-connected) or 2 (4-connected: right and down only).
    Returns ``(use, n, wmax)``: the usable mask (H, W), the number of usable edges with a
    finite weight and the largest weight (0 if none; inf if a weight overflowed). ``arr`` must
    be C-contiguous.
    """
    h, w, _ = arr.shape
    nd = out.shape[0]
    nc = idx.shape[0]
    nt = taps.shape[0]
    r = (nt - 1) // 2
    ring = nt if h >= nt else h
    use = np.empty((h, w), dtype=np.bool_)
    prow = np.empty((nc + 1, w + 2 * r), dtype=np.float32)
    hbuf = np.empty((ring, nc + 1, w), dtype=np.float32)
    sbuf = np.empty((2, nc + 1, w), dtype=np.float32)
    buf_i = np.empty(2 * w, dtype=np.int32)
    buf_f = buf_i.view(np.float32)
    bits = arr.view(np.uint32)
    tiny = float32(1e-12)
    n_edges = 0
    wmax = float32(0.0)
    nin = 0
    for i in range(h + 1):
        if i < h:
            while nin <= min(i + r, h - 1):
                _prepare_row(arr, bits, idx, valid, big, nin, use, prow, r)
                hb = hbuf[nin % ring]
                for c in range(nc + 1):
                    hr = hb[c]
                    src = prow[c]
                    g = taps[0]
                    for j in range(w):
                        hr[j] = g * src[j]
                    for t in range(1, nt):
                        g = taps[t]
                        for j in range(w):
                            hr[j] += g * src[j + t]
                nin += 1
            sb = sbuf[i % 2]
            for c in range(nc + 1):
                dst = sb[c]
                src = hbuf[_reflect(i - r, h) % ring, c]
                g = taps[0]
                for j in range(w):
                    dst[j] = g * src[j]
                for t in range(1, nt):
                    src = hbuf[_reflect(i - r + t, h) % ring, c]
                    g = taps[t]
                    for j in range(w):
                        dst[j] += g * src[j]
            den = sb[nc]
            ui = use[i]
            for j in range(w):
                if not (ui[j] and den[j] > tiny):
                    den[j] = np.inf  # x / inf = 0 for the finite smoothed values
            for c in range(nc):
                row = sb[c]
                for j in range(w):
                    row[j] = row[j] / den[j]
        if i == 0:
            continue
        ia = i - 1
        a_rows = sbuf[ia % 2]
        b_rows = sbuf[i % 2]
        ua = use[ia]
        for d in range(nd):
            di = DIRS[d][0]
            dj = DIRS[d][1]
            orow = out[d, ia]
            if di == 1 and i == h:
                orow[:] = -1.0
                continue
            j0 = max(0, -dj)
            m = w - abs(dj)
            o = orow[j0 : j0 + m]
            o[:] = 0.0
            src_b = a_rows if di == 0 else b_rows
            for k in range(nc):
                wk = wts[k]
                if wk == 0.0:
                    continue
                ra = a_rows[k, j0 : j0 + m]
                rb = src_b[k, j0 + dj : j0 + dj + m]
                if sigmoid[k]:
                    _row_sigmoid(
                        ra, rb, o, buf_f, buf_i, ln_a[k], neg_om[k], cs[k], czs[k], lcs[k], wk
                    )
                else:
                    _row_abs(ra, rb, o, wk)
            ub = ua if di == 0 else use[i]
            _row_mask(ua[j0 : j0 + m], ub[j0 + dj : j0 + dj + m], o)
            if dj == 1:
                orow[w - 1] = -1.0
            elif dj == -1:
                orow[0] = -1.0
            ob = o.view(np.uint32)
            ne_row = 0
            for t in range(m):
                ne_row += ob[t] < _FINITE_POS
                wmax = max(wmax, o[t])
            n_edges += ne_row
    return use, n_edges, wmax


@njit(**_OPTS)
def _count_row(o, hist, stats):  # pragma: no cover - compiled
    # radix histograms of the usable weights in o; stats = [n, lowest high half, highest]
    bits = o.view(np.uint32)
    n = 0
    lo_hi = uint32(65535)
    hi_hi = uint32(0)
    h0 = hist[0]
    h1 = hist[1]
    for t in range(bits.shape[0]):
        v = bits[t]
        if v < _FINITE_POS:
            h0[v & uint32(65535)] += 1
            hi = v >> uint32(16)
            h1[hi] += 1
            n += 1
            lo_hi = min(lo_hi, hi)
            hi_hi = max(hi_hi, hi)
    stats[0] += n
    stats[1] = min(stats[1], np.int64(lo_hi))
    stats[2] = max(stats[2], np.int64(hi_hi))


@njit(**_OPTS)
def _radix_histograms(weights):  # pragma: no cover - compiled
    hist = np.zeros((2, 65536), dtype=np.int32)
    stats = np.zeros(3, dtype=np.int64)
    stats[1] = 65535
    _count_row(weights.ravel(), hist, stats)
    return hist, stats


@njit(**_OPTS)
def _sort_counted(weights, hist, stats):  # pragma: no cover - compiled
    # the scatter passes of sorted_edges; hist is turned into bucket offsets
    nd, h, w = weights.shape
    npx = h * w
    bits = weights.ravel().view(np.uint32)
    n = stats[0]
    for p in range(2):
        total = 0
        for b in range(65536):
            c = hist[p, b]
            hist[p, b] = total
            total += c
    a1 = np.empty(n, dtype=np.uint64)
    pos = hist[0]
    for d in range(nd):
        base = d * npx
        for p in range(npx):
            v = bits[base + p]
            if v < _FINITE_POS:
                b = v & uint32(65535)
                dst = pos[b]
                pos[b] = dst + 1
                a1[dst] = (uint64(v) << uint64(32)) | uint64(4 * p + d)
    if n == 0 or stats[1] == stats[2]:
        return a1  # one distinct high half: already sorted
    a2 = np.empty_like(a1)
    pos = hist[1]
    for t in range(n):
        x = a1[t]
        b = x >> uint64(48)
        dst = pos[b]
        pos[b] = dst + 1
        a2[dst] = x
    return a2


@njit(**_OPTS)
def sorted_edges(weights):  # pragma: no cover - compiled
    """Edges with a weight >= 0, sorted by weight, packed as uint64 ``bits(weight) << 32 | id``.

    ``id = 4 * pixel + d``. Edges are generated by direction d (right, down, down-right,
    down-left), then in raster order of their first pixel; the sort is a stable LSD radix sort on
    the bit patterns of the (non-negative) float32 weights, which order like the values, in two
    counting passes of 16 bits: the first scatters straight from the weight image, the second
    (skipped when all high halves agree) from the first's output. Weight and id travel as one
    8-byte word, so each scatter has one random write stream instead of two. The order equals
    ``np.argsort(keys, kind="stable")`` of that edge list. Negative (edges leaving the image or
    touching an invalid pixel), NaN and infinite weights are dropped.
    """
    hist, stats = _radix_histograms(weights)
    return _sort_counted(weights, hist, stats)


@njit(**_OPTS)
def quantised_keys_scale(wmax):  # pragma: no cover - compiled
    """Scale that maps weights in [0, wmax] into [0, 8) for :func:`_qkey`."""
    return float32(7.99 / wmax) if wmax > 0 and wmax < np.inf else float32(1.0)


@njit(**_OPTS)
def sorted_edges_quantised(weights, scale):  # pragma: no cover - compiled
    """Edges with a weight >= 0 packed as in :func:`sorted_edges`, ordered by a 17-bit key.

    The key is the weight quantised on a logarithmic scale: ``x = w * scale + 2**-13`` (``scale``
    from :func:`quantised_keys_scale` puts the largest weight just below 8) keeps its exponent and
    the top 13 bits of its mantissa, so keys order like the weights and two weights share a key
    only when they differ by less than 2**-13 of their value (relative 1.2e-4), or, below
    ``2**-13 / scale``, by less than ``2**-26 / scale``; weights beyond ``8 / scale`` share the
    last key. One counting pass and one stable scatter (2**17 buckets) from the weight image:
    edges with equal keys stay in generation order (direction, then raster order). The exact
    float weight travels in the packed word. The order equals ``np.argsort(keys, kind="stable")``
    of the edge list in generation order. NaN, infinite and negative weights are dropped.
    """
    nd, h, w = weights.shape
    npx = h * w
    wf = weights.ravel()
    bits = wf.view(np.uint32)
    pos = np.zeros(_Q_BUCKETS, dtype=np.int32)
    n = 0
    for t in range(nd * npx):
        if bits[t] < _FINITE_POS:
            pos[_qkey(wf[t], scale)] += 1
            n += 1
    total = 0
    for b in range(_Q_BUCKETS):
        c = pos[b]
        pos[b] = total
        total += c
    out = np.empty(n, dtype=np.uint64)
    for d in range(nd):
        base = d * npx
        for p in range(npx):
            v = bits[base + p]
            if v < _FINITE_POS:
                k = _qkey(wf[base + p], scale)
                dst = pos[k]
                pos[k] = dst + 1
                out[dst] = (uint64(v) << uint64(32)) | uint64(4 * p + d)
    return out


@njit(**_OPTS)
def unpack_edges(edges):  # pragma: no cover - compiled
    """Split packed edges into float32 weights and int32 ids."""
    n = edges.shape[0]
    keys = np.empty(n, dtype=np.uint32)
    ids = np.empty(n, dtype=np.int32)
    for t in range(n):
        keys[t] = uint32(edges[t] >> uint64(32))
        ids[t] = int32(edges[t] & uint64(0xFFFFFFFF))
    return keys.view(np.float32), ids


#: Candidate edges examined per block by the branch-free filter of :func:`fh_segment`.
_BLOCK = 64


@njit(**_OPTS, inline="always")
def _join(comp, nxt, size, a, b):  # pragma: no cover - compiled
    # union by size; the smaller component's members (a circular list through nxt) are relabelled
    sa = size[a]
    sb = size[b]
    if sa < sb:
        a, b = b, a
        sb = sa
    comp[b] = a
    if sb > 1:
        m = nxt[b]
        while m != b:
            comp[m] = a
            m = nxt[m]
    t = nxt[a]
    nxt[a] = nxt[b]
    nxt[b] = t
    s = size[a] + size[b]
    size[a] = s
    return a, s


@njit(**_OPTS)
def fh_segment(edges, valid, k, min_size):  # pragma: no cover - compiled
    """:func:`fh_segment_work` with its own work space."""
    h, w = valid.shape
    return fh_segment_work(edges, valid, k, min_size, np.empty(4 * h * w, dtype=np.int32))


@njit(**_OPTS)
def fh_segment_work(edges, valid, k, min_size, work):  # pragma: no cover - compiled
    """Felzenszwalb–Huttenlocher merging over sorted packed edges; returns int32 labels (H, W).

    Two components C1, C2 joined by an edge of weight w merge when
    ``w <= min(Int(C1) + k/|C1|, Int(C2) + k/|C2|)`` (Int = largest weight of the component's
    minimum spanning tree, which is the weight of the last edge that merged it, since edges
    arrive in increasing order). A second pass over the same order then merges every pair in
    which a component is smaller than ``min_size``. Labels are 0..n-1 in raster order of first
    appearance; invalid pixels get -1. **Overwrites** ``edges`` (the rejected edges are compacted
    to its front for the second pass) and ``work``, any C-contiguous array of at least
    ``16 H W`` bytes (the union-find state lives in it; the segmentation passes the spent weight
    image, so no fresh memory has to be paged in).

    Components are kept by "quick-find" with union by size (every pixel stores its component
    id, the smaller side is relabelled through a circular member list: O(n log n) relabels in
    all), so "same component?" is two loads. Edges are taken in blocks of ``_BLOCK``: a
    branch-free pass keeps those whose endpoints had different ids at the start of the block
    (ids only ever merge, so an edge found internal stays internal and may be skipped; the kept
    ones are tested again before use), then the kept ones are merged in order. This gives the
    same result as a plain sequential union-find. Only edges rejected by the first pass can
    merge in the second (the others are internal by then), so the second pass visits only them.
    """
    h, w = valid.shape
    npx = h * w
    offs = np.empty(4, dtype=np.int64)
    for d in range(4):
        offs[d] = DIRS[d][0] * w + DIRS[d][1]
    kk = float32(k)
    ws = work.ravel().view(np.int32)
    # comp and nxt interleaved: relabelling walks nxt and writes comp of the same pixel, one
    # cache line per member instead of two
    comp = ws[0 : 2 * npx : 2]
    nxt = ws[1 : 2 * npx : 2]
    rec = ws[2 * npx : 4 * npx]  # per component id: |C| and Int(C) + k/|C| side by side
    size = rec[0::2]
    thr = rec.view(np.float32)[1::2]
    for p in range(npx):
        comp[p] = p
        nxt[p] = p
        size[p] = 1
        thr[p] = kk
    cand = np.empty(_BLOCK, dtype=np.uint64)
    ne = edges.shape[0]
    nrej = 0
    for e0 in range(0, ne, _BLOCK):
        e1 = min(ne, e0 + _BLOCK)
        nc = 0
        for e in range(e0, e1):
            x = edges[e]
            eid = int32(x & uint64(0xFFFFFFFF))
            p = eid >> 2
            cand[nc] = x
            nc += comp[p] != comp[p + offs[eid & 3]]
        for c in range(nc):
            x = cand[c]
            eid = int32(x & uint64(0xFFFFFFFF))
            p = eid >> 2
            a = comp[p]
            b = comp[p + offs[eid & 3]]
            if a == b:
                continue
            wt = np.uint32(x >> uint64(32)).view(np.float32)
            if wt <= thr[a] and wt <= thr[b]:
                r, s = _join(comp, nxt, size, a, b)
                thr[r] = wt + kk / float32(s)
            else:
                edges[nrej] = x  # nrej <= the index of x: no edge still to come is overwritten
                nrej += 1
    if min_size > 1:
        for e in range(nrej):
            eid = int32(edges[e] & uint64(0xFFFFFFFF))
            p = eid >> 2
            a = comp[p]
            b = comp[p + offs[eid & 3]]
            if a != b and (size[a] < min_size or size[b] < min_size):
                _join(comp, nxt, size, a, b)
    labels = np.empty(npx, dtype=np.int32)
    lab_of = size  # reused: > 0 while a component has no label, -1 - label afterwards
    vflat = valid.ravel()
    n = 0
    for p in range(npx):
        if not vflat[p]:
            labels[p] = -1
            continue
        r = comp[p]
        v = lab_of[r]
        if v > 0:
            lab_of[r] = -1 - n
            labels[p] = n
            n += 1
        else:
            labels[p] = -1 - v
    return labels.reshape(h, w)
