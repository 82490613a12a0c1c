"""Feature classification and extraction: predicates P1–P9, ellipsoids and prisms.

Thesis sections III.A.4–III.A.5. Segments of a label map are classified by the predicates
P1–P5 (eqs. 3.1–3.5) into *labels of interest*, modelled as ellipsoids by the thesis's averaging
method and then checked by P6–P9 (eqs. 3.7–3.10), and *patches*, modelled as oriented boxes
(prisms) for the planner: thin boxes on the planar parts of each patch (RANSAC, then the
principal axes of the inliers; see :func:`_fit_plane_boxes`), so that surfaces stay as thin as
they are.

The ellipsoid method (after B. Morrell, thesis III.A.5):

1. the ``point_exclusion`` fraction (25 %) of the segment's valid points farthest from their
   centre (the coordinate-wise median, robust to outliers; the thesis uses the mean) is dropped
   and the centroid ``c`` is the mean of the rest;
2. 16 overlapping regions: the 8 octants of ``d = p − c`` in the camera axes, and the 8 octants of
   ``d`` rotated by 45° about x and then 45° about y;
3. for each region ``M_i = Σ |d_p|²`` (eq. 3.6); the vector from ``c`` to the mean of the region
   with the largest ``M_i`` is the *primary axis*;
4. 8 regions around the primary axis (two quadrant sets about it, the second turned by 45°),
   ``d_p`` now the distance from the primary axis; the mean of the region with the largest sum,
   made perpendicular to the primary axis, is the *secondary axis*;
5. tertiary = primary × secondary (right-handed);
6. axis magnitude = ``alpha`` × the RMS extent along the axis within the region that defined it
   (for the tertiary axis, over all kept points). For points spread uniformly over an interval
   of half-length ``a`` the RMS along it is ``a / √3``, so ``alpha = √3`` recovers ``a``;
7. the axes are reordered so that ``a ≥ b ≥ c`` (keeping a right-handed frame), and the
   orientation is the quaternion (scalar last, ``qw ≥ 0``) of the matrix with the axes as columns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cans.config.errors import InputError
from cans.config.imaging import ExtractionConfig, PredicateConfig
from cans.config.metrics import AXES, GEOMETRY, QUAT_XYZW
from cans.config.validation import check_array
from cans.imaging._extraction_kernels import (
    ellipsoid_fit,
    fit_ellipsoids,
    fit_plane_boxes,
    label_stats,
    projected_extents,
    segment_deviations,
)
from cans.imaging.features import Feature, _feature_unchecked

__all__ = [
    "RegionStats",
    "classify_regions",
    "extract_features",
    "fit_ellipsoid",
    "fit_prism",
    "passes_post_predicates",
    "region_stats",
    "store_metric_sigmas",
]

_R45_X = Rotation.from_euler("x", 45, degrees=True).as_matrix()
_R45_Y = Rotation.from_euler("y", 45, degrees=True).as_matrix()
#: Rotation applied to ``d`` for the second octant set: 45° about x, then 45° about y.
_R_SECOND = _R45_Y @ _R45_X
#: The fixed store metrics, in the order of :func:`store_metric_sigmas`.
_FIXED_SIGMA_KEYS = GEOMETRY


@dataclass(frozen=True)
class RegionStats:
    """Per-label statistics of a label map (arrays indexed by label 0..n-1).

    Attributes
    ----------
    n_pixels : numpy.ndarray
        int64 (n,) pixels carrying the label.
    n_invalid : numpy.ndarray
        int64 (n,) of those without valid depth.
    centroid_m : numpy.ndarray
        float64 (n, 3) mean of the valid points (camera frame, metres); NaN where none is valid.
    """

    n_pixels: np.ndarray
    n_invalid: np.ndarray
    centroid_m: np.ndarray

    @property
    def n_valid(self) -> np.ndarray:
        """int64 (n,) valid pixels per label."""
        return self.n_pixels - self.n_invalid


def _check_label_inputs(
    labels: np.ndarray, valid: np.ndarray, points_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated label map (int32/int64, contiguous), mask and points (float32/float64, as
    given: a strided view stays a view, the kernels read any strides)."""
    lab = np.asarray(labels)
    if lab.dtype.kind not in "iu" or lab.ndim != 2:
        raise InputError(f"labels: expected a 2-D integer label map, got {lab.dtype} {lab.shape}")
    if lab.dtype not in (np.int32, np.int64):
        lab = lab.astype(np.int64)
    lab = np.ascontiguousarray(lab)
    h, w = lab.shape
    val = np.asarray(valid)
    if val.dtype != bool or val.shape != (h, w):
        raise InputError(f"valid: expected a bool ({h}, {w}) mask, got {val.dtype} {val.shape}")
    val = np.ascontiguousarray(val)
    return lab, val, _float_image(points_m, "points_m", (h, w, 3))


