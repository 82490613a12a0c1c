"""The rotation-vector UKF: manifold hooks, motion models and a NEES consistency test."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from cans.config import InputError, SlamConfig
from cans.slam.ukf import PoseUKF, _sigma_subtract, rotation_mean, state_add, state_residual


def _random_state(rng):
    x = rng.normal(size=12)
    x[6:9] = Rotation.random(random_state=rng.integers(1 << 30)).as_rotvec() * 0.9
    return x


def test_state_add_and_residual_are_inverse():
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = _random_state(rng)
        d = rng.normal(scale=0.3, size=12)
        assert np.allclose(state_residual(state_add(x, d), x), d, atol=1e-9)
        # the sigma-point subtract must be the inverse of state_add
        assert np.allclose(_sigma_subtract(x, -d), state_add(x, d))
        assert np.allclose(state_residual(_sigma_subtract(x, d), x), -d, atol=1e-9)


def test_rotation_mean_of_symmetric_set():
    base = Rotation.from_rotvec([0.3, -0.2, 0.5])
    offs = Rotation.from_rotvec(np.vstack([np.eye(3) * 0.2, -np.eye(3) * 0.2]))
    rv = (offs * base).as_rotvec()
    m = rotation_mean(rv, np.full(6, 1 / 6))
    assert (Rotation.from_rotvec(m) * base.inv()).magnitude() < 1e-3


def _circle_pose(k: int, n: int) -> np.ndarray:
    a = 2 * np.pi * k / n
    T = np.eye(4)
    T[:3, 3] = [np.cos(a), np.sin(a), 0.1 * np.sin(2 * a)]
    T[:3, :3] = Rotation.from_euler("zyx", [a, 0.1 * np.sin(a), 0.05]).as_matrix()
    return T


def _inv(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def test_noise_free_odometry_tracks_exactly():
    f = PoseUKF(SlamConfig(), _circle_pose(0, 100), 0.0)
    for k in range(1, 100):
        u = _inv(_circle_pose(k - 1, 100)) @ _circle_pose(k, 100)
        f.predict(k / 30, T_prev_curr=u)
    # the unscented transform shrinks R·Δp slightly by the attitude spread: sub-millimetre here
    assert np.allclose(f.state.T_world_camera, _circle_pose(99, 100), atol=1e-3)
    P = f.P
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_constant_velocity_and_gyro_prediction():
    f = PoseUKF(SlamConfig())
    for k in range(1, 11):
        f.predict(0.01 * k, gyro_rps=np.array([0.0, 0.0, 0.5]))
    rv = Rotation.from_matrix(f.state.T_world_camera[:3, :3]).as_rotvec()
    assert np.allclose(rv, [0, 0, 0.05], atol=1e-6)
    for k in range(11, 21):
        f.predict(0.01 * k)  # constant rate continues
    rv = Rotation.from_matrix(f.state.T_world_camera[:3, :3]).as_rotvec()
    assert np.allclose(rv, [0, 0, 0.1], atol=1e-3)
    f.predict(0.15)  # out-of-order time: no propagation, state stays finite
    assert f.stamp_s == pytest.approx(0.2) and np.all(np.isfinite(f.x))
    with pytest.raises(InputError, match="stamp_s"):
        f.predict(float("nan"))
    with pytest.raises(InputError, match="T_prev_curr"):
        f.predict(3.0, T_prev_curr=np.eye(3))


def test_centroid_update_pulls_toward_the_truth():
    cfg = SlamConfig(q_position=1e-4, r_position=1e-4)
    f = PoseUKF(cfg)
    f._ukf.P[:3, :3] = np.eye(3) * 0.01
    true_T = np.eye(4)
    true_T[:3, 3] = [0.1, -0.05, 0.02]
    landmarks = np.array([[1.0, 0, 2], [-1, 0.5, 3], [0, -1, 1.5], [0.5, 0.5, 2.5]])
    z = (landmarks - true_T[:3, 3]) @ true_T[:3, :3]
    d2 = f.innovations(z, landmarks)
    assert np.all(d2 > 0)
    f.update_centroids(z, landmarks)
    err = np.linalg.norm(f.state.position_m - true_T[:3, 3])
    assert err < 0.01
    with pytest.raises(InputError, match="map_world_m"):
        f.update_centroids(z, landmarks[:2])


def test_nees_is_consistent_on_a_simulated_run():
    """NEES of position and attitude, averaged over Monte Carlo runs (Bar-Shalom, Li &
    Kirubarajan 2001, sec. 5.4): at most time steps inside the two-sided 95 % chi-square bounds,
    and on average close to the 6 degrees of freedom."""
    cfg = SlamConfig(q_position=1e-6, q_attitude=1e-5, r_position=4e-4)
    n_runs, n_steps = 10, 30
    rng = np.random.default_rng(7)
    landmarks = rng.uniform([-3, -3, -1], [3, 3, 1], size=(12, 3))
    nees = np.zeros((n_runs, n_steps))
    for run in range(n_runs):
        T_true = _circle_pose(0, n_steps)
        f = PoseUKF(cfg, T_true, 0.0)
        f._ukf.P = np.diag([1e-8] * 3 + [1e-4] * 3 + [1e-8] * 3 + [1e-2] * 3)
        for k in range(1, n_steps + 1):
            T_next = _circle_pose(k, n_steps)
            u = _inv(T_true) @ T_next
            noisy = u.copy()
            noisy[:3, 3] += rng.normal(0, np.sqrt(cfg.q_position), 3)
            dtheta = rng.normal(0, np.sqrt(cfg.q_attitude), 3)
            # world-frame attitude noise, as the filter models it
            R_true_next = T_next[:3, :3]
            R_noisy_world = Rotation.from_rotvec(dtheta).as_matrix() @ (
                f.state.T_world_camera[:3, :3] @ u[:3, :3]
            )
            noisy[:3, :3] = f.state.T_world_camera[:3, :3].T @ R_noisy_world
            f.predict(k / 30, T_prev_curr=noisy)
            T_true = T_next
            vis = landmarks[:4]
            z = (vis - T_true[:3, 3]) @ R_true_next + rng.normal(0, np.sqrt(cfg.r_position), (4, 3))
            f.update_centroids(z, vis)
            s = f.state
            e = np.concatenate(
                [
                    s.position_m - T_true[:3, 3],
                    (
                        Rotation.from_matrix(s.T_world_camera[:3, :3])
                        * Rotation.from_matrix(R_true_next).inv()
                    ).as_rotvec(),
                ]
            )
            idx = [0, 1, 2, 6, 7, 8]
            P = s.covariance[np.ix_(idx, idx)]
            nees[run, k - 1] = e @ np.linalg.solve(P, e)
    per_step = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 6 * n_runs) / n_runs
    inside = np.mean((per_step > lo) & (per_step < hi))
    assert inside >= 0.85, (inside, per_step)
    assert 4.5 < nees.mean() < 7.5, nees.mean()


def test_quaternion_of_a_matrix_is_scipys():
    from cans.slam.ukf import quat_from_matrix

    rng = np.random.default_rng(9)
    vecs = list(rng.normal(size=(200, 3)))
    # near pi about each axis and the identity: every branch of the method
    vecs += [np.array(v) * (np.pi - 1e-9) for v in np.eye(3)] + [np.zeros(3), [1e-12, 0, 0]]
    for v in vecs:
        R = Rotation.from_rotvec(v).as_matrix()
        q = quat_from_matrix(R)
        want = Rotation.from_matrix(R).as_quat()
        want = want if want[3] >= 0 else -want
        assert q[3] >= 0 and np.allclose(q, want, atol=1e-12) or np.allclose(q, -want, atol=1e-12)
        assert np.allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
    with pytest.raises(InputError, match="R"):
        quat_from_matrix(np.eye(4))


def test_compiled_sigma_points_and_transform_equal_filterpys():
    from filterpy.kalman import MerweScaledSigmaPoints, unscented_transform

    from cans.slam.ukf import _ManifoldSigmaPoints, _state_transform, _x_mean

    rng = np.random.default_rng(10)
    x = _random_state(rng)
    A = rng.normal(size=(12, 12)) * 0.05
    P = A @ A.T + np.eye(12) * 1e-4
    ref = MerweScaledSigmaPoints(12, alpha=0.1, beta=2.0, kappa=0.0, subtract=_sigma_subtract)
    fast = _ManifoldSigmaPoints(12, alpha=0.1, beta=2.0, kappa=0.0, subtract=_sigma_subtract)
    s_ref, s_fast = ref.sigma_points(x, P), fast.sigma_points(x, P)
    np.testing.assert_allclose(s_fast, s_ref, rtol=0, atol=1e-14)
    Q = np.eye(12) * 1e-3
    xr, Pr = unscented_transform(s_ref, ref.Wm, ref.Wc, Q, _x_mean, state_residual)
    xf, Pf = _state_transform(s_ref, ref.Wm, ref.Wc, Q)
    np.testing.assert_allclose(xf, xr, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Pf, Pr, rtol=1e-9, atol=1e-15)
    # the filter's batched process model is its per-point one
    f = PoseUKF(SlamConfig())
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.02, -0.01, 0.03]).as_matrix()
    T[:3, 3] = [0.004, 0.001, -0.002]
    f.predict(1 / 30, T_prev_curr=T)
    per_point = np.array([f._fx(s, 1 / 30) for s in s_ref])
    from cans.slam.ukf import _fx_all

    np.testing.assert_array_equal(_fx_all(s_ref, *f._ukf.fx_batch, 1 / 30), per_point)
