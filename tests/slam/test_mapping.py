"""Merging duplicate map ellipsoids."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError, KvdbConfig
from cans.kvdb.store import Store
from cans.slam.mapping import merge_duplicates

M = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "u", "v"]


def _store(rows, n_obs):
    s = Store(M, KvdbConfig(metrics=M))
    s.add(np.array(rows, float), None, ["ellipsoid"] * len(rows), n_obs=n_obs)
    return s


def test_overlapping_same_colour_merge_into_the_stronger():
    rows = [
        [0, 0, 1, 0.2, 0.1, 0.05, 0, 0, 0, 1, 200, 10],
        [0.1, 0, 1, 0.15, 0.1, 0.05, 0, 0, 0, 1, 190, 15],  # duplicate
        [0.1, 0, 1, 0.15, 0.1, 0.05, 0, 0, 0, 1, 10, 200],  # same place, other colour
        [2.0, 0, 1, 0.15, 0.1, 0.05, 0, 0, 0, 1, 200, 10],  # same colour, far away
    ]
    s = _store(rows, [10, 5, 5, 5])
    log: list = []
    assert merge_duplicates(s, log=log) == 1
    assert log == [(1, 0)]  # feature 1 lives on in feature 0
    assert sorted(s.ids().tolist()) == [0, 2, 3]
    r = s.get([0])
    assert r.n_obs[0] == 15
    assert r.values[0, 0] == pytest.approx(10 / 15 * 0 + 5 / 15 * 0.1)
    assert r.values[0, 3] == pytest.approx(0.2)  # the larger axis
    assert r.values[0, 10] == pytest.approx((10 * 200 + 5 * 190) / 15)
    # the index stays exact after the merge
    lo = np.full(len(M), np.nan)
    hi = np.full(len(M), np.nan)
    lo[0], hi[0] = -0.05, 0.05
    assert s.search(lo, hi).tolist() == [0] == s.brute_force(lo, hi).tolist()


def test_tentative_features_and_bad_arguments():
    rows = [[0, 0, 1, 0.2, 0.1, 0.05, 0, 0, 0, 1, 200, 10]] * 2
    s = _store(rows, [1, 1])
    assert merge_duplicates(s) == 0  # seen once: not confirmed yet
    assert merge_duplicates(s, min_obs=1) == 1
    with pytest.raises(InputError, match="reach"):
        merge_duplicates(s, reach=0)


def _reference_merges(ids, vals, nobs, last, sigs, reach, colour_tol):
    """Pairwise merges one at a time over every pair (brute force, no index)."""
    vals0 = vals
    ids, vals, nobs, last = ids.copy(), vals.copy(), nobs.astype(float), last.copy()
    xyz, abc, col, q = [0, 1, 2], [3, 4, 5], [10, 11], [6, 7, 8, 9]
    rest = [c for c in range(len(M)) if c not in abc]
    box = reach * vals[:, abc].max(axis=1)  # the search boxes of the values before merging
    gone, log, out_sig = set(), [], sigs.copy()
    for k in np.lexsort((ids, -nobs)):
        if k in gone:
            continue
        for j in range(len(ids)):
            if j == k or j in gone or np.any(np.abs(vals0[j, xyz] - vals0[k, xyz]) > box[k]):
                continue
            d = np.linalg.norm(vals[j, xyz] - vals[k, xyz])
            if d > reach * max(vals[k, abc].max(), vals[j, abc].max()):
                continue
            if np.any(np.abs(vals[j, col] - vals[k, col]) > colour_tol):
                continue
            w = nobs[k] / (nobs[k] + nobs[j])
            merged = vals[k].copy()
            merged[rest] = w * vals[k, rest] + (1 - w) * vals[j, rest]
            # shapes in a common frame: j's equivalent frame (24 axis permutations and
            # flips) nearest in angle to k's, extents the larger along each axis, the
            # rotation the weighted chordal mean (SVD of the weighted sum)
            Rk = Rotation.from_quat(vals[k, q]).as_matrix()
            Rj = Rotation.from_quat(vals[j, q]).as_matrix()
            best = None
            for perm in itertools.permutations(range(3)):
                for sg in itertools.product((1, -1), repeat=3):
                    P = np.zeros((3, 3))
                    P[list(perm), [0, 1, 2]] = sg
                    if np.linalg.det(P) < 0:
                        continue
                    ang = (
                        Rotation.from_matrix(Rk).inv() * Rotation.from_matrix(Rj @ P)
                    ).magnitude()
                    if best is None or ang < best[0] - 1e-12:
                        best = (ang, Rj @ P, np.abs(P).T @ vals[j, abc])
            h = np.maximum(vals[k, abc], best[2])
            U, _, Vt = np.linalg.svd(w * Rk + (1 - w) * best[1])
            Rm = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
            order = np.argsort(-h, kind="stable")
            h, Rm = h[order], Rm[:, order]
            if np.linalg.det(Rm) < 0:
                Rm[:, 2] *= -1
            qm = Rotation.from_matrix(Rm).as_quat()
            merged[abc] = h
            merged[q] = qm if qm[3] >= 0 else -qm
            vals[k] = merged
            nobs[k] += nobs[j]
            last[k] = max(last[k], last[j])
            out_sig[k] = np.minimum(sigs[k], sigs[j])
            gone.add(j)
            log.append((int(ids[j]), int(ids[k])))
    keep = [i for i in range(len(ids)) if i not in gone]
    return log, ids[keep], vals[keep], nobs[keep], last[keep], out_sig[keep]


def test_chains_of_merges_equal_pairwise_merging_one_at_a_time():
    rng = np.random.default_rng(8)
    # clusters of overlapping ellipsoids, two colours per cluster, varied counts
    centres = rng.uniform(-3, 3, (12, 3))
    rows, n_obs = [], []
    for c in centres:
        for _ in range(rng.integers(2, 6)):
            u, v = (200, 10) if rng.random() < 0.7 else (20, 180)
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            axes = rng.uniform(0.05, 0.25, 3)
            rows.append([*(c + rng.normal(0, 0.1, 3)), *axes, *q, u + rng.normal(0, 8), v])
            n_obs.append(int(rng.integers(2, 30)))
    vals = np.array(rows)
    s = Store(M, KvdbConfig(metrics=M))
    sigs = rng.uniform(0.01, 0.1, vals.shape)
    last = rng.uniform(0, 5, len(rows))
    s.add(vals, sigs, ["ellipsoid"] * len(rows), n_obs=n_obs, last_seen=last)
    want = _reference_merges(s.ids(), vals, np.array(n_obs), last, sigs, 1.0, 25.0)
    log: list = []
    assert merge_duplicates(s, reach=1.0, colour_tol=25.0, log=log) == len(want[0])
    assert log == want[0] and len(log) >= 10
    assert any(into == removed for _, into in log for removed, _ in log)  # a chain: A<-B, C<-A
    r = s.rows()
    assert r.ids.tolist() == want[1].tolist()
    assert np.allclose(r.values, want[2], rtol=0, atol=1e-12)
    assert r.n_obs.tolist() == want[3].astype(int).tolist()
    assert np.array_equal(r.last_seen, want[4]) and np.array_equal(r.sigmas, want[5])
    lo = np.full(len(M), np.nan)
    hi = np.full(len(M), np.nan)
    lo[:3], hi[:3] = -1.0, 1.0  # the index stays exact
    assert s.search(lo, hi).tolist() == s.brute_force(lo, hi).tolist()


def _shape_store(rows, kinds):
    s = Store(M, KvdbConfig(metrics=M))
    s.add(np.array(rows, float), np.full((len(rows), len(M)), 0.01), kinds, n_obs=[3] * len(rows))
    return s


def test_carve_visited_cuts_a_box_back_to_the_free_ball_and_keeps_the_rest():
    from cans.planning.obstacles import Obstacle, clearance
    from cans.slam.mapping import carve_visited

    turn = Rotation.from_euler("z", 30, degrees=True)
    q = turn.as_quat()
    rows = [
        [0, 0, 0, 1.0, 0.8, 0.3, *q, 100, 50],  # a slab the camera went through near its top
        [5, 0, 0, 0.2, 0.1, 0.05, 0, 0, 0, 1, 100, 50],  # far away: untouched
        [0, 3, 0, 0.2, 0.15, 0.1, 0, 0, 0, 1, 100, 50],  # an ellipsoid around a visited pose
        [0, -3, 0, 0.04, 0.03, 0.004, 0, 0, 0, 1, 100, 50],  # a small box the ball swallows
    ]
    s = _shape_store(rows, ["prism", "prism", "ellipsoid", "prism"])
    pos = np.array([[0.0, 0.0, 0.2], [0.0, 3.12, 0.0], [0.0, -3.0, 0.0]])
    log: list = []
    assert carve_visited(s, pos, radius_m=0.05, log=log) == (2, 1)
    assert sorted(log) == [(0, "cut"), (2, "cut"), (3, "removed")]
    r = s.get([0, 1, 2])
    # the slab: cut along its thin axis (z) just below the ball, the largest part kept:
    # z in [-0.3, 0.15], so half 0.225 centred at z = -0.075; x y extents and turn unchanged
    assert np.allclose(r.values[0, :6], [0, 0, -0.075, 1.0, 0.8, 0.225])
    assert abs(abs(r.values[0, 6:10] @ q) - 1) < 1e-12
    assert np.array_equal(r.values[1], np.array(rows[1], float))
    # the ellipsoid: the pose 12 cm off its centre along b = 0.15 (d = 0.8), scaled by
    # f = d - r / a_min = 0.8 - 0.05 / 0.1 = 0.3
    assert np.allclose(r.values[2, 3:6], [0.06, 0.045, 0.03])
    assert 3 not in s.ids().tolist()
    # whatever was kept, no visited ball meets a feature any more
    obs = [
        Obstacle.from_metrics(k, v[0:3], v[3:6], v[6:10])
        for k, v in zip(s.get(s.ids()).kinds, s.get(s.ids()).values, strict=True)
    ]
    assert (clearance(pos, obs) >= 0.05 - 1e-9).all()
