"""The filter's front end around association: the first pose, pose-inflated uncertainties and
the choice of the observations that update the filter.

These are the small decisions the SLAM and match agents take per frame, as pure functions on
arrays so that they are tested here rather than through a bus:

- :func:`initial_pose`: the first camera's pose in the run's world (z up), levelled by the
  accelerometer when there is one (``slam.initial_attitude = "gravity"``);
- :func:`pose_sigma_m`: the position uncertainty the pose adds to an observed centroid once it
  is globalised (the position's, plus the attitude's lever arm over the centroid's range);
- :func:`inflate_centroid_sigmas`: that uncertainty combined with the observation's own;
- :func:`select_update`: which gated pairs update the filter (ellipsoids only, the most
  certain first, at most ``max_features``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.metrics import CENTROID
from cans.config.validation import check_array

__all__ = [
    "R_WORLD_OPTICAL",
    "inflate_centroid_sigmas",
    "initial_pose",
    "pose_sigma_m",
    "select_update",
]

#: Camera optical axes (x right, y down, z forward) expressed in a z-up world looking along +x.
R_WORLD_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

#: Specific force magnitudes accepted as "at rest" for levelling, m/s^2 (gravity ± 18 %).
_REST_ACCEL_RANGE = (8.0, 11.6)


def initial_pose(mode: str, imu: np.ndarray | None) -> np.ndarray:
    """(4, 4) ``T_world_camera`` of the first camera in the run's world.

    The world is the first camera's, turned so that z is up and x is the camera's forward
    direction (:data:`R_WORLD_OPTICAL`, the level-camera assumption). With ``mode ==
    "gravity"`` and accelerometer samples whose mean magnitude is that of gravity at rest, the
    camera's measured up direction replaces the assumption (its forward direction is kept as
    far as it is horizontal); a gyro-only IMU (accelerometer NaN) leaves the assumption.

    Parameters
    ----------
    mode : {"camera", "gravity"}
        ``slam.initial_attitude``.
    imu : numpy.ndarray or None
        (n, 7) IMU rows ``t wx wy wz ax ay az`` (camera frame; rad/s, m/s^2) up to the first
        frame, or None.
    """
    if mode not in ("gravity", "camera"):
        raise InputError(f"mode: expected 'gravity' or 'camera', got {mode!r}")
    T = np.eye(4)
    T[:3, :3] = R_WORLD_OPTICAL
    if imu is None:
        return T
    rows = check_array(imu, "imu", shape=(None, 7))
    acc_rows = rows[:, 4:7][np.all(np.isfinite(rows[:, 4:7]), axis=1)]
    if mode == "gravity" and len(acc_rows):
        acc = acc_rows.mean(axis=0)
        n = float(np.linalg.norm(acc))
        if _REST_ACCEL_RANGE[0] < n < _REST_ACCEL_RANGE[1]:
            up_cam = acc / n  # specific force at rest points up
            fwd = np.array([0.0, 0.0, 1.0]) - up_cam[2] * up_cam
            if np.linalg.norm(fwd) > 1e-3:
                fwd /= np.linalg.norm(fwd)
                left = np.cross(up_cam, fwd)
                # rows: world axes expressed in the camera frame
                T[:3, :3] = np.vstack([fwd, left, up_cam])
    return T


def pose_sigma_m(covariance: np.ndarray, centroid_camera_m: np.ndarray | None = None) -> Any:
    """One-sigma position uncertainty (m) that the pose adds to a globalised centroid.

    The position's RMS sigma ``sqrt(trace(P_pp) / 3)``, plus, when the centroids are given, the
    attitude's RMS sigma (rad) times each centroid's range from the camera (the lever arm).

    Parameters
    ----------
    covariance : numpy.ndarray
        (12, 12) state covariance, order ``p v θ ω`` (m, m/s, rad, rad/s).
    centroid_camera_m : numpy.ndarray, optional
        (n, 3) centroids in the camera frame, m.

    Returns
    -------
    float or numpy.ndarray
        A float without centroids, else (n,) sigmas.
    """
    P = check_array(covariance, "covariance", shape=(12, 12), finite=True)
    pos = float(np.sqrt(max(np.trace(P[:3, :3]) / 3, 0.0)))
    if centroid_camera_m is None:
        return pos
    c = check_array(centroid_camera_m, "centroid_camera_m", shape=(None, 3))
    att = float(np.sqrt(max(np.trace(P[6:9, 6:9]) / 3, 0.0)))
    return pos + att * np.linalg.norm(c, axis=1)


def inflate_centroid_sigmas(
    sigmas: np.ndarray, metrics: Sequence[str], pose_sigma: Any
) -> np.ndarray:
    """``sigmas`` with the centroid columns combined with the pose's sigma (root sum square).

    Parameters
    ----------
    sigmas : numpy.ndarray
        (n, m) observation uncertainties, one column per metric of ``metrics``.
    metrics : sequence of str
        The metric names of the columns; ``x y z`` are inflated, the others kept.
    pose_sigma : float or numpy.ndarray
        A scalar or (n,) sigmas (:func:`pose_sigma_m`), m.

    Returns
    -------
    numpy.ndarray
        A new (n, m) array.
    """
    sig = np.array(sigmas, dtype=np.float64)
    names = list(metrics)
    if sig.ndim != 2 or sig.shape[1] != len(names):
        raise InputError(f"sigmas: expected (n, {len(names)}), got shape {sig.shape}")
    for j, name in enumerate(names):
        if name in CENTROID:
            sig[:, j] = np.hypot(sig[:, j], pose_sigma)
    return sig


def select_update(
    accepted: np.ndarray, kinds: Sequence[str], sigma_max: np.ndarray, max_features: int
) -> np.ndarray:
    """Which gated pairs update the filter.

    Only ellipsoids localise (patches are not unique, thesis III.A.4); of those, when more than
    ``max_features`` passed the gate, the ones with the smallest largest sigma are kept (ties in
    pair order).

    Parameters
    ----------
    accepted : numpy.ndarray
        (k,) bool, the pairs that passed the gate.
    kinds : sequence of str
        (k,) kind of each pair's observation.
    sigma_max : numpy.ndarray
        (k,) largest centroid sigma of each pair's observation, m.
    max_features : int
        Most pairs kept (>= 0).

    Returns
    -------
    numpy.ndarray
        (k,) bool mask of the pairs to update with.
    """
    ok = np.asarray(accepted, dtype=bool)
    s = np.asarray(sigma_max, dtype=np.float64)
    if len(kinds) != len(ok) or s.shape != ok.shape:
        raise InputError(
            f"accepted, kinds, sigma_max: expected one entry per pair, got {len(ok)}, "
            f"{len(kinds)}, {s.shape}"
        )
    if isinstance(max_features, bool) or int(max_features) != max_features or max_features < 0:
        raise InputError(f"max_features: expected an integer >= 0, got {max_features!r}")
    use = ok & np.array([k == "ellipsoid" for k in kinds], dtype=bool)
    if use.sum() > max_features:
        best = np.argsort(np.where(use, s, np.inf), kind="stable")
        use = np.zeros_like(use)
        use[best[: int(max_features)]] = True
    return use
