"""Numba kernels of the chromaticity merge (private; see cans.imaging.merge)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["contact_keys", "pair_components", "raster_relabel", "segment_colour_stats"]


_OPTS = {"cache": True, "nogil": True, "boundscheck": False}


@njit(**_OPTS)
def segment_colour_stats(lab, img, n):
    """Per label 0..n-1: mean (r, g) chromaticity over pixels with R+G+B > 0, mean level
    (R+G+B)/3 over all its pixels.

    Sums are accumulated along runs of equal labels in a row and added to the label's totals
    when the run ends (labels come in long runs, so this avoids a memory update per pixel).
    """
    h, w = lab.shape
    cnt = np.zeros(n)
    n_has = np.zeros(n)
    cr = np.zeros(n)
    cg = np.zeros(n)
    lev = np.zeros(n)
    for i in range(h):
        cur = -1
        rc = 0.0
        rh = 0.0
        rr = 0.0
        rg = 0.0
        rl = 0.0
        for j in range(w + 1):
            a = lab[i, j] if j < w else -1
            if a != cur:
                if cur >= 0:
                    cnt[cur] += rc
                    n_has[cur] += rh
                    cr[cur] += rr
                    cg[cur] += rg
                    lev[cur] += rl
                cur = a
                rc = 0.0
                rh = 0.0
                rr = 0.0
                rg = 0.0
                rl = 0.0
            if a < 0:
                continue
            r = np.float32(img[i, j, 0])
            g = np.float32(img[i, j, 1])
            b = np.float32(img[i, j, 2])
            s = r + g + b
            rc += 1.0
            rl += s / np.float32(3.0)
            if s > 0:
                rh += 1.0
                rr += r / s
                rg += g / s
    chroma = np.zeros((n, 2))
    level = np.zeros(n)
    for a in range(n):
        k = max(n_has[a], 1.0)
        chroma[a, 0] = cr[a] / k
        chroma[a, 1] = cg[a] / k
        level[a] = lev[a] / max(cnt[a], 1.0)
    return chroma, level


@njit(**_OPTS)
def pair_components(pa, pb, accept, n):
    """Connected components of the graph on labels 0..n-1 with the accepted pairs as edges:
    int64 (n,) component ids (union-find with path halving, roots = smallest label)."""
    par = np.arange(n)
    for t in range(pa.shape[0]):
        if not accept[t]:
            continue
        a = pa[t]
        while par[a] != a:
            par[a] = par[par[a]]
            a = par[a]
        b = pb[t]
        while par[b] != b:
            par[b] = par[par[b]]
            b = par[b]
        if a < b:
            par[b] = a
        elif b < a:
            par[a] = b
    for x in range(n):
        r = x
        while par[r] != r:
            r = par[r]
        par[x] = r
    return par


@njit(inline="always", **_OPTS)
def _in_contact(a, b, za, zb, max_step):  # pragma: no cover - compiled
    # b a labelled neighbour of another segment, both depths valid, the step below max_step
    return (
        b >= 0
        and b != a
        and zb > 0
        and np.isfinite(zb)
        and abs(np.float64(za) - np.float64(zb)) < max_step
    )


@njit(**_OPTS)
def contact_keys(lab, z, n, max_step):
    """``lo * n + hi`` of every horizontally or vertically adjacent pixel pair of two different
    labels whose depths are valid and differ by less than ``max_step``."""
    h, w = lab.shape
    out = np.empty(2 * h * w, np.int64)
    k = 0
    for i in range(h):
        for j in range(w):
            a = lab[i, j]
            if a < 0:
                continue
            za = z[i, j]
            if not (za > 0) or not np.isfinite(za):
                continue
            if j + 1 < w:
                b = lab[i, j + 1]
                if _in_contact(a, b, za, z[i, j + 1], max_step):
                    out[k] = np.int64(min(a, b)) * n + max(a, b)
                    k += 1
            if i + 1 < h:
                b = lab[i + 1, j]
                if _in_contact(a, b, za, z[i + 1, j], max_step):
                    out[k] = np.int64(min(a, b)) * n + max(a, b)
                    k += 1
    return out[:k]


@njit(**_OPTS)
def raster_relabel(comp, lab):
    """int32 labels of the components ``comp[lab]`` numbered in raster order of first
    appearance; -1 where ``lab`` < 0."""
    h, w = lab.shape
    m = comp.shape[0]
    new = np.full(m, -1, np.int64)
    out = np.full((h, w), -1, np.int32)
    nxt = 0
    for i in range(h):
        for j in range(w):
            a = lab[i, j]
            if a < 0:
                continue
            c = comp[a]
            if new[c] < 0:
                new[c] = nxt
                nxt += 1
            out[i, j] = new[c]
    return out
