"""Scoring areas of interest against the synthetic scene's known surfaces (docs/gis.md).

The synthetic room (:class:`cans.imaging.sources.synthetic.Scene`) has planar surfaces whose
class is known by construction: the floor, the table top and the ceiling are flat horizontal
(``flat``), the four walls vertical (``steep``). :func:`scene_surfaces` lists them;
:class:`SurfaceCoverage` records, from the ground-truth depth and poses of the frames a run
saw, which part of each surface was seen (the truth an area's centroid and extents are compared
with: a camera that never saw the upper half of a wall cannot map it); :func:`score_areas`
assigns every area to the surface it lies on and scores classes, counts and geometry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = ["Surface", "SurfaceCoverage", "score_areas", "scene_surfaces"]

# the table's top (imaging/sources/synthetic/scene.py: 1.4 x 0.9 m at 0.74 m)
_TABLE_HALF = (0.7, 0.45)
_TABLE_HEIGHT = 0.74


@dataclass(frozen=True)
class Surface:
    """One planar surface of the scene (world frame, metres).

    Attributes
    ----------
    name : str
        ``floor``, ``ceiling``, ``table_top``, ``wall_x-``, ``wall_x+``, ``wall_y-``, ``wall_y+``.
    area_class : str
        The class its areas should have: ``flat`` (horizontal) or ``steep`` (vertical).
    centre_m : numpy.ndarray
        (3,) centre of the rectangle.
    axes : numpy.ndarray
        (3, 3) columns: the two in-plane axes and the normal.
    half_m : numpy.ndarray
        (2,) half extents along the in-plane axes.
    """

    name: str
    area_class: str
    centre_m: np.ndarray
    axes: np.ndarray
    half_m: np.ndarray


def scene_surfaces(scene) -> list[Surface]:
    """The planar surfaces of a synthetic :class:`~cans.imaging.sources.synthetic.Scene`."""
    lo = np.asarray(scene.room_lo_m, dtype=np.float64)
    hi = np.asarray(scene.room_hi_m, dtype=np.float64)
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    ex, ey, ez = np.eye(3)
    out = [
        Surface("floor", "flat", np.array([mid[0], mid[1], lo[2]]),
                np.column_stack([ex, ey, ez]), half[[0, 1]]),
        Surface("ceiling", "flat", np.array([mid[0], mid[1], hi[2]]),
                np.column_stack([ex, ey, ez]), half[[0, 1]]),
        Surface("wall_x-", "steep", np.array([lo[0], mid[1], mid[2]]),
                np.column_stack([ey, ez, ex]), half[[1, 2]]),
        Surface("wall_x+", "steep", np.array([hi[0], mid[1], mid[2]]),
                np.column_stack([ey, ez, ex]), half[[1, 2]]),
        Surface("wall_y-", "steep", np.array([mid[0], lo[1], mid[2]]),
                np.column_stack([ex, ez, ey]), half[[0, 2]]),
        Surface("wall_y+", "steep", np.array([mid[0], hi[1], mid[2]]),
                np.column_stack([ex, ez, ey]), half[[0, 2]]),
    ]  # fmt: skip
    if scene.table:
        c, s = math.cos(scene.table_yaw_rad), math.sin(scene.table_yaw_rad)
        axes = np.column_stack([[c, s, 0.0], [-s, c, 0.0], ez])
        out.append(Surface("table_top", "flat", np.array([0.0, 0.0, _TABLE_HEIGHT]), axes,
                           np.array(_TABLE_HALF)))  # fmt: skip
    return out


def _on_surface(points: np.ndarray, s: Surface, tol_m: float, margin_m: float) -> np.ndarray:
    d = points - s.centre_m
    uvw = d @ s.axes
    return (np.abs(uvw[:, 2]) <= tol_m) & np.all(np.abs(uvw[:, :2]) <= s.half_m + margin_m, axis=1)


@dataclass
class SurfaceCoverage:
    """The part of each surface seen in a run, from ground-truth depth and poses.

    :meth:`add` takes a frame's exact depth (or any depth image) and its true pose; every
    ``stride``-th pixel whose point lies within ``tol_m`` of a surface's plane and inside it
    widens that surface's seen rectangle (in the surface's own axes). :meth:`seen` returns it.
    """

    surfaces: Sequence[Surface]
    tol_m: float = 0.03
    stride: int = 4
    lo: np.ndarray = field(init=False)
    hi: np.ndarray = field(init=False)
    count: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.surfaces = list(self.surfaces)
        k = len(self.surfaces)
        self.lo = np.full((k, 2), np.inf)
        self.hi = np.full((k, 2), -np.inf)
        self.count = np.zeros(k, np.int64)

    def add(self, depth_m: np.ndarray, intrinsics, T_world_camera: np.ndarray) -> None:
        """Add one frame: ``depth_m`` float (H, W) metres (0 = invalid), its intrinsics
        (``fx fy cx cy``) and ``T_world_camera`` (4, 4)."""
        z = check_array(depth_m, "depth_m", shape=(None, None))
        T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
        rows, cols = np.mgrid[0 : z.shape[0] : self.stride, 0 : z.shape[1] : self.stride]
        zz = z[rows, cols]
        ok = np.isfinite(zz) & (zz > 0)
        x = (cols[ok] - intrinsics.cx) * zz[ok] / intrinsics.fx
        y = (rows[ok] - intrinsics.cy) * zz[ok] / intrinsics.fy
        p = np.column_stack([x, y, zz[ok]]) @ T[:3, :3].T + T[:3, 3]
        for k, s in enumerate(self.surfaces):
            on = _on_surface(p, s, self.tol_m, 0.0)
            if not on.any():
                continue
            uv = (p[on] - s.centre_m) @ s.axes[:, :2]
            self.lo[k] = np.minimum(self.lo[k], uv.min(axis=0))
            self.hi[k] = np.maximum(self.hi[k], uv.max(axis=0))
            self.count[k] += int(on.sum())

    def seen(self, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(centre (3,), half extents (2,))`` of the seen part of surface ``k`` (None: unseen)."""
        if self.count[k] == 0:
            return None
        s = self.surfaces[k]
        mid = 0.5 * (self.lo[k] + self.hi[k])
        return s.centre_m + s.axes[:, :2] @ mid, 0.5 * (self.hi[k] - self.lo[k])


