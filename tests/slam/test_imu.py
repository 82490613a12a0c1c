"""The visual-inertial UKF against the synthetic source's true trajectory and IMU (issue 14, item 1).

The odometry is simulated from the true relative poses (with noise drawn at the stated
covariance), the IMU is the synthetic source's own (noise and constant biases of the seed), so
the truth is independent of the filter.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError, SlamConfig
from cans.imaging.sources.synthetic import SyntheticSource
from cans.slam.covariance import is_positive_definite
from cans.slam.imu import ImuCheck, InertialUKF, check_imu_samples, level_from_accelerometer


@pytest.fixture(scope="module")
def orbit():
    src = SyntheticSource(3, frames=240)
    poses, stamps = src.trajectory()
    imu = [src.imu_for_frame(k) for k in range(len(stamps))]
    return src, poses, stamps, imu


def _noisy(rel, rng, sig_t, sig_r):
    out = rel.copy()
    out[:3, :3] = Rotation.from_rotvec(rng.normal(scale=sig_r, size=3)).as_matrix() @ rel[:3, :3]
    out[:3, 3] = rel[:3, 3] + rng.normal(scale=sig_t, size=3)
    return out


def _run(orbit, *, use_acc=True, every=1, sig_t=1e-3, sig_r=1e-4, corrupt=(), seed=0):
    src, poses, stamps, imu = orbit
    rng = np.random.default_rng(seed)
    T0 = level_from_accelerometer(imu[0])
    f = InertialUKF(SlamConfig(), T0, stamps[0], use_accelerometer=use_acc)
    info = np.diag([sig_r**-2] * 3 + [sig_t**-2] * 3)  # (ω, v) of T_cw
    est, accepted = [T0], []
    for k in range(1, len(stamps)):
        f.predict_imu(stamps[k], imu[k])
        if k % every == 0:
            rel = _noisy(np.linalg.inv(poses[k - every]) @ poses[k], rng, sig_t, sig_r)
            if k in corrupt:
                rel[:3, 3] += [0.05, 0.0, 0.0]  # a 5 cm odometry blunder
            accepted.append(f.update_odometry(rel, info))
            f.clone()
        est.append(f.state.T_world_camera)
        assert is_positive_definite(f.P)
    E = np.linalg.inv(np.array(est)[0]) @ np.array(est)
    G = np.linalg.inv(poses[0]) @ poses
    err_p = np.linalg.norm(E[:, :3, 3] - G[:, :3, 3], axis=1)
    err_r = np.degrees(
        [
            Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()
            for a, b in zip(E, G, strict=True)
        ]
    )
    return f, err_p, err_r, accepted


def test_biases_converge_to_the_sources_biases(orbit):
    src = orbit[0]
    f, err_p, err_r, _ = _run(orbit)
    bias = src.imu_bias
    # measured: gyro bias within 5e-4 rad/s of the truth (the truth is up to 7.8e-3; the
    # odometry's 1e-4 rad per frame alone allows ~2e-4 over 240 frames)
    assert np.allclose(f.gyro_bias_rps, bias["gyro_rad_s"], atol=1e-3)
    assert abs(f.accel_bias_mps2[2] - bias["accel_m_s2"][2]) < 0.02
    assert err_p[-1] < 0.01 and err_r.max() < 0.3
    assert f.gated == 0 and f.guard.repairs == 0


def test_accelerometer_carries_the_pose_between_sparse_odometry(orbit):
    # odometry every 10th frame (3 Hz): between updates the accelerometer integrates the
    # motion, the gyro-only filter has constant velocity; measured final errors 0.9 mm vs 3.4 cm
    _, with_acc, _, _ = _run(orbit, every=10)
    _, without, _, _ = _run(orbit, every=10, use_acc=False)
    late = slice(60, None)  # after the velocity and biases settled
    assert np.sqrt(np.mean(with_acc[late] ** 2)) < 0.5 * np.sqrt(np.mean(without[late] ** 2))


def test_gate_rejects_an_odometry_blunder(orbit):
    f, err_p, _, accepted = _run(orbit, corrupt={120, 180})
    assert f.gated == 2
    assert not accepted[119] and not accepted[179]
    assert sum(accepted) == len(accepted) - 2
    assert err_p[-1] < 0.01


def test_imu_gaps_and_bad_rows_do_not_break_the_filter(orbit):
    src, poses, stamps, imu = orbit
    f = InertialUKF(SlamConfig(), level_from_accelerometer(imu[0]), stamps[0])
    for k in range(1, 60):
        rows = imu[k].copy()
        if k == 10:
            rows = rows[::-1]  # backward stamps: all but the newest dropped
        if k == 20:
            rows[:, 1] = np.nan  # a NaN gyro
        if k == 30:
            rows[:, 4:7] = np.nan  # accelerometer missing
        if k == 40:
            rows[:, 0] = np.nan  # broken stamps
        if 45 <= k < 50:
            rows = rows[:0]  # a gap in the IMU
        f.predict_imu(stamps[k], rows)
        rel = np.linalg.inv(poses[k - 1]) @ poses[k]
        f.update_odometry(rel, np.diag([1e8] * 3 + [1e6] * 3))
        f.clone()
        assert np.all(np.isfinite(f.x)) and is_positive_definite(f.P)
    c = f.imu_counts
    assert c.not_after_previous >= 1 and c.gyro_nan == len(imu[20])
    assert c.nonfinite_stamp == len(imu[40]) and c.accel_nan == len(imu[30])
    err = np.linalg.inv(poses[0]) @ poses[59]
    est = np.linalg.inv(level_from_accelerometer(imu[0])) @ f.state.T_world_camera
    assert np.linalg.norm(est[:3, 3] - err[:3, 3]) < 0.02
    with pytest.raises(InputError, match="stamp_s"):
        f.predict_imu(float("nan"), imu[1])
    with pytest.raises(InputError, match="imu samples"):
        check_imu_samples(np.zeros((3, 6)), 0.0)


def test_check_imu_samples_orders_and_counts():
    rows = np.array(
        [
            [0.01, 0, 0, 0, 0, 0, 9.8],
            [0.02, 0, 0, 0, np.nan, np.nan, np.nan],
            [0.02, 0, 0, 0, 0, 0, 9.8],  # stuck stamp
            [0.015, 0, 0, 0, 0, 0, 9.8],  # backward
            [np.inf, 0, 0, 0, 0, 0, 9.8],
            [0.03, np.nan, 0, 0, 0, 0, 9.8],
            [0.04, 0, 0, 0, 0, 0, 9.8],
        ]
    )
    c = ImuCheck()
    out = check_imu_samples(rows, 0.0, c)
    assert out[:, 0].tolist() == [0.01, 0.02, 0.04]
    assert c.as_dict() == {
        "nonfinite_stamp": 1,
        "not_after_previous": 2,
        "gyro_nan": 1,
        "accel_nan": 1,
    }


def test_levelling_puts_the_specific_force_up():
    R_wc = Rotation.from_euler("xyz", [0.2, -0.1, 0.7]).as_matrix()
    f_cam = R_wc.T @ np.array([0.0, 0.0, 9.80665])  # at rest: +g along world up
    rows = np.column_stack([np.arange(1, 4) / 100, np.zeros((3, 3)), np.tile(f_cam, (3, 1))])
    T = level_from_accelerometer(rows)
    assert np.allclose(T[:3, :3] @ f_cam, [0, 0, 9.80665], atol=1e-9)
    # no accelerometer: the level-camera frame
    rows[:, 4:7] = np.nan
    assert np.allclose(level_from_accelerometer(rows)[:3, :3] @ [0, 0, 1], [1, 0, 0])
