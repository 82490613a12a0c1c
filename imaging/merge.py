"""Merging adjacent segments of equal chromaticity across continuous depth (optional stage).

Colour-based graph segmentation splits an object whose faces are shaded differently (a box lit
from one side: the faces differ by 100 levels in R, G, B) into one segment per face. Shading
scales R, G and B together, so the chromaticity ``(r, g) = (R, G) / (R + G + B)`` of a matte
surface does not change with it (the rg-chromaticity of Gevers & Smeulders 1999, invariant to
shading and viewpoint for matte dichromatic reflection). :func:`merge_by_chromaticity` joins two
segments when

1. they touch along at least ``min_contact`` 4-neighbour pixel pairs whose depths differ by less
   than ``max_depth_step_m`` (the surface is continuous there, not an occluding edge);
2. their mean chromaticities are closer than ``max_chroma_distance`` (Euclidean, in r-g units);
3. both are bright enough for chromaticity to be meaningful (mean ``(R + G + B) / 3`` of at
   least ``min_level``).

Merges are transitive (connected components of the accepted pairs). This is the region-merging
step the thesis's OLT method performs with its N-cut criteria (section III.B.2), applied after
the graph method with a shading-invariant criterion.

References
----------
T. Gevers and A. W. M. Smeulders, "Color-based object recognition", Pattern Recognition 32(3),
453-464, 1999.
"""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError
from cans.imaging._merge_kernels import (
    contact_keys,
    pair_components,
    raster_relabel,
    segment_colour_stats,
)

__all__ = ["merge_by_chromaticity"]


def _check(labels, rgb, depth_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lab = np.asarray(labels)
    if lab.ndim != 2 or lab.dtype.kind not in "iu":
        raise InputError(f"labels: expected a 2-D integer label map, got {lab.dtype} {lab.shape}")
    h, w = lab.shape
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.shape != (h, w, 3):
        raise InputError(f"rgb: expected uint8 ({h}, {w}, 3), got {img.dtype} {img.shape}")
    z = np.asarray(depth_m)
    if z.dtype.kind != "f" or z.shape != (h, w):
        raise InputError(f"depth_m: expected float ({h}, {w}) metres, got {z.dtype} {z.shape}")
    if lab.dtype not in (np.int32, np.int64):
        lab = lab.astype(np.int64)
    if z.dtype not in (np.float32, np.float64):
        z = z.astype(np.float64)
    return np.ascontiguousarray(lab), np.ascontiguousarray(img), np.ascontiguousarray(z)


def _relabel(comp: np.ndarray, lab: np.ndarray) -> np.ndarray:
    """Labels of the merged components, numbered 0.. in raster order of first appearance."""
    return raster_relabel(np.ascontiguousarray(comp, dtype=np.int64), lab)


def merge_by_chromaticity(
    labels: np.ndarray,
    rgb: np.ndarray,
    depth_m: np.ndarray,
    *,
    max_chroma_distance: float = 0.02,
    max_depth_step_m: float = 0.02,
    min_contact: int = 3,
    min_level: float = 20.0,
) -> np.ndarray:
    """Merge adjacent segments of equal chromaticity across continuous depth (module docstring).

    Parameters
    ----------
    labels : numpy.ndarray
        int (H, W) segment labels, < 0 = unlabelled (never merged, never bridges).
    rgb : numpy.ndarray
        uint8 (H, W, 3) colour image.
    depth_m : numpy.ndarray
        float (H, W) depth, metres (0, NaN = invalid; a pair with an invalid depth never counts).
    max_chroma_distance : float
        Largest distance of mean (r, g) chromaticities of two merged segments (> 0).
    max_depth_step_m : float
        Largest depth difference across a contact pixel pair, metres (> 0).
    min_contact : int
        Contact pixel pairs needed (≥ 1).
    min_level : float
        Smallest mean (R + G + B) / 3 of a segment that may merge, 8-bit levels (≥ 0).

    Returns
    -------
    numpy.ndarray
        int32 (H, W) labels 0..m-1 (raster order of first appearance), -1 where ``labels`` < 0.

    Examples
    --------
    >>> import numpy as np
    >>> lab = np.array([[0, 0, 1, 1], [0, 0, 1, 1]], np.int32)
    >>> rgb = np.zeros((2, 4, 3), np.uint8)
    >>> rgb[:, :2] = (200, 50, 50); rgb[:, 2:] = (100, 25, 25)   # one colour, two shades
    >>> merge_by_chromaticity(lab, rgb, np.ones((2, 4), np.float32), min_contact=2).tolist()
    [[0, 0, 0, 0], [0, 0, 0, 0]]
    """
    lab, img, z = _check(labels, rgb, depth_m)
    for name, v in (("max_chroma_distance", max_chroma_distance),
                    ("max_depth_step_m", max_depth_step_m)):  # fmt: skip
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"{name}: expected a finite number > 0, got {v!r}")
    if isinstance(min_contact, bool) or int(min_contact) != min_contact or min_contact < 1:
        raise InputError(f"min_contact: expected an integer >= 1, got {min_contact!r}")
    if not (np.isfinite(min_level) and min_level >= 0):
        raise InputError(f"min_level: expected a level >= 0, got {min_level!r}")
    ok = lab >= 0
    if not ok.any():
        return np.full(lab.shape, -1, dtype=np.int32)
    n = int(lab.max()) + 1
    chroma, level = segment_colour_stats(lab, img, n)
    keys = contact_keys(lab, z, n, float(max_depth_step_m))
    pair_keys, contacts = np.unique(keys, return_counts=True)
    pa, pb = pair_keys // n, pair_keys % n
    d = np.hypot(chroma[pa, 0] - chroma[pb, 0], chroma[pa, 1] - chroma[pb, 1])
    accept = (
        (contacts >= min_contact)
        & (d < max_chroma_distance)
        & (level[pa] >= min_level)
        & (level[pb] >= min_level)
    )
    if not accept.any():
        return _relabel(np.arange(n), lab)
    return _relabel(pair_components(pa, pb, accept, n), lab)
