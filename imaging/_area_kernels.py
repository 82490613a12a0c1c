"""Numba kernels of the areas of interest (private; see cans.imaging.areas)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["block_mean_masked", "block_means", "join_blocks"]

_OPTS = {"cache": True, "nogil": True, "boundscheck": False}


@njit(**_OPTS)
def block_means(data, xyz, cols, valid, cell):
    """Means over the valid pixels of each ``cell`` × ``cell`` block, in one pass.

    ``data`` is the (H, W, C) channel stack (any strides), ``xyz`` the three columns of X Y Z,
    ``cols`` (G,) columns of other channels averaged over the same pixels (colour), ``valid``
    (H, W) the point validity. Returns ``(p (h, w, 3) float64 mean points, frac (h, w) valid
    fraction, cm (h, w, G) channel means)``; a block without a valid pixel holds 0.
    """
    H, W = valid.shape
    h, w = H // cell, W // cell
    G = cols.shape[0]
    p = np.zeros((h, w, 3))
    frac = np.zeros((h, w))
    cm = np.zeros((h, w, G))
    acc = np.zeros(G)
    area = float(cell * cell)
    for bi in range(h):
        for bj in range(w):
            n = 0
            sx = 0.0
            sy = 0.0
            sz = 0.0
            acc[:] = 0.0
            for i in range(bi * cell, bi * cell + cell):
                for j in range(bj * cell, bj * cell + cell):
                    if valid[i, j]:
                        n += 1
                        sx += data[i, j, xyz[0]]
                        sy += data[i, j, xyz[1]]
                        sz += data[i, j, xyz[2]]
                        for g in range(G):
                            acc[g] += data[i, j, cols[g]]
            if n:
                p[bi, bj, 0] = sx / n
                p[bi, bj, 1] = sy / n
                p[bi, bj, 2] = sz / n
                for g in range(G):
                    cm[bi, bj, g] = acc[g] / n
            frac[bi, bj] = n / area
    return p, frac, cm


@njit(**_OPTS)
def block_mean_masked(data, col, mask, cell):
    """Mean of channel ``col`` of the stack over the pixels of ``mask`` (H, W) in each block:
    ``(mean (h, w), valid fraction (h, w))``, 0 where none is valid."""
    H, W = mask.shape
    h, w = H // cell, W // cell
    mean = np.zeros((h, w))
    frac = np.zeros((h, w))
    area = float(cell * cell)
    for bi in range(h):
        for bj in range(w):
            n = 0
            s = 0.0
            for i in range(bi * cell, bi * cell + cell):
                for j in range(bj * cell, bj * cell + cell):
                    if mask[i, j]:
                        n += 1
                        s += data[i, j, col]
            if n:
                mean[bi, bj] = s / n
            frac[bi, bj] = n / area
    return mean, frac


@njit(**_OPTS)
def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(**_OPTS)
def join_blocks(p, nrm, good, cos_max, step_m, step_rel):
    """Connected regions of blocks (union-find over 4-neighbours): two good blocks join when
    their normals' cosine is at least ``cos_max`` and each lies within ``step_m + step_rel ·
    depth`` of the other's plane. Returns ``(labels (h, w) int32, -1 outside; count)``,
    labels numbered in raster order of their first block."""
    h, w = good.shape
    parent = np.arange(h * w)
    for i in range(h):
        for j in range(w):
            if not good[i, j]:
                continue
            for di, dj in ((0, 1), (1, 0)):
                k, l = i + di, j + dj
                if k >= h or l >= w or not good[k, l]:
                    continue
                c = nrm[i, j, 0] * nrm[k, l, 0] + nrm[i, j, 1] * nrm[k, l, 1]
                c += nrm[i, j, 2] * nrm[k, l, 2]
                if c < cos_max:
                    continue
                dx = p[k, l, 0] - p[i, j, 0]
                dy = p[k, l, 1] - p[i, j, 1]
                dz = p[k, l, 2] - p[i, j, 2]
                tol = step_m + step_rel * abs(p[i, j, 2])
                d1 = abs(dx * nrm[i, j, 0] + dy * nrm[i, j, 1] + dz * nrm[i, j, 2])
                d2 = abs(dx * nrm[k, l, 0] + dy * nrm[k, l, 1] + dz * nrm[k, l, 2])
                if d1 > tol or d2 > tol:
                    continue
                a = _find(parent, i * w + j)
                b = _find(parent, k * w + l)
                if a != b:
                    if a < b:
                        parent[b] = a
                    else:
                        parent[a] = b
    lab = np.full((h, w), -1, np.int32)
    rep = np.full(h * w, -1, np.int32)
    n = 0
    for i in range(h):
        for j in range(w):
            if not good[i, j]:
                continue
            r = _find(parent, i * w + j)
            if rep[r] < 0:
                rep[r] = n
                n += 1
            lab[i, j] = rep[r]
    return lab, n
