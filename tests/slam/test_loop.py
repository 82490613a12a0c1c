"""Loop closure from keyframes on a simulated two-lap orbit around objects whose true poses are
known: revisits close loops, the corrected trajectory loses most of the drift (issue 14)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError
from cans.slam.loop import LoopCloser, LoopParams

pytest.importorskip("gtsam")

N_LAP = 60


def _pose(k):
    """Camera on a 1.6 m circle looking at the centre, optical z toward the centre, y down."""
    a = 2 * np.pi * k / N_LAP
    p = np.array([1.6 * np.cos(a), 1.6 * np.sin(a), 1.2])
    z = -p / np.linalg.norm(p)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = p
    return T


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(4)
    n = 24
    c = np.column_stack(
        [rng.uniform(-0.8, 0.8, n), rng.uniform(-0.8, 0.8, n), rng.uniform(0.0, 0.9, n)]
    )
    a = rng.uniform(0.04, 0.15, size=(n, 3))
    k = np.column_stack([rng.uniform(20, 90, n), rng.uniform(-80, 80, n), rng.uniform(-80, 80, n)])
    return c, a, k


def _seen(scene, T, rng):
    c, a, k = scene
    Xc = (c - T[:3, 3]) @ T[:3, :3]
    vis = (
        (Xc[:, 2] > 0.3) & (np.abs(Xc[:, 0]) < 0.6 * Xc[:, 2]) & (np.abs(Xc[:, 1]) < 0.5 * Xc[:, 2])
    )
    m = int(vis.sum())
    return (
        Xc[vis] + rng.normal(scale=0.005, size=(m, 3)),
        a[vis] * rng.uniform(0.9, 1.0, size=(m, 3)),
        k[vis] + rng.normal(scale=2.0, size=(m, 3)),
    )


def _run(scene, laps=2):
    rng = np.random.default_rng(0)
    lc = LoopCloser(LoopParams(keyframe_m=0.05))
    T_on = _pose(0)
    online, truth = [], []
    for k in range(laps * N_LAP):
        if k:
            rel = np.linalg.inv(_pose(k - 1)) @ _pose(k)
            rel[:3, 3] *= 0.98  # 2 % short, and 0.3° of extra turn per step
            rel[:3, :3] = Rotation.from_rotvec([0, np.radians(0.3), 0]).as_matrix() @ rel[:3, :3]
            T_on = T_on @ rel
        online.append(T_on.copy())
        truth.append(_pose(k))
        lc.add_frame(k, T_on, *_seen(scene, _pose(k), rng))
    corrected = [lc.corrected_pose(k, T) for k, T in enumerate(online)]
    return lc, np.array(online), np.array(corrected), np.array(truth)


def _err(est, truth):
    return np.linalg.norm(est[:, :3, 3] - truth[:, :3, 3], axis=1)


def test_revisits_close_loops_and_remove_most_of_the_drift(scene):
    # measured: 59 closures, the first at frame 61; lap-2 RMS error 0.61 m online, 0.079 m
    # corrected
    lc, online, corrected, truth = _run(scene)
    assert len(lc.closures) >= 5
    assert all(cl.key >= N_LAP for cl in lc.closures)  # only on the second lap
    lap2 = slice(N_LAP, None)
    e_on, e_c = _err(online, truth)[lap2], _err(corrected, truth)[lap2]
    assert np.sqrt(np.mean(e_c**2)) < 0.5 * np.sqrt(np.mean(e_on**2))


def test_no_closure_without_a_revisit(scene):
    lc, _, _, _ = _run(scene, laps=1)
    assert lc.closures == []  # measured: none


def test_keys_must_increase(scene):
    lc = LoopCloser()
    z = np.zeros((0, 3))
    lc.add_frame(3, np.eye(4), z, z, z)
    with pytest.raises(InputError, match="key"):
        lc.add_frame(3, np.eye(4), z, z, z)
    assert np.allclose(lc.corrected_pose(2, np.eye(4)), np.eye(4))
