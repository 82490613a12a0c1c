"""The keyframe pose graph (gtsam iSAM2) on a simulated loop with drifting odometry: a true loop
edge removes the drift, a false one is down-weighted by the robust kernel (issue 14, item 4)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError
from cans.slam.posegraph import KeyframePoseGraph, edge_covariance_from_information

pytest.importorskip("gtsam")

N = 40


def _circle(k):
    a = 2 * np.pi * k / N
    T = np.eye(4)
    T[:3, 3] = [2 * np.cos(a), 2 * np.sin(a), 0.1 * np.sin(3 * a)]
    T[:3, :3] = Rotation.from_euler("zyx", [a + np.pi / 2, 0.05 * np.sin(a), 0.0]).as_matrix()
    return T


def _drifting_odometry(rng):
    """True relative motions with a 3 % scale error and a 0.3° yaw bias per step, plus noise."""
    out = []
    for k in range(1, N):
        rel = np.linalg.inv(_circle(k - 1)) @ _circle(k)
        rel[:3, 3] *= 0.97
        dR = Rotation.from_rotvec([0, 0, np.radians(0.3)] + rng.normal(scale=1e-3, size=3))
        rel[:3, :3] = dR.as_matrix() @ rel[:3, :3]
        rel[:3, 3] += rng.normal(scale=2e-3, size=3)
        out.append(rel)
    return out


COV = np.diag([1e-4] * 3 + [1e-4] * 3)  # 0.6°, 1 cm per edge


LOOP_COV = np.diag([np.radians(2.0) ** 2] * 3 + [0.02**2] * 3)  # a place match: 2°, 2 cm


def _graph(loop_rel=None, robust="cauchy"):
    rng = np.random.default_rng(0)
    g = KeyframePoseGraph(robust=robust)
    T = _circle(0)
    g.add_keyframe(0, T)
    for k, rel in enumerate(_drifting_odometry(rng), start=1):
        T = T @ rel
        g.add_keyframe(k, T, rel, COV)
        g.update()
    if loop_rel is not None:
        g.add_loop(N - 1, 0, loop_rel, LOOP_COV)
        g.update(iterations=10)
    return g


def _err(poses):
    return max(np.linalg.norm(poses[k][:3, 3] - _circle(k)[:3, 3]) for k in range(N))


def test_odometry_only_keeps_the_online_poses():
    g = _graph()
    P = g.poses()
    for k in range(N):
        assert np.allclose(P[k], g.online_pose(k), atol=1e-6)
    assert _err(P) > 0.3  # the drift the loop edge must remove
    assert np.allclose(g.correction(), np.eye(4), atol=1e-6)


def test_a_true_loop_edge_removes_the_drift():
    true_rel = np.linalg.inv(_circle(N - 1)) @ _circle(0)
    before = _err(_graph().poses())
    g = _graph(true_rel)
    after = _err(g.poses())
    # measured: 0.47 m of drift at worst without the loop, 0.22 m with it (the drift is
    # systematic, 3 % of scale and 0.3° of yaw per step: one edge can only spread it);
    # the final pose, where the loop closes, comes back to 3.9 cm
    assert after < 0.5 * before
    assert np.linalg.norm(g.pose(N - 1)[:3, 3] - _circle(N - 1)[:3, 3]) < 0.1
    assert g.loops == [(N - 1, 0)]
    # the correction moves the newest online pose onto its optimised one
    C = g.correction()
    assert np.allclose(C @ g.online_pose(N - 1), g.pose(N - 1), atol=1e-9)


def test_a_false_loop_edge_is_down_weighted():
    # a closure that claims the last keyframe sits 1.5 m and 60° from where it is
    wrong = np.eye(4)
    wrong[:3, :3] = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    wrong[:3, 3] = [1.5, 0.0, 0.0]
    drift = _err(_graph().poses())
    robust = _err(_graph(wrong).poses())
    plain = _err(_graph(wrong, robust="none").poses())
    # measured: 0.47 m (no loop), 0.33 m (false loop, Cauchy), 1.48 m (false loop, Gaussian)
    assert robust < drift + 0.1
    assert plain > 2 * robust


def test_edge_covariance_and_bad_input():
    A = np.diag([1e6] * 3 + [1e4] * 3)
    assert np.allclose(edge_covariance_from_information(A), np.diag([1e-6] * 3 + [1e-4] * 3))
    g = KeyframePoseGraph()
    g.add_keyframe(0, np.eye(4))
    with pytest.raises(InputError, match="covariance"):
        g.add_keyframe(1, np.eye(4))
    with pytest.raises(InputError, match="new non-negative key"):
        g.add_keyframe(0, np.eye(4), covariance=COV)
    with pytest.raises(InputError, match="positive definite"):
        g.add_keyframe(2, np.eye(4), covariance=-COV)
    with pytest.raises(InputError, match="unknown"):
        g.add_loop(0, 5, np.eye(4), COV)
    with pytest.raises(InputError, match="robust"):
        KeyframePoseGraph(robust="l1")
