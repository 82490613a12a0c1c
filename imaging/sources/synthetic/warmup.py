"""A small fixed RGB-D frame for warm-ups: agents run their real code path on it once, so that
numba's kernels are loaded (or compiled) before the first real frame."""

from __future__ import annotations

import numpy as np

from cans.imaging.frames import Intrinsics, RGBDFrame

__all__ = ["warm_up_frame"]


def warm_up_frame(shift_px: int = 0, *, index: int = 0, stamp_s: float = 0.0) -> RGBDFrame:
    """A small synthetic RGB-D frame for warm-ups: 120×160, uint8 RGB and float32 depth (the
    dtypes of every source, so numba's kernels for them are the ones loaded; they are compiled
    per type, not per size).

    The scene: a textured wall 3 m away, a red ball 1.2 m away and a green box 1.8 m away, seen
    by a pinhole camera (fx = fy = 130 px), a border of invalid depth (0) around it. With
    ``shift_px`` the scene moves that many pixels to the right (a second view for odometry).
    Deterministic (a fixed seed).
    """
    h, w = 120, 160
    rng = np.random.default_rng(7)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    u = u - shift_px
    tex = rng.integers(0, 40, size=(h, w + 64))[:, 32 - shift_px : 32 - shift_px + w]
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[..., 0] = 120 + tex
    rgb[..., 1] = 110 + tex
    rgb[..., 2] = 100 + (u.astype(np.int64) * 7 % 50)
    depth = np.full((h, w), 3.0)
    ball = (u - 55) ** 2 + (v - 60) ** 2 <= 22**2
    dz = np.sqrt(np.clip(22**2 - (u - 55) ** 2 - (v - 60) ** 2, 0, None)) / 130 * 1.2
    depth[ball] = 1.2 - dz[ball]
    rgb[ball] = (200, 30, 30)
    box = (np.abs(u - 115) <= 18) & (np.abs(v - 55) <= 25)
    depth[box] = 1.8
    rgb[box] = (30, 180, 40)
    depth[:4] = depth[-4:] = 0.0
    depth[:, :4] = depth[:, -4:] = 0.0
    K = Intrinsics(fx=130.0, fy=130.0, cx=79.5, cy=59.5, width=w, height=h)
    return RGBDFrame(
        index=index, stamp_s=stamp_s, rgb=rgb, depth_m=depth.astype(np.float32), intrinsics=K
    )
