"""Shape fusion: rotation averages and extents in a common frame, against known truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError, KvdbConfig
from cans.kvdb.geometry import (
    SIGNED_PERMUTATIONS,
    align_shapes,
    fuse_shapes,
    quat_average,
)
from cans.kvdb.ops import Buffer, collapse_buffer, dbutil_cycle
from cans.kvdb.store import Store

M = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "u", "v"]


def _angle_deg(q1, q2) -> float:
    return float(np.degrees((Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude()))


def test_signed_permutations_are_the_24_proper_symmetries_of_a_box():
    P = SIGNED_PERMUTATIONS
    assert P.shape == (24, 3, 3)
    assert np.allclose(np.linalg.det(P), 1.0)
    assert len({p.tobytes() for p in P}) == 24
    assert np.allclose(np.einsum("pji,pjk->pik", P, P), np.eye(3))


def test_quat_average_of_rotations_symmetric_about_a_known_one():
    # rotations +-theta about three axes around a known rotation: the average is that rotation
    truth = Rotation.from_euler("zyx", [40, -25, 70], degrees=True)
    deltas = [Rotation.from_rotvec(s * 0.3 * np.eye(3)[k]) for k in range(3) for s in (1, -1)]
    q = np.array([(truth * d).as_quat() for d in deltas])
    q[::2] *= -1  # the sign of a quaternion does not matter
    avg = quat_average(q)
    assert _angle_deg(avg, truth.as_quat()) < 1e-6
    assert np.linalg.norm(avg) == pytest.approx(1.0) and avg[3] >= 0
    # weights: two rotations about one axis, 3:1, land at a quarter of the way
    a, b = Rotation.identity(), Rotation.from_rotvec([0, 0, 0.2])
    w = quat_average(np.array([a.as_quat(), b.as_quat()]), [3.0, 1.0])
    assert Rotation.from_quat(w).as_rotvec()[2] == pytest.approx(0.05, abs=2e-4)
    with pytest.raises(InputError, match="at least one"):
        quat_average(np.zeros((0, 4)))
    with pytest.raises(InputError, match="weights"):
        quat_average(q, -np.ones(len(q)))


def test_align_shapes_undoes_axis_permutations_and_flips():
    rng = np.random.default_rng(1)
    R = Rotation.random(50, random_state=2).as_matrix()
    half = rng.uniform(0.01, 1.0, (50, 3))
    k = rng.integers(0, 24, 50)
    P = SIGNED_PERMUTATIONS[k]
    # the same bodies written in other frames: R P with the extents |P|^T h
    R2 = R @ P
    h2 = np.einsum("nkj,nk->nj", np.abs(P), half)
    Ra, ha, _ = align_shapes(R, R2, h2)
    assert np.allclose(Ra, R, atol=1e-12) and np.allclose(ha, half)


def test_fuse_shapes_of_a_thin_plate_in_equivalent_frames_stays_thin():
    # one plate 0.6 x 0.4 x 0.005 m (half extents) seen 10 times, each estimate in a random one
    # of its 24 frames with a few degrees of noise: elementwise averaging would give a non-unit
    # quaternion and mixed extents; the fusion gives the plate back
    rng = np.random.default_rng(3)
    truth = Rotation.from_euler("xyz", [10, 20, 30], degrees=True)
    half = np.array([0.6, 0.4, 0.005])
    q, h = [], []
    for _ in range(10):
        P = SIGNED_PERMUTATIONS[rng.integers(0, 24)]
        noisy = truth * Rotation.from_rotvec(rng.normal(0, np.radians(2), 3))
        q.append(Rotation.from_matrix(noisy.as_matrix() @ P).as_quat())
        h.append(np.abs(P).T @ (half * (1 + rng.normal(0, 0.02, 3))))
    q, h = np.array(q), np.array(h)
    naive = q.mean(axis=0)
    assert np.linalg.norm(naive) < 0.9  # what the store used to keep
    hm, sm, qm = fuse_shapes(np.array([0]), h, np.full((10, 3), 0.01), q, np.ones(10))
    assert np.allclose(hm[0], half, atol=0.02) and hm[0, 2] < 0.01
    assert np.linalg.norm(qm[0]) == pytest.approx(1.0)
    # the fused frame is one of the plate's 24 frames within the noise: compare the normals
    n_fused = Rotation.from_quat(qm[0]).as_matrix()[:, 2]
    n_true = truth.as_matrix()[:, 2]
    assert np.degrees(np.arccos(min(1.0, abs(n_fused @ n_true)))) < 2.0
    assert np.all(sm[0] < 0.01)


def _plate_rows(n, rng):
    """Buffer rows of one plate observed ``n`` times in random equivalent frames."""
    truth = Rotation.from_euler("xyz", [0, 90, 30], degrees=True)  # a vertical wall patch
    rows = []
    for _ in range(n):
        P = SIGNED_PERMUTATIONS[rng.integers(0, 24)]
        qq = Rotation.from_matrix(truth.as_matrix() @ P).as_quat()
        hh = np.abs(P).T @ np.array([0.5, 0.3, 0.004])
        order = np.argsort(-hh, kind="stable")  # store rows keep a >= b >= c, as imaging gives
        Rm = Rotation.from_quat(qq).as_matrix()[:, order]
        if np.linalg.det(Rm) < 0:
            Rm[:, 2] *= -1
        qq = Rotation.from_matrix(Rm).as_quat()
        rows.append([1.0, 2.0, 0.5, *hh[order], *(qq if qq[3] >= 0 else -qq), 100.0, 50.0])
    return np.array(rows), truth


def test_collapse_and_update_keep_a_plate_thin_and_its_quaternion_unit():
    rng = np.random.default_rng(5)
    rows, truth = _plate_rows(8, rng)
    sig = np.full(rows.shape, 0.01)
    sig[:, 6:10] = 0.5
    cfg = KvdbConfig(metrics=M)
    buf = Buffer(M)
    buf.add(rows, sig, "prism")
    col = collapse_buffer(buf, cfg)
    assert len(col) == 1
    v = col.values[0]
    assert np.allclose(v[3:6], [0.5, 0.3, 0.004], atol=1e-9)
    assert np.linalg.norm(v[6:10]) == pytest.approx(1.0)
    assert abs(Rotation.from_quat(v[6:10]).as_matrix()[:, 2] @ truth.as_matrix()[:, 2]) > 0.9999
    # through the store: added, then updated by more views in other frames
    store = Store(M, cfg)
    dbutil_cycle(store, buf)  # the 8 rows still in the buffer (collapse does not empty it)
    more, _ = _plate_rows(5, rng)
    buf.add(more, sig[:5], "prism", ids=np.zeros(5, np.int64))
    dbutil_cycle(store, buf)
    r = store.get(store.ids())
    assert len(r) == 1 and r.n_obs[0] == 13
    assert np.allclose(r.values[0, 3:6], [0.5, 0.3, 0.004], atol=1e-9)
    assert np.linalg.norm(r.values[0, 6:10]) == pytest.approx(1.0)
    R = Rotation.from_quat(r.values[0, 6:10]).as_matrix()
    assert abs(R[:, 2] @ truth.as_matrix()[:, 2]) > 0.9999
