"""The filter's front end (cans.slam.frontend) against closed-form truths."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config.errors import InputError
from cans.slam.frontend import (
    R_WORLD_OPTICAL,
    inflate_centroid_sigmas,
    initial_pose,
    pose_sigma_m,
    select_update,
)


def _imu_at_rest(R_world_camera: np.ndarray, n: int = 20) -> np.ndarray:
    """IMU rows of a camera at rest: specific force = R^T (0, 0, +g) in the camera frame."""
    f = R_world_camera.T @ np.array([0.0, 0.0, 9.80665])
    rows = np.zeros((n, 7))
    rows[:, 0] = np.arange(n) / 100.0
    rows[:, 4:7] = f
    return rows


def test_level_camera_looks_along_x_with_z_up():
    T = initial_pose("camera", None)
    assert np.allclose(T[:3, :3], R_WORLD_OPTICAL)
    # the optical axis (camera z) is world +x, camera y (down) is world -z
    assert np.allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(T[:3, :3] @ [0, 1, 0], [0, 0, -1])
    assert np.allclose(T[:3, 3], 0)


@pytest.mark.parametrize("pitch_deg", [-30.0, -10.0, 0.0, 15.0])
def test_gravity_levels_a_pitched_camera(pitch_deg):
    # a camera pitched about its own x axis: truth R_world_camera = R_level * Rx(pitch)
    R = R_WORLD_OPTICAL @ Rotation.from_euler("x", pitch_deg, degrees=True).as_matrix()
    T = initial_pose("gravity", _imu_at_rest(R))
    up_cam = T[:3, :3].T @ [0, 0, 1]
    assert np.allclose(up_cam, R.T @ [0, 0, 1], atol=1e-9)  # the world's up, seen right
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_gravity_keeps_the_assumption_without_a_usable_accelerometer():
    gyro_only = _imu_at_rest(R_WORLD_OPTICAL)
    gyro_only[:, 4:7] = np.nan
    assert np.allclose(initial_pose("gravity", gyro_only)[:3, :3], R_WORLD_OPTICAL)
    moving = _imu_at_rest(R_WORLD_OPTICAL) * 2.0  # 2 g: not at rest
    assert np.allclose(initial_pose("gravity", moving)[:3, :3], R_WORLD_OPTICAL)
    with pytest.raises(InputError, match="mode"):
        initial_pose("sideways", None)
    with pytest.raises(InputError, match="imu"):
        initial_pose("gravity", np.zeros((3, 5)))


def test_pose_sigma_adds_the_attitude_lever_arm():
    P = np.zeros((12, 12))
    P[:3, :3] = np.diag([0.01**2] * 3)  # 1 cm
    P[6:9, 6:9] = np.diag([0.002**2] * 3)  # 2 mrad
    assert pose_sigma_m(P) == pytest.approx(0.01)
    c = np.array([[0.0, 0.0, 2.0], [3.0, 4.0, 0.0]])
    assert np.allclose(pose_sigma_m(P, c), [0.01 + 0.002 * 2, 0.01 + 0.002 * 5])
    with pytest.raises(InputError, match="covariance"):
        pose_sigma_m(np.eye(3))


def test_inflation_is_root_sum_square_on_the_centroid_only():
    metrics = ["x", "y", "z", "a", "L"]
    sig = np.array([[0.03, 0.03, 0.03, 0.1, 5.0], [0.0, 0.0, 0.0, 0.2, 6.0]])
    out = inflate_centroid_sigmas(sig, metrics, np.array([0.04, 0.01]))
    assert np.allclose(out[0, :3], 0.05) and np.allclose(out[1, :3], 0.01)
    assert np.array_equal(out[:, 3:], sig[:, 3:])
    assert out is not sig and sig[0, 0] == 0.03  # the input is not modified
    with pytest.raises(InputError, match="sigmas"):
        inflate_centroid_sigmas(sig, metrics[:3], 0.1)


def test_select_update_keeps_the_most_certain_ellipsoids():
    accepted = np.array([True, True, True, False, True, True])
    kinds = ["ellipsoid", "prism", "ellipsoid", "ellipsoid", "ellipsoid", "ellipsoid"]
    sig = np.array([0.05, 0.001, 0.02, 0.001, 0.02, 0.03])
    use = select_update(accepted, kinds, sig, 2)
    # prisms and rejected pairs never; of 0.05 / 0.02 / 0.02 / 0.03 the two 0.02 (pair order)
    assert use.tolist() == [False, False, True, False, True, False]
    assert select_update(accepted, kinds, sig, 10).tolist() == [
        True, False, True, False, True, True,
    ]  # fmt: skip
    assert not select_update(accepted, kinds, sig, 0).any()
    with pytest.raises(InputError, match="max_features"):
        select_update(accepted, kinds, sig, -1)
    with pytest.raises(InputError, match="one entry per pair"):
        select_update(accepted, kinds[:2], sig, 1)
