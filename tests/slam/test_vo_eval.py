"""The odometry evaluation helpers (slam/vo_eval.py) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config.errors import InputError
from cans.slam.vo_eval import ate_split, motion_ratios, poses_from_trajectory, trajectory_from_poses


def _path(n: int = 40, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) a random smooth camera path."""
    rng = np.random.default_rng(seed)
    rot = np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0)
    pos = np.cumsum(rng.normal(0, 0.01, (n, 3)) + [0.03, 0, 0], axis=0)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.from_rotvec(rot).as_matrix()
    P[:, :3, 3] = pos
    return P


def _scaled(P: np.ndarray, k: float) -> np.ndarray:
    """The path whose every increment has its translation and rotation angle times k."""
    out = [P[0]]
    for a, b in zip(P[:-1], P[1:], strict=True):
        D = np.linalg.inv(a) @ b
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(
            k * Rotation.from_matrix(D[:3, :3]).as_rotvec()
        ).as_matrix()
        E[:3, 3] = k * D[:3, 3]
        out.append(out[-1] @ E)
    return np.array(out)


def test_motion_ratios_closed_form():
    P = _path()
    assert motion_ratios(P, P) == pytest.approx((1.0, 1.0), abs=1e-12)
    # each world is its own: a rigid change of the estimate's world changes nothing
    W = np.eye(4)
    W[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    W[:3, 3] = [1, 2, 3]
    assert motion_ratios(W @ P, P) == pytest.approx((1.0, 1.0), abs=1e-9)
    assert motion_ratios(_scaled(P, 0.97), P) == pytest.approx((0.97, 0.97), abs=1e-9)
    # a still truth has no ratio
    still = np.tile(np.eye(4), (5, 1, 1))
    assert all(np.isnan(motion_ratios(still, still)))


def test_ate_split_of_a_rigid_copy_and_a_late_drift():
    P = _path(60)
    W = np.eye(4)
    W[:3, :3] = Rotation.from_rotvec([0.0, 0.4, 0.1]).as_matrix()
    W[:3, 3] = [0.5, -1.0, 2.0]
    a, b = ate_split(W @ P, P, 30)
    assert a == pytest.approx(0.0, abs=1e-9) and b == pytest.approx(0.0, abs=1e-9)
    drift = P.copy()
    drift[30:, :3, 3] += np.linspace(0, 0.2, 30)[:, None] * [1.0, 0.0, 0.0]
    a, b = ate_split(drift, P, 30)
    assert b > a > 0  # the alignment spreads the late drift, most of it stays late
    a, b = ate_split(P, P, 60)
    assert a == pytest.approx(0.0, abs=1e-9) and np.isnan(b)


def test_poses_round_trip_through_a_trajectory():
    P = _path(10)
    Q = poses_from_trajectory(trajectory_from_poses(np.arange(10.0), P))
    np.testing.assert_allclose(Q, P, atol=1e-12)


def test_bad_input():
    P = _path(10)
    with pytest.raises(InputError, match="est_poses"):
        motion_ratios(P[:, :3], P)
    with pytest.raises(InputError, match="same number"):
        motion_ratios(P[:5], P)
    bad = P.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        motion_ratios(P, bad)
    with pytest.raises(InputError, match="first"):
        ate_split(P, P, 0)
    with pytest.raises(InputError, match="Trajectory"):
        poses_from_trajectory(P)