def score_areas(
    centroid_m: np.ndarray,
    half_m: np.ndarray,
    quat_xyzw: np.ndarray,
    classes: Sequence[str],
    surfaces: Sequence[Surface],
    coverage: SurfaceCoverage | None = None,
    *,
    tol_m: float = 0.1,
    max_angle_deg: float = 20.0,
) -> dict:
    """Score areas (world frame of the scene) against the true surfaces.

    An area lies on a surface when its normal is within ``max_angle_deg`` of the surface's,
    its centroid within ``tol_m`` of the plane and inside the rectangle grown by ``tol_m``;
    otherwise it lies on something else (an object, a table leg). Areas on a surface count
    towards the class precision and recall of that surface's class; the geometry of the area
    with the largest extent on each surface is compared with the seen part (``coverage``).

    Parameters
    ----------
    centroid_m, half_m, quat_xyzw : numpy.ndarray
        (n, 3), (n, 3), (n, 4): the areas (half extents ``a b`` in plane, ``c`` thickness).
    classes : sequence of str
        (n,) class name per area.
    surfaces : sequence of Surface
    coverage : SurfaceCoverage, optional

    Returns
    -------
    dict
        ``surfaces``: per surface name ``{"class", "areas", "classes", "centroid_error_m",
        "extent_error_m"}`` (errors of the largest area against the seen part: the centroid
        distance in the plane and the largest difference of the half extents, sorted);
        ``off_surface``: class counts of the areas on no surface; ``precision`` and
        ``recall``: per class of the surfaces, over the areas on surfaces (``None`` where
        undefined).
    """
    c = check_array(centroid_m, "centroid_m", shape=(None, 3), finite=True)
    n = len(c)
    h = check_array(half_m, "half_m", shape=(n, 3), finite=True)
    q = check_array(quat_xyzw, "quat_xyzw", shape=(n, 4), finite=True)
    cls = [str(x) for x in classes]
    if len(cls) != n:
        raise InputError(f"classes: expected {n} names, got {len(cls)}")
    from scipy.spatial.transform import Rotation

    normals = Rotation.from_quat(q).as_matrix()[:, :, 2] if n else np.zeros((0, 3))
    cos_max = math.cos(math.radians(max_angle_deg))
    on = np.full(n, -1)
    for k, s in enumerate(surfaces):
        hit = _on_surface(c, s, tol_m, tol_m) & (np.abs(normals @ s.axes[:, 2]) >= cos_max)
        on[(on < 0) & hit] = k
    per: dict[str, dict] = {}
    for k, s in enumerate(surfaces):
        mine = np.flatnonzero(on == k)
        entry: dict = {"class": s.area_class, "areas": int(len(mine)),
                       "classes": sorted(cls[i] for i in mine)}  # fmt: skip
        seen = coverage.seen(k) if coverage is not None else None
        if len(mine) and seen is not None:
            big = mine[int(np.argmax(h[mine, 0] * h[mine, 1]))]
            d = (c[big] - seen[0]) @ s.axes[:, :2]
            entry["centroid_error_m"] = float(np.hypot(*d))
            entry["extent_error_m"] = float(
                np.max(np.abs(np.sort(h[big, :2])[::-1] - np.sort(seen[1])[::-1]))
            )
            entry["seen_half_m"] = [float(v) for v in np.sort(seen[1])[::-1]]
            entry["area_half_m"] = [float(v) for v in h[big, :2]]
        per[s.name] = entry
    truth = [surfaces[k].area_class if k >= 0 else None for k in on.tolist()]
    names = sorted({s.area_class for s in surfaces})
    precision: dict[str, float | None] = {}
    recall: dict[str, float | None] = {}
    for name in names:
        said = [i for i in range(n) if cls[i] == name and truth[i] is not None]
        true = [i for i in range(n) if truth[i] == name]
        precision[name] = (sum(truth[i] == name for i in said) / len(said)) if said else None
        recall[name] = (sum(cls[i] == name for i in true) / len(true)) if true else None
    off: dict[str, int] = {}
    for i in np.flatnonzero(on < 0).tolist():
        off[cls[i]] = off.get(cls[i], 0) + 1
    return {"surfaces": per, "off_surface": off, "precision": precision, "recall": recall}