def _float_image(value: np.ndarray, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` checked for ``shape`` (None = any length); float32 and float64 arrays are used
    as they are (no copy, any strides), anything else is converted to float64."""
    arr = value if isinstance(value, np.ndarray) else None
    if arr is None or arr.dtype not in (np.float32, np.float64):
        return check_array(value, name, dtype=np.float64, shape=shape)
    if arr.ndim != len(shape) or any(
        e is not None and e != a for e, a in zip(shape, arr.shape, strict=True)
    ):
        dims = ", ".join("*" if e is None else str(e) for e in shape)
        raise InputError(f"{name}: expected shape ({dims}), got {tuple(arr.shape)}")
    return arr


def _flat(arr: np.ndarray) -> np.ndarray:
    """(H, W, k) → (H * W, k), a view whenever the strides allow it."""
    return arr.reshape(arr.shape[0] * arr.shape[1], arr.shape[2])


def region_stats(labels: np.ndarray, valid: np.ndarray, points_m: np.ndarray) -> RegionStats:
    """Count pixels, invalid pixels and the centroid of every label.

    Parameters
    ----------
    labels : numpy.ndarray
        int (H, W) label map; labels < 0 are ignored.
    valid : numpy.ndarray
        bool (H, W) valid-depth mask.
    points_m : numpy.ndarray
        (H, W, 3) X Y Z, camera optical frame, metres (values at invalid pixels are ignored).

    Returns
    -------
    RegionStats
    """
    lab, val, pts = _check_label_inputs(labels, valid, points_m)
    stats, _ = _region_stats(lab, val, _flat(pts), np.zeros((lab.size, 0)))
    return stats


def _region_stats(
    lab: np.ndarray, val: np.ndarray, p_flat: np.ndarray, c_flat: np.ndarray
) -> tuple[RegionStats, np.ndarray]:
    """RegionStats and the channel means (n, C) of the valid pixels (NaN where none)."""
    n = int(lab.max()) + 1 if lab.size and lab.max() >= 0 else 0
    n_pixels, n_valid, sums, csums = label_stats(lab, val, p_flat, c_flat, n)
    has = n_valid > 0
    cen = np.full((n, 3), np.nan)
    cen[has] = sums[has] / n_valid[has, None]
    cmean = np.full((n, c_flat.shape[1]), np.nan)
    cmean[has] = csums[has] / n_valid[has, None]
    return RegionStats(n_pixels=n_pixels, n_invalid=n_pixels - n_valid, centroid_m=cen), cmean


def classify_regions(stats: RegionStats, config: PredicateConfig) -> np.ndarray:
    """Apply predicates P1–P5 (eqs. 3.1–3.5); return a bool (n,) mask of labels of interest.

    P1 ``min_pixels < size``, P2 ``max_pixels > size``, P3 invalid fraction below
    ``max_invalid_fraction`` (Table V.1 gives the invalid count as 25 % of the size),
    P4 ``max_distance_m > |centroid|``, P5 ``min_distance_m < |centroid|``.
    """
    size = stats.n_pixels
    with np.errstate(invalid="ignore", divide="ignore"):
        invalid_frac = np.where(size > 0, stats.n_invalid / np.maximum(size, 1), 1.0)
        dist = np.linalg.norm(stats.centroid_m, axis=1)
    p1 = size > config.min_pixels
    p2 = size < config.max_pixels
    p3 = invalid_frac < config.max_invalid_fraction
    finite = np.isfinite(dist)
    p4 = finite & (np.where(finite, dist, np.inf) < config.max_distance_m)
    p5 = finite & (np.where(finite, dist, -np.inf) > config.min_distance_m)
    return p1 & p2 & p3 & p4 & p5


def _canonical_frame(axes: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order axes descending, keep the frame right-handed, return (axes, quat_xyzw, qw >= 0)."""
    order = np.argsort(-axes, kind="stable")
    axes = axes[order]
    frame = frame[:, order]
    if np.linalg.det(frame) < 0:
        frame[:, 2] = -frame[:, 2]
    q = Rotation.from_matrix(frame).as_quat()
    if q[3] < 0:
        q = -q
    return axes, q


def fit_ellipsoid(
    points_m: np.ndarray, config: ExtractionConfig | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit an ellipsoid to a point set by the thesis's averaging method (module docstring).

    Parameters
    ----------
    points_m : numpy.ndarray
        float (n, 3) points, metres, n ≥ ``config.min_points``; all finite.
    config : ExtractionConfig, optional
        ``point_exclusion``, ``alpha`` and ``min_points``.

    Returns
    -------
    centroid_m : numpy.ndarray
        (3,) trimmed-mean centroid.
    axes_m : numpy.ndarray
        (3,) semi-axis magnitudes, descending.
    quat_xyzw : numpy.ndarray
        (4,) orientation of the axes (columns of its matrix), scalar last, qw ≥ 0.

    Raises
    ------
    InputError
        For fewer than ``min_points`` points, NaN or a wrong shape.
    """
    cfg = config or ExtractionConfig()
    pts = check_array(points_m, "points_m", shape=(None, 3), finite=True)
    if len(pts) < cfg.min_points:
        raise InputError(f"points_m: expected at least {cfg.min_points} points, got {len(pts)}")
    if len(pts) > cfg.max_fit_points:  # a regular subsample: the fit is statistical
        pts = pts[:: int(np.ceil(len(pts) / cfg.max_fit_points))]
    c, frame, rms, ok = ellipsoid_fit(
        np.ascontiguousarray(pts), float(cfg.point_exclusion), _R_SECOND
    )
    if not ok:  # all points at the centroid
        return c, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
    axes, q = _canonical_frame(cfg.alpha * rms, frame)
    return c, axes, q


def fit_prism(
    points_m: np.ndarray, config: ExtractionConfig | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit an oriented box to a point set: principal axes and robust half extents.

    The axes are the eigenvectors of the point covariance; the half extents span the 1st to 99th
    percentile of the projections (robust to stray points), centred between them.

    Returns
    -------
    centre_m : numpy.ndarray
        (3,) box centre, metres.
    half_extents_m : numpy.ndarray
        (3,) half extents, descending.
    quat_xyzw : numpy.ndarray
        (4,) box orientation (axes as columns), scalar last, qw ≥ 0.
    """
    cfg = config or ExtractionConfig()
    pts = check_array(points_m, "points_m", shape=(None, 3), finite=True)
    if len(pts) < cfg.min_points:
        raise InputError(f"points_m: expected at least {cfg.min_points} points, got {len(pts)}")
    m = pts.mean(axis=0)
    cov = np.cov((pts - m).T)
    _, vecs = np.linalg.eigh(cov)
    proj = (pts - m) @ vecs
    lo = np.percentile(proj, 1.0, axis=0)
    hi = np.percentile(proj, 99.0, axis=0)
    centre = m + vecs @ ((lo + hi) / 2)
    half = (hi - lo) / 2
    half, q = _canonical_frame(half, vecs.copy())
    return centre, half, q


def _fit_prisms_batched(
    packed: np.ndarray, starts: np.ndarray, mean: np.ndarray, cov: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented boxes of many segments at once: principal axes, exact min/max extents.

    Segment ``i`` owns the points ``packed[starts[i]:starts[i + 1]]`` and has point mean
    ``mean[i]`` and covariance ``cov[i]``. Returns centres (n, 3), half extents (n, 3)
    descending and right-handed frames (n, 3, 3) with the box axes as columns.
    """
    _, vecs = np.linalg.eigh(cov)  # (n, 3, 3), columns by ascending eigenvalue
    vecs = np.ascontiguousarray(vecs)
    lo, hi = projected_extents(packed, np.ascontiguousarray(starts), mean, vecs)
    centre = mean + np.einsum("ijk,ik->ij", vecs, (lo + hi) / 2)
    half = (hi - lo) / 2
    order = np.argsort(-half, axis=1, kind="stable")
    half = np.take_along_axis(half, order, axis=1)
    frames = np.take_along_axis(vecs, order[:, None, :], axis=2)
    flip = np.linalg.det(frames) < 0
    frames[flip, :, 2] *= -1
    return centre, half, frames


def _fit_plane_boxes(
    packed: np.ndarray, starts: np.ndarray, ecfg: ExtractionConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Thin boxes on the planar parts of many segments (``prism_fit = "planes"``).

    A patch is often not one flat surface: a wall and the floor meeting in a corner, a surface
    with a few stray points off it. The box spanning all its points then holds free space
    (the corner's inside) and is as thick as its farthest stray point. Here each patch gives up
    to ``prism_max_planes`` boxes, one per planar part found by RANSAC and refined on its
    inliers (:func:`cans.imaging._extraction_kernels.fit_plane_boxes`): in-plane extents are
    robust quantile spans, the thickness is what the inliers spread beyond the sensor's
    noise (at least ``prism_min_half_m``), so a flat surface stays a few millimetres thick.
    Points on no plane are left out.

    Returns centres (k, 3), half extents (k, 3) descending, right-handed frames (k, 3, 3) and
    ``(owner, count)``: the segment (index into ``starts``) and inlier count of each box.
    """
    a, b, z0 = ecfg.prism_noise_m
    c, h, f, owner, count = fit_plane_boxes(
        packed,
        np.ascontiguousarray(starts),
        int(ecfg.prism_max_planes),
        int(ecfg.min_points),
        int(ecfg.prism_ransac_iterations),
        float(ecfg.prism_plane_sigmas),
        float(ecfg.prism_plane_floor_m),
        float(a),
        float(b),
        float(z0),
        float(ecfg.prism_quantile),
        float(ecfg.prism_min_half_m),
    )
    used = np.flatnonzero((owner >= 0) & (count >= ecfg.min_patch_points))
    c, h, f = c[used], h[used], f[used]
    order = np.argsort(-h, axis=1, kind="stable")
    h = np.take_along_axis(h, order, axis=1)
    f = np.take_along_axis(f, order[:, None, :], axis=2)
    flip = np.linalg.det(f) < 0
    f[flip, :, 2] *= -1
    return c, h, f, (owner[used], count[used])


def _passes_post_predicates(axes: np.ndarray, config: PredicateConfig) -> np.ndarray:
    """:func:`passes_post_predicates` on many (k, 3) descending axis triples at once."""
    a, b, c = axes[:, 0], axes[:, 1], axes[:, 2]
    pos = b > 0
    ratio = a / np.where(pos, b, 1.0)
    return (
        pos
        & (config.max_aspect_ratio > ratio)
        & (config.max_axis_m > a)
        & (config.min_axis_m < c)
        & (config.min_largest_axis_m < a)
    )


def passes_post_predicates(axes_m: np.ndarray, config: PredicateConfig) -> bool:
    """Predicates P6–P9 (eqs. 3.7–3.10) on descending axis magnitudes (a ≥ b ≥ c)."""
    a, b, c = (float(x) for x in axes_m)
    if b <= 0:
        return False
    return (
        config.max_aspect_ratio > a / b  # P6: major over secondary
        and config.max_axis_m > a  # P7
        and config.min_axis_m < c  # P8
        and config.min_largest_axis_m < a  # P9
    )


def _kinect_sigma_m(z: float) -> float:
    # Axial noise of a Kinect-class sensor (Nguyen, Izadi & Lovell 2012).
    return 0.0012 + 0.0019 * (max(z, 0.4) - 0.4) ** 2


def store_metric_sigmas(
    centroid_m: np.ndarray,
    axes_m: np.ndarray,
    n_points: int,
    spreads: dict[str, float],
    view_sigma: float = 0.3,
) -> dict[str, float]:
    """Uncertainty (1 σ) of every store metric of one observed feature.

    - centroid ``x y z``: the sensor's axial noise at the feature's depth plus the sampling error
      of the mean (axis extent over √n), plus ``view_sigma`` × the largest axis for the view
      dependence (a camera sees the near side of an object, so the observed centroid sits in
      front of the object's, and moves as the view changes);
    - axes ``a b c``: 10 % of the axis plus 5 mm (views of a surface differ in extent);
    - quaternion elements: 0.5 (the orientation of near-round features is ill-defined);
    - channel means: their spread over √n plus 2 levels.
    """
    n = max(int(n_points), 1)
    z = float(centroid_m[2])
    base = (
        _kinect_sigma_m(z) + float(np.max(axes_m)) / np.sqrt(n) + view_sigma * float(np.max(axes_m))
    )
    out = {"x": base, "y": base, "z": base}
    for name, a in zip(AXES, axes_m, strict=True):
        out[name] = 0.1 * float(a) + 0.005
    for name in QUAT_XYZW:
        out[name] = 0.5
    for name, s in spreads.items():
        out[name] = float(s) / np.sqrt(n) + 2.0
    return out


def _metric_sigmas(
    centroid_m: np.ndarray,
    axes_m: np.ndarray,
    n_points: np.ndarray,
    spreads: np.ndarray,
    view_sigma: float,
) -> np.ndarray:
    """:func:`store_metric_sigmas` of k features at once: (k, 10 + C) in the order
    ``x y z a b c qx qy qz qw`` then the C channels of ``spreads`` (k, C)."""
    k = len(centroid_m)
    rn = np.sqrt(np.maximum(n_points, 1))
    amax = axes_m.max(axis=1) if k else np.zeros(0)
    z = centroid_m[:, 2]
    base = (0.0012 + 0.0019 * (np.maximum(z, 0.4) - 0.4) ** 2) + amax / rn + view_sigma * amax
    out = np.empty((k, 10 + spreads.shape[1]))
    out[:, 0:3] = base[:, None]
    out[:, 3:6] = 0.1 * axes_m + 0.005
    out[:, 6:10] = 0.5
    out[:, 10:] = spreads / rn[:, None] + 2.0
    return out


def extract_features(
    labels: np.ndarray,
    valid: np.ndarray,
    points_m: np.ndarray,
    channels: np.ndarray | None = None,
    channel_names: Sequence[str] = (),
    *,
    predicates: PredicateConfig | None = None,
    extraction: ExtractionConfig | None = None,
    patches: bool = True,
) -> list[Feature]:
    """Turn a label map into features: ellipsoids for labels of interest, prisms for patches.

    Parameters
    ----------
    labels : numpy.ndarray
        int (H, W) labels; < 0 = unlabelled.
    valid : numpy.ndarray
        bool (H, W) valid-depth mask.
    points_m : numpy.ndarray
        (H, W, 3) X Y Z, camera optical frame, metres; float32 or float64 arrays are read as they
        are (a view into a channel stack is not copied). Must be finite at valid pixels of the
        segments that become features.
    channels : numpy.ndarray, optional
        (H, W, C) channels whose mean and spread each feature carries (float32 or float64 read
        as they are).
    channel_names : sequence of str
        Names of the C channels (``R G B L u v`` and GIS metric names); ignored without
        ``channels``.
    predicates, extraction : config sections, optional
        P1–P9 thresholds and extraction parameters (Table V.1 defaults).
    patches : bool
        Also model the segments that fail P1–P5 as prisms (for the planner): segments with at
        least ``min_patch_points`` valid points, at most ``max_patches`` of them (the largest).
        With ``extraction.prism_fit = "planes"`` (default) a patch gives up to
        ``prism_max_planes`` thin boxes, one per planar part (:func:`_fit_plane_boxes`; a part
        needs ``min_patch_points`` inliers and carries the segment's channel means, pixel
        counts and label); with ``"box"`` one box on its principal axes spanning every point
        (:func:`fit_prism` is the robust single-segment variant of that).

    Returns
    -------
    list of Feature
        Ellipsoids that pass P6–P9 first (in label order), then prisms, all in the camera frame.
        A segment with fewer than ``min_points`` valid points yields nothing.

    Raises
    ------
    InputError
        For malformed inputs, or a non-finite point at a valid pixel of a segment that would
        become a prism.

    Notes
    -----
    The work is a fixed number of compiled calls, whatever the number of segments: one pass over
    the label map for every label's pixel counts and point and channel sums; the predicates
    P1–P5 on those arrays; a second pass for the covariances and channel spreads of the segments
    kept, which also packs their valid points by segment (a counting sort, raster order within a
    segment); every ellipsoid in one call (:func:`fit_ellipsoid`'s method and subsample) and
    every prism's extents in another, on the packed points. Sums run in raster order in float64,
    so every figure equals the per-segment computation over that segment's pixels in raster
    order.
    """
    pcfg = predicates or PredicateConfig()
    ecfg = extraction or ExtractionConfig()
    lab, val, pts = _check_label_inputs(labels, valid, points_m)
    h, w = lab.shape
    names = list(channel_names)
    if channels is None:
        names = []
        chan = np.zeros((h, w, 0))
    else:
        # the shape names labels' (H, W) and one plane per channel name
        chan = _float_image(channels, "channels", (h, w, len(names)))
    p_flat = _flat(pts)
    c_flat = _flat(chan)
    stats, cmean_all = _region_stats(lab, val, p_flat, c_flat)
    n = len(stats.n_pixels)
    loi = classify_regions(stats, pcfg)
    n_members = stats.n_valid
    enough = n_members >= ecfg.min_points
    ell = np.flatnonzero(enough & loi)
    patch = (
        np.flatnonzero(enough & ~loi & (n_members >= ecfg.min_patch_points)) if patches else ell[:0]
    )
    if len(patch) > ecfg.max_patches:
        biggest = np.argsort(-n_members[patch], kind="stable")[: ecfg.max_patches]
        patch = np.sort(patch[biggest])
    rows = np.concatenate([ell, patch])
    if len(rows) == 0:
        return []
    slot = np.full(n, -1, np.int64)
    slot[rows] = np.arange(len(rows))
    starts = np.zeros(len(rows) + 1, np.int64)
    np.cumsum(n_members[rows], out=starts[1:])
    count = n_members[rows]
    mean = stats.centroid_m[rows]
    cmean = np.ascontiguousarray(cmean_all[rows])
    if not np.isfinite(mean).all():
        bad = int(rows[np.flatnonzero(~np.isfinite(mean).all(axis=1))[0]])
        raise InputError(f"points_m: expected finite points at valid pixels, segment {bad} has not")
    cov, cstd, packed = segment_deviations(lab, val, p_flat, c_flat, slot, mean, cmean, starts)
    ne = len(ell)
    centres = np.empty((ne, 3))
    axes = np.empty((ne, 3))
    frames = np.empty((ne, 3, 3))
    if ne:
        centres, axes, frames = fit_ellipsoids(
            packed,
            starts[: ne + 1],
            int(ecfg.max_fit_points),
            float(ecfg.point_exclusion),
            float(ecfg.alpha),
            _R_SECOND,
        )
    keep_e = np.flatnonzero(_passes_post_predicates(axes, pcfg))
    # every feature's row in ``rows`` (its segment) and the points it was fitted to
    src = [keep_e]
    npts = [count[keep_e]]
    parts_c, parts_a, parts_f = [centres[keep_e]], [axes[keep_e]], [frames[keep_e]]
    if len(patch):
        if ecfg.prism_fit == "planes":
            pc, pa, pf, owner = _fit_plane_boxes(packed, starts[ne:], ecfg)
            src.append(ne + owner[0])
            npts.append(owner[1])
        else:
            pc, pa, pf = _fit_prisms_batched(packed, starts[ne:], mean[ne:], cov[ne:])
            src.append(ne + np.arange(len(patch)))
            npts.append(count[ne:])
        parts_c.append(pc)
        parts_a.append(pa)
        parts_f.append(pf)
    sel = np.concatenate(src).astype(np.int64)
    if len(sel) == 0:
        return []
    centres = np.concatenate(parts_c)
    axes = np.concatenate(parts_a)
    quats = Rotation.from_matrix(np.concatenate(parts_f)).as_quat()
    quats[quats[:, 3] < 0] *= -1
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    sel_labels = rows[sel]
    sigmas = _metric_sigmas(
        centres, axes, np.concatenate(npts), cstd[sel], ecfg.centroid_view_sigma
    )
    if not (np.isfinite(centres).all() and np.isfinite(axes).all() and np.isfinite(quats).all()):
        raise InputError("points_m: the fitted features are not finite (non-finite points?)")
    sigma_keys = (*_FIXED_SIGMA_KEYS, *names)
    kinds = ["ellipsoid"] * len(keep_e) + ["prism"] * (len(sel) - len(keep_e))
    return [
        _feature_unchecked(
            kind,
            centres[i],
            axes[i],
            quats[i],
            dict(zip(names, cm, strict=True)),
            dict(zip(names, cs, strict=True)),
            dict(zip(sigma_keys, sg, strict=True)),
            npix,
            ninv,
            label,
        )
        for i, (kind, cm, cs, sg, npix, ninv, label) in enumerate(
            zip(
                kinds,
                cmean[sel].tolist(),
                cstd[sel].tolist(),
                sigmas.tolist(),
                stats.n_pixels[sel_labels].tolist(),
                stats.n_invalid[sel_labels].tolist(),
                sel_labels.tolist(),
                strict=True,
            )
        )
    ]
