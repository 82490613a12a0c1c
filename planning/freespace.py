"""A coarse record of the space the depth camera has seen free (issue 16 item 3, library part).

The map holds obstacles only: space no feature covers may be free or never seen. A
:class:`FreeSpace` grid of cubic voxels (10 cm by default) over a box of the world keeps, per
voxel, a clamped log-odds count: every depth ray from the camera to its measured point lowers it
in each voxel it crosses before the end (:data:`FREE_STEP`) and raises it in the voxel of the
measured point (:data:`HIT_STEP`); a voxel no ray touched stays *unknown*. States: ``UNKNOWN``
(0), ``FREE`` (1: touched, count < 0), ``OCCUPIED`` (2: count > 0; 0 after both counts as
occupied: a surface seen once beats one ray through it). Rays are traversed exactly, voxel by
voxel (Amanatides & Woo 1987, "A fast voxel traversal algorithm for ray tracing",
Eurographics), in a compiled kernel; depth is subsampled every ``stride`` pixels.

Uses: goals at *frontiers* (:meth:`FreeSpace.frontiers`: free voxels with an unknown
face-neighbour), keeping the planner out of space never seen (:meth:`FreeSpace.state` of path
samples), and vetoing obstacles in space seen free.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = ["FREE", "FREE_STEP", "HIT_STEP", "OCCUPIED", "UNKNOWN", "FreeSpace", "veto_obstacles"]

UNKNOWN, FREE, OCCUPIED = 0, 1, 2
#: Log-odds steps (integers, clamped to +-``_CLAMP``): a pass through a voxel, a hit in it.
FREE_STEP, HIT_STEP = -1, 4
_CLAMP = 100


@njit(cache=True, nogil=True)
def _integrate(odds, touched, lo, voxel, origin, points, hit, free_step, hit_step, clamp):
    """Traverse each ray ``origin -> points[i]`` (world, metres) through the grid."""
    nx, ny, nz = odds.shape
    n_cells = 0
    for i in range(points.shape[0]):
        p = points[i]
        d0 = p[0] - origin[0]
        d1 = p[1] - origin[1]
        d2 = p[2] - origin[2]
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length <= 0.0:
            continue
        # the end voxel (the measured point); the ray is walked from the origin's voxel to it
        ex = int(np.floor((p[0] - lo[0]) / voxel))
        ey = int(np.floor((p[1] - lo[1]) / voxel))
        ez = int(np.floor((p[2] - lo[2]) / voxel))
        ix = int(np.floor((origin[0] - lo[0]) / voxel))
        iy = int(np.floor((origin[1] - lo[1]) / voxel))
        iz = int(np.floor((origin[2] - lo[2]) / voxel))
        dirs = (d0 / length, d1 / length, d2 / length)
        step = np.zeros(3, np.int64)
        tmax = np.full(3, np.inf)
        tdelta = np.full(3, np.inf)
        cell = (ix, iy, iz)
        for a in range(3):
            da = dirs[a]
            o = origin[a] - lo[a]
            if da > 0:
                step[a] = 1
                tmax[a] = ((cell[a] + 1) * voxel - o) / da
                tdelta[a] = voxel / da
            elif da < 0:
                step[a] = -1
                tmax[a] = (cell[a] * voxel - o) / da
                tdelta[a] = -voxel / da
        max_steps = abs(ex - ix) + abs(ey - iy) + abs(ez - iz) + 3
        for _ in range(max_steps):
            if ix == ex and iy == ey and iz == ez:
                break
            if 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz:
                v = odds[ix, iy, iz] + free_step
                odds[ix, iy, iz] = max(v, -clamp)
                touched[ix, iy, iz] = True
                n_cells += 1
            # the next voxel along the ray: through the nearest face
            if tmax[0] < tmax[1] and tmax[0] < tmax[2]:
                if tmax[0] > length:
                    break
                ix += step[0]
                tmax[0] += tdelta[0]
            elif tmax[1] < tmax[2]:
                if tmax[1] > length:
                    break
                iy += step[1]
                tmax[1] += tdelta[1]
            else:
                if tmax[2] > length:
                    break
                iz += step[2]
                tmax[2] += tdelta[2]
        if hit[i] and 0 <= ex < nx and 0 <= ey < ny and 0 <= ez < nz:
            v = odds[ex, ey, ez] + hit_step
            odds[ex, ey, ez] = min(v, clamp)
            touched[ex, ey, ez] = True
    return n_cells


class FreeSpace:
    """A voxel record of free, occupied and unknown space over an axis-aligned box.

    Parameters
    ----------
    lo_m, hi_m : array_like, shape (3,)
        Opposite corners of the box, world metres (``lo < hi``).
    voxel_m : float
        Edge of a voxel, metres (default 0.1).

    Attributes
    ----------
    odds : numpy.ndarray
        int16 (nx, ny, nz) clamped log-odds counts.
    touched : numpy.ndarray
        bool (nx, ny, nz): some ray reached the voxel.
    """

    def __init__(self, lo_m: Any, hi_m: Any, voxel_m: float = 0.1) -> None:
        lo = check_array(lo_m, "lo_m", shape=(3,), finite=True)
        hi = check_array(hi_m, "hi_m", shape=(3,), finite=True)
        if not (np.isfinite(voxel_m) and voxel_m > 0):
            raise InputError(f"voxel_m: expected a finite number > 0, got {voxel_m!r}")
        if (hi <= lo).any():
            raise InputError(
                f"lo_m < hi_m expected on every axis, got {lo.tolist()}, {hi.tolist()}"
            )
        shape = np.ceil((hi - lo) / voxel_m - 1e-9).astype(np.int64)
        if int(np.prod(shape)) > 200_000_000:
            raise InputError(f"grid of {shape.tolist()} voxels is too large (> 2e8)")
        self.lo = lo
        self.voxel = float(voxel_m)
        self.shape = tuple(int(s) for s in shape)
        self.hi = lo + shape * self.voxel
        self.odds = np.zeros(self.shape, np.int16)
        self.touched = np.zeros(self.shape, bool)

    def integrate(
        self,
        depth_m: Any,
        intrinsics: Any,
        T_world_camera: Any,
        *,
        stride: int = 4,
        max_range_m: float = 4.0,
    ) -> int:
        """Add one depth image: free space along every ray, occupied at its end.

        Parameters
        ----------
        depth_m : array_like
            (H, W) depth along the optical axis, metres; 0, NaN or inf = no return.
        intrinsics : object
            ``fx, fy, cx, cy`` (pixels), e.g. :class:`cans.imaging.frames.Intrinsics`.
        T_world_camera : array_like
            (4, 4) camera pose (optical frame: x right, y down, z forward).
        stride : int
            Every ``stride``-th row and column is used.
        max_range_m : float
            A return farther than this clears free space up to this range and marks no hit
            (Kinect-class depth is too noisy there to place a surface in a 10 cm voxel).

        Returns
        -------
        int
            Rays cast.
        """
        d = check_array(depth_m, "depth_m", ndim=2)
        T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
        if isinstance(stride, bool) or int(stride) != stride or stride < 1:
            raise InputError(f"stride: expected an integer >= 1, got {stride!r}")
        try:
            fx, fy, cx, cy = (float(getattr(intrinsics, k)) for k in ("fx", "fy", "cx", "cy"))
        except (AttributeError, TypeError, ValueError):
            raise InputError("intrinsics: expected fx, fy, cx, cy") from None
        rows, cols = np.mgrid[0 : d.shape[0] : stride, 0 : d.shape[1] : stride]
        z = d[rows, cols]
        ok = np.isfinite(z) & (z > 0)
        z, r, c = z[ok], rows[ok].astype(float), cols[ok].astype(float)
        rays = np.stack([(c - cx) / fx, (r - cy) / fy, np.ones_like(z)], axis=1)
        rng = z * np.linalg.norm(rays, axis=1)
        hit = rng <= max_range_m
        scale = np.where(hit, z, z * max_range_m / np.maximum(rng, 1e-12))
        pts = (rays * scale[:, None]) @ T[:3, :3].T + T[:3, 3]
        _integrate(
            self.odds, self.touched, self.lo, self.voxel, T[:3, 3].copy(),
            np.ascontiguousarray(pts), hit, FREE_STEP, HIT_STEP, _CLAMP,
        )  # fmt: skip
        return int(len(pts))

    def states(self) -> np.ndarray:
        """int8 (nx, ny, nz) grid of UNKNOWN / FREE / OCCUPIED."""
        out = np.zeros(self.shape, np.int8)
        out[self.touched & (self.odds < 0)] = FREE
        out[self.touched & (self.odds >= 0)] = OCCUPIED
        return out

    def index(self, points_m: Any) -> tuple[np.ndarray, np.ndarray]:
        """Voxel indices (n, 3) of world points and a bool (n,) mask of those inside the grid."""
        p = check_array(points_m, "points_m", shape=(None, 3), finite=True)
        idx = np.floor((p - self.lo) / self.voxel).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        return idx, inside

    def state(self, points_m: Any) -> np.ndarray:
        """int8 (n,) state of the voxel of each point; -1 outside the grid."""
        idx, inside = self.index(points_m)
        out = np.full(len(idx), -1, np.int8)
        st = self.states()
        j = idx[inside]
        out[inside] = st[j[:, 0], j[:, 1], j[:, 2]]
        return out

    def frontiers(self) -> np.ndarray:
        """(k, 3) world centres of the free voxels with an unknown face-neighbour inside the
        grid (the edge of the explored space), in index order."""
        st = self.states()
        free = st == FREE
        unknown = st == UNKNOWN
        near = np.zeros_like(free)
        for a in range(3):
            sl_lo = [slice(None)] * 3
            sl_hi = [slice(None)] * 3
            sl_lo[a] = slice(0, -1)
            sl_hi[a] = slice(1, None)
            near[tuple(sl_lo)] |= unknown[tuple(sl_hi)]
            near[tuple(sl_hi)] |= unknown[tuple(sl_lo)]
        idx = np.argwhere(free & near)
        return self.lo + (idx + 0.5) * self.voxel

    def save(self, path: Any) -> None:
        """Write the record to ``path`` (``.npz``: ``lo_m``, ``voxel_m``, ``odds``, ``touched``)."""
        np.savez_compressed(
            path, lo_m=self.lo, voxel_m=np.float64(self.voxel), odds=self.odds, touched=self.touched
        )

    @classmethod
    def load(cls, path: Any) -> FreeSpace:
        """Read a record written by :meth:`save`."""
        from cans.config.errors import DataError

        try:
            with np.load(path) as z:
                lo, voxel, odds, touched = z["lo_m"], float(z["voxel_m"]), z["odds"], z["touched"]
        except (OSError, KeyError, ValueError) as exc:
            raise DataError(f"{path}: not a free-space record ({exc})") from None
        if odds.shape != touched.shape or odds.ndim != 3:
            raise DataError(f"{path}: odds {odds.shape} and touched {touched.shape} differ")
        fs = cls(lo, lo + np.array(odds.shape) * voxel, voxel)
        fs.odds[...] = odds
        fs.touched[...] = touched
        return fs


def veto_obstacles(obstacles, free: FreeSpace, *, free_odds: int = -3, samples: int = 5):
    """Split obstacles into those kept and those lying wholly in space seen free.

    An obstacle is vetoed when every one of ``samples``**3 points spread over its body (the
    centre, and a regular grid over its box of half extents, rotated into the world) falls in a
    voxel of the grid whose count is at most ``free_odds`` (several rays passed through it and
    none ended there). A map feature there is a ghost: the depth saw through it. Points outside
    the grid, in unknown or occupied voxels keep the obstacle.

    Parameters
    ----------
    obstacles : sequence of Obstacle
        Map obstacles (:class:`cans.planning.obstacles.Obstacle`).
    free : FreeSpace
        The record.
    free_odds : int
        A voxel counts as confidently free at or below this log-odds count (< 0).
    samples : int
        Points per axis of the body grid (>= 1; 1 = the centre only).

    Returns
    -------
    kept, vetoed : list of Obstacle
    """
    from cans.planning.obstacles import to_obstacles

    if free_odds >= 0 or samples < 1:
        raise InputError(f"free_odds < 0 and samples >= 1 expected, got {free_odds}, {samples}")
    obs = to_obstacles(obstacles)
    g = np.linspace(-1.0, 1.0, samples) if samples > 1 else np.zeros(1)
    unit = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    kept, vetoed = [], []
    for ob in obs:
        pts = ob.center_m + (unit * ob.axes_m) @ ob.rotation.T
        idx, inside = free.index(pts)
        if not inside.all():
            kept.append(ob)
            continue
        o = free.odds[idx[:, 0], idx[:, 1], idx[:, 2]]
        t = free.touched[idx[:, 0], idx[:, 1], idx[:, 2]]
        (vetoed if bool((t & (o <= free_odds)).all()) else kept).append(ob)
    return kept, vetoed
