"""Numba kernels on label maps: thinning, filling, relabelling, region adjacency and statistics.

Private helpers of :mod:`cans.imaging.segmentation`. Label maps are int32 (H, W) with -1 for
"no label".
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "adjacent_pairs",
    "normalise_smoothed",
    "prepare_stack",
    "fill_from_neighbours",
    "region_means",
    "relabel_raster",
    "zhang_suen",
]


@njit(cache=True, nogil=True)
def zhang_suen(mask):  # pragma: no cover - compiled
    """Thin a binary image to one-pixel-wide lines by Zhang & Suen's two-subiteration method.

    T. Y. Zhang and C. Y. Suen, "A fast parallel algorithm for thinning digital patterns",
    Communications of the ACM 27(3), 236-239, 1984. With the neighbours of P1 named
    P2 (north), P3 (north-east), ..., P9 (north-west) clockwise, ``B`` the number of foreground
    neighbours and ``A`` the number of 0 -> 1 transitions in the sequence P2, P3, ..., P9, P2, a
    foreground pixel is deleted in the first subiteration when 2 <= B <= 6, A = 1,
    P2 P4 P6 = 0 and P4 P6 P8 = 0, and in the second when 2 <= B <= 6, A = 1, P2 P4 P8 = 0 and
    P2 P6 P8 = 0; deletions of a subiteration are applied together; the two alternate until
    neither deletes anything. Pixels outside the image count as background. Only pixels still
    in the foreground are visited, so the cost is the area times the half-thickness.
    """
    h, w = mask.shape
    img = np.zeros((h + 2, w + 2), dtype=np.uint8)
    n = 0
    for i in range(h):
        for j in range(w):
            if mask[i, j]:
                img[i + 1, j + 1] = 1
                n += 1
    pts = np.empty(n, dtype=np.int64)
    n = 0
    for i in range(h):
        for j in range(w):
            if mask[i, j]:
                pts[n] = (i + 1) * (w + 2) + (j + 1)
                n += 1
    flat = img.ravel()
    W2 = w + 2
    # neighbour offsets P2..P9 (clockwise from north)
    off = np.array([-W2, -W2 + 1, 1, W2 + 1, W2, W2 - 1, -1, -W2 - 1], dtype=np.int64)
    dele = np.empty(n, dtype=np.int64)
    nb = np.empty(8, dtype=np.uint8)
    changed = True
    while changed:
        changed = False
        for step in range(2):
            nd = 0
            for t in range(n):
                p = pts[t]
                if flat[p] == 0:
                    continue
                b = 0
                for s in range(8):
                    nb[s] = flat[p + off[s]]
                    b += nb[s]
                if b < 2 or b > 6:
                    continue
                a = 0
                for s in range(8):
                    if nb[s] == 0 and nb[(s + 1) % 8] == 1:
                        a += 1
                if a != 1:
                    continue
                # nb[0]=P2, nb[2]=P4, nb[4]=P6, nb[6]=P8
                if step == 0:
                    if nb[0] * nb[2] * nb[4] != 0 or nb[2] * nb[4] * nb[6] != 0:
                        continue
                else:
                    if nb[0] * nb[2] * nb[6] != 0 or nb[0] * nb[4] * nb[6] != 0:
                        continue
                dele[nd] = p
                nd += 1
            for t in range(nd):
                flat[dele[t]] = 0
            if nd > 0:
                changed = True
        # keep only the foreground pixels for the next round
        m = 0
        for t in range(n):
            if flat[pts[t]] != 0:
                pts[m] = pts[t]
                m += 1
        n = m
    return img[1:-1, 1:-1].astype(np.bool_)


@njit(cache=True, nogil=True)
def fill_from_neighbours(labels, fillable):  # pragma: no cover - compiled
    """Give every ``fillable`` pixel without a label the label of the nearest labelled pixel.

    Breadth-first from all labelled pixels at once over the 4-neighbourhood, in raster order,
    so the result is deterministic ("nearest" in the city-block sense, ties to the earlier seed).
    Pixels that no labelled pixel reaches through fillable pixels keep -1. Returns a new map.
    """
    h, w = labels.shape
    out = labels.copy()
    flat = out.ravel()
    ff = fillable.ravel()
    npx = h * w
    queue = np.empty(npx, dtype=np.int64)
    head = 0
    tail = 0
    for p in range(npx):
        if flat[p] >= 0:
            queue[tail] = p
            tail += 1
    while head < tail:
        p = queue[head]
        head += 1
        i = p // w
        j = p - i * w
        lab = flat[p]
        if i > 0 and flat[p - w] < 0 and ff[p - w]:
            flat[p - w] = lab
            queue[tail] = p - w
            tail += 1
        if i < h - 1 and flat[p + w] < 0 and ff[p + w]:
            flat[p + w] = lab
            queue[tail] = p + w
            tail += 1
        if j > 0 and flat[p - 1] < 0 and ff[p - 1]:
            flat[p - 1] = lab
            queue[tail] = p - 1
            tail += 1
        if j < w - 1 and flat[p + 1] < 0 and ff[p + 1]:
            flat[p + 1] = lab
            queue[tail] = p + 1
            tail += 1
    return out


@njit(cache=True, nogil=True)
def relabel_raster(labels):  # pragma: no cover - compiled
    """Renumber non-negative labels 0..n-1 in raster order of first appearance; -1 stays -1."""
    h, w = labels.shape
    flat = labels.ravel()
    top = -1
    for p in range(flat.shape[0]):
        if flat[p] > top:
            top = flat[p]
    mapping = np.full(top + 1, -1, dtype=np.int32)
    out = np.full(flat.shape[0], -1, dtype=np.int32)
    n = 0
    for p in range(flat.shape[0]):
        v = flat[p]
        if v < 0:
            continue
        if mapping[v] < 0:
            mapping[v] = n
            n += 1
        out[p] = mapping[v]
    return out.reshape(h, w)


@njit(cache=True, nogil=True)
def adjacent_pairs(labels):  # pragma: no cover - compiled
    """Sorted unique pairs (a, b), a < b, of labels that touch in the 8-neighbourhood."""
    h, w = labels.shape
    keys = np.empty(4 * h * w, dtype=np.int64)
    top = 0
    for i in range(h):
        for j in range(w):
            if labels[i, j] > top:
                top = labels[i, j]
    base = np.int64(top) + 1
    n = 0
    for i in range(h):
        for j in range(w):
            a = labels[i, j]
            if a < 0:
                continue
            for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
                ii = i + di
                jj = j + dj
                if ii >= h or jj < 0 or jj >= w:
                    continue
                b = labels[ii, jj]
                if b < 0 or b == a:
                    continue
                lo = min(a, b)
                hi = max(a, b)
                keys[n] = lo * base + hi
                n += 1
    u = np.unique(keys[:n])
    out = np.empty((u.shape[0], 2), dtype=np.int64)
    for t in range(u.shape[0]):
        out[t, 0] = u[t] // base
        out[t, 1] = u[t] % base
    return out


@njit(cache=True, nogil=True)
def region_means(labels, use, stack, n):  # pragma: no cover - compiled
    """Per-label sums of ``stack`` (C, H, W) over pixels with ``use``; returns (sums (n, C), counts)."""
    c, h, w = stack.shape
    sums = np.zeros((n, c), dtype=np.float64)
    counts = np.zeros(n, dtype=np.int64)
    for i in range(h):
        for j in range(w):
            lab = labels[i, j]
            if lab < 0 or not use[i, j]:
                continue
            counts[lab] += 1
            for k in range(c):
                sums[lab, k] += stack[k, i, j]
    return sums, counts


@njit(cache=True, nogil=True)
def prepare_stack(arr, idx, valid, big):  # pragma: no cover - compiled
    """Channel-major copy of channels ``idx`` of an (H, W, C) stack and the usable-pixel mask.

    A pixel is usable where ``valid`` is true and every selected channel is finite; unusable
    pixels get 0 in every channel, the others are clipped to ``[-big, big]``. One pass replaces
    the transpose, the finiteness test, the masking and the clipping.
    """
    h, w, _ = arr.shape
    n = idx.shape[0]
    out = np.empty((n, h, w), dtype=np.float32)
    use = np.empty((h, w), dtype=np.bool_)
    for i in range(h):
        for j in range(w):
            ok = valid[i, j]
            if ok:
                for t in range(n):
                    if not np.isfinite(arr[i, j, idx[t]]):
                        ok = False
                        break
            use[i, j] = ok
            for t in range(n):
                v = arr[i, j, idx[t]] if ok else np.float32(0.0)
                if v > big:
                    v = big
                elif v < -big:
                    v = -big
                out[t, i, j] = v
    return out, use


@njit(cache=True, nogil=True)
def normalise_smoothed(out, den, use):  # pragma: no cover - compiled
    """In place: ``out[k] /= den`` on usable pixels (mask-normalised smoothing), 0 elsewhere."""
    c, h, w = out.shape
    for k in range(c):
        for i in range(h):
            for j in range(w):
                if use[i, j] and den[i, j] > 1e-12:
                    out[k, i, j] = out[k, i, j] / den[i, j]
                else:
                    out[k, i, j] = 0.0
