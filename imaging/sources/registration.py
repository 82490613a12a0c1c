"""Depth-to-colour registration: depth maps of a separate depth camera into the colour camera."""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = ["register_depth_to_color"]


def register_depth_to_color(
    depth_m: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    T_color_depth: np.ndarray,
    color_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """Re-project a depth image into the colour camera (depth-to-colour registration).

    Each valid depth pixel ``(u, v)`` with depth ``z`` is back-projected,
    ``p_d = z K_depth⁻¹ [u, v, 1]ᵀ``, moved into the colour camera, ``p_c = T_color_depth p_d``,
    and projected, ``[u', v'] = π(K_color p_c)``, rounded to the nearest colour pixel; where
    several points land on one pixel the nearest (smallest ``z_c``) wins (a z-buffer), as in
    the OpenNI/PrimeSense registration [1]_. Colour pixels nothing lands on are 0 (invalid).
    When the cameras coincide (equal ``K``, identity transform, same size) the depth is
    returned unchanged: the fast path for pre-registered sources (TUM, OpenNI, synthetic).

    Parameters
    ----------
    depth_m : numpy.ndarray
        float (H, W), metres along the depth camera's optical axis, 0 or NaN = invalid.
    K_depth, K_color : numpy.ndarray
        (3, 3) pinhole camera matrices of the depth and colour cameras.
    T_color_depth : numpy.ndarray
        (4, 4) rigid transform mapping depth-camera coordinates to colour-camera coordinates.
    color_shape : tuple of int, optional
        (rows, cols) of the colour image; the depth image's shape by default.

    Returns
    -------
    numpy.ndarray
        float32 ``color_shape``, metres along the colour camera's optical axis, 0 = invalid.

    References
    ----------
    .. [1] K. Khoshelham, S. O. Elberink, "Accuracy and resolution of Kinect depth data for
       indoor mapping applications", Sensors 12(2), 2012 (the Kinect's depth/colour geometry).
    """
    from cans.imaging.frames import check_depth_image, check_pose

    depth = check_depth_image(depth_m)
    Kd = check_array(K_depth, "K_depth", shape=(3, 3), finite=True)
    Kc = check_array(K_color, "K_color", shape=(3, 3), finite=True)
    T = check_pose(T_color_depth, "T_color_depth")
    for name, K in (("K_depth", Kd), ("K_color", Kc)):
        if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"{name}: expected a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    shape = depth.shape if color_shape is None else tuple(int(s) for s in color_shape)
    if len(shape) != 2 or min(shape) <= 0:
        raise InputError(f"color_shape: expected (rows, cols) > 0, got {color_shape!r}")
    if shape == depth.shape and np.array_equal(Kd, Kc) and np.array_equal(T, np.eye(4)):
        return depth
    rows, cols = np.nonzero(depth)
    z = depth[rows, cols].astype(np.float64)
    yn = (rows - Kd[1, 2]) / Kd[1, 1]
    xn = (cols - Kd[0, 2] - Kd[0, 1] * yn) / Kd[0, 0]
    x, y = xn * z, yn * z
    pc = T[:3, :3] @ np.vstack([x, y, z]) + T[:3, 3:4]
    zc = pc[2]
    ahead = zc > 1e-9
    pc, zc = pc[:, ahead], zc[ahead]
    u = np.rint(Kc[0, 0] * pc[0] / zc + Kc[0, 1] * pc[1] / zc + Kc[0, 2]).astype(np.int64)
    v = np.rint(Kc[1, 1] * pc[1] / zc + Kc[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    u, v, zc = u[inside], v[inside], zc[inside]
    out = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(out, v * shape[1] + u, zc)
    out[~np.isfinite(out)] = 0.0
    return out.reshape(shape).astype(np.float32)
