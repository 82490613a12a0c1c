"""Covariance repair and the UKF's guard against an indefinite or non-finite P (issue 14, item 5)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import SlamConfig
from cans.slam.covariance import CovarianceGuard, is_positive_definite, repair_covariance
from cans.slam.ukf import MAX_ATTITUDE_SIGMA_RAD, MAX_RATE_SIGMA_RPS, PoseUKF


def test_repair_leaves_a_positive_definite_matrix_and_fixes_an_indefinite_one():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + 1e-3 * np.eye(6)
    out, action = repair_covariance(P)
    assert action == "ok" and np.allclose(out, P)
    # an indefinite matrix (one eigenvalue negative): its positive eigenpairs survive
    w, V = np.linalg.eigh(P)
    w[0] = -5.0
    bad = (V * w) @ V.T
    assert not is_positive_definite(bad)
    out, action = repair_covariance(bad)
    assert action == "repaired" and is_positive_definite(out)
    w2, V2 = np.linalg.eigh(out)
    assert np.allclose(w2[1:], w[1:], rtol=1e-9)
    assert 0 < w2[0] < 1e-9 * w.max()
    # asymmetric by more than rounding: symmetrised
    asym = P.copy()
    asym[0, 1] += 1e-3
    assert not is_positive_definite(asym)
    out, _ = repair_covariance(asym)
    assert np.allclose(out, out.T)
    out, action = repair_covariance(np.full((3, 3), np.nan))
    assert action == "nonfinite"
    with pytest.raises(ValueError, match="square"):
        repair_covariance(np.zeros((2, 3)))


def test_guard_counts_and_logs_one_line_per_event(caplog):
    g = CovarianceGuard(np.eye(2), name="t")
    with caplog.at_level(logging.WARNING, logger="cans.slam.covariance"):
        P, a = g.check(np.array([[1.0, 2.0], [2.0, 1.0]]), "here")
        assert a == "repaired" and is_positive_definite(P)
        P, a = g.check(np.array([[np.inf, 0.0], [0.0, 1.0]]), "there")
        assert a == "reset" and np.array_equal(P, np.eye(2))
        g.check(np.eye(2), "fine")
    assert (g.repairs, g.resets) == (1, 1)
    assert len(caplog.records) == 2
    assert "here" in caplog.records[0].getMessage() and "there" in caplog.records[1].getMessage()


def test_long_blind_predictions_keep_the_filter_alive():
    """Keyframe-like gaps (0.7 s) with no motion input for many steps, interleaved with large
    odometry steps: the old filter raised LinAlgError in its sigma points (tum_fr3_cabinet
    after 11 frames); P must stay positive definite and bounded, the pose finite."""
    f = PoseUKF(SlamConfig())
    rng = np.random.default_rng(0)
    t = 0.0
    for k in range(60):
        t += 0.67
        if k % 5 == 4:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.15, size=3)).as_matrix()
            T[:3, 3] = rng.normal(scale=0.1, size=3)
            f.predict(t, T_prev_curr=T)
        else:
            f.predict(t)
        assert is_positive_definite(f.P), k
        assert np.all(np.isfinite(f.x))
        d = np.sqrt(np.diag(f.P))
        assert np.all(d[6:9] <= MAX_ATTITUDE_SIGMA_RAD * (1 + 1e-9))
        assert np.all(d[9:12] <= MAX_RATE_SIGMA_RPS * (1 + 1e-9))
    assert f.spread_bounded > 0
    assert f.last_motion in ("odometry", "constant_velocity")


def test_a_non_finite_covariance_is_reset_and_the_step_continues():
    f = PoseUKF(SlamConfig())
    f.predict(0.1)
    f._ukf.P[0, 0] = np.nan  # as if a bad update had corrupted it
    f.predict(0.2)
    assert f.guard.resets == 1 and is_positive_definite(f.P)
    assert np.all(np.isfinite(f.x))


def test_move_world_re_expresses_the_pose_and_keeps_the_uncertainty_shape():
    from cans.slam.imu import InertialUKF

    C = np.eye(4)
    C[:3, :3] = Rotation.from_euler("zyx", [0.7, -0.2, 0.1]).as_matrix()
    C[:3, 3] = [1.0, -2.0, 0.5]
    rng = np.random.default_rng(1)
    for f in (PoseUKF(SlamConfig()), InertialUKF(SlamConfig())):
        for k in range(1, 6):  # some motion and uncertainty first
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.05, size=3)).as_matrix()
            T[:3, 3] = rng.normal(scale=0.02, size=3)
            if isinstance(f, PoseUKF):
                f.predict(k / 30, T_prev_curr=T)
            else:
                f.predict_imu(k / 30, None)
                f.update_odometry(T, np.diag([1e6] * 6))
                f.clone()
        before = f.state
        f.move_world(C)
        after = f.state
        assert np.allclose(after.T_world_camera, C @ before.T_world_camera, atol=1e-9)
        assert np.allclose(after.velocity_mps, C[:3, :3] @ before.velocity_mps, atol=1e-9)
        # the position covariance turns with the world: same eigenvalues
        assert np.allclose(
            np.linalg.eigvalsh(after.covariance[:3, :3]),
            np.linalg.eigvalsh(before.covariance[:3, :3]),
            rtol=1e-6,
        )
        assert is_positive_definite(f.P)
