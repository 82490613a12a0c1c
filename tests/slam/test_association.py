"""Data association: globalisation and matching observations to a map with known truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError, KvdbConfig
from cans.imaging.features import Feature
from cans.kvdb.store import Store
from cans.slam.association import associate, globalise

METRICS = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw", "R", "G", "B"]


def _feature(c, axes=(0.1, 0.05, 0.02), rgb=(100, 50, 20), kind="ellipsoid") -> Feature:
    return Feature(
        kind=kind,
        centroid_m=np.asarray(c, float),
        axes_m=np.asarray(axes, float),
        quat_xyzw=np.array([0, 0, 0, 1.0]),
        means={"R": rgb[0], "G": rgb[1], "B": rgb[2]},
        sigmas={"x": 0.01, "y": 0.01, "z": 0.01, "a": 0.01, "b": 0.01, "c": 0.01},
    )


def test_globalise_moves_centroid_and_orientation():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T[:3, 3] = [1, 2, 3]
    (g,) = globalise([_feature([1, 0, 0])], T)
    assert np.allclose(g.centroid_m, [1, 3, 3])
    assert np.allclose(Rotation.from_quat(g.quat_xyzw).as_matrix(), T[:3, :3])
    with pytest.raises(InputError, match="T_world_camera"):
        globalise([_feature([0, 0, 0])], np.eye(3))


def _map(rng, n=40):
    cfg = KvdbConfig(metrics=METRICS)
    store = Store(METRICS, cfg)
    centres = rng.uniform([-3, -3, 0], [3, 3, 2], size=(n, 3))
    feats = [_feature(c, rgb=tuple(rng.integers(0, 255, 3))) for c in centres]
    vals = np.array([f.metric_values(METRICS) for f in feats])
    store.add(vals, None, ["ellipsoid"] * n)
    return store, cfg, feats


def test_noisy_reobservations_match_their_features():
    rng = np.random.default_rng(3)
    store, cfg, feats = _map(rng)
    pick = rng.choice(len(feats), size=10, replace=False)
    obs = [
        _feature(
            feats[i].centroid_m + rng.normal(0, 0.01, 3), rgb=[feats[i].means[k] for k in "RGB"]
        )
        for i in pick
    ]
    far = [_feature([10.0, 10.0, 10.0]), _feature(feats[pick[0]].centroid_m, kind="prism")]
    res = associate(obs + far, obs + far, store, cfg)
    truth = {(k, int(i)) for k, i in enumerate(pick)}  # ids equal the insertion order here
    assert {tuple(p) for p in res.pairs.tolist()} == truth
    assert res.unmatched.tolist() == [10, 11]  # too far, and the wrong kind


def test_one_to_one_and_gate():
    rng = np.random.default_rng(4)
    store, cfg, feats = _map(rng, n=5)
    c = feats[2].centroid_m
    rgb = [feats[2].means[k] for k in "RGB"]
    twins = [_feature(c + [0.005, 0, 0], rgb=rgb), _feature(c + [0.03, 0, 0], rgb=rgb)]
    res = associate(twins, twins, store, cfg)
    assert res.pairs.tolist() == [[0, 2]]  # the closer one keeps feature 2
    assert res.unmatched.tolist() == [1]

    def reject_all(obs, maps):
        return np.full(len(obs), 1e9)

    res2 = associate(twins, twins, store, cfg, gate=reject_all, gate_threshold=10.0)
    assert res2.pairs.shape == (0, 2) and res2.gated_out >= 1
    with pytest.raises(InputError, match="features_camera"):
        associate(twins, twins[:1], store, cfg)


def test_linearised_gate_matches_the_ukf():
    from cans.config import SlamConfig
    from cans.slam.association import centroid_gate
    from cans.slam.ukf import PoseUKF

    f = PoseUKF(SlamConfig())
    f._ukf.P = np.diag([1e-3] * 3 + [1e-4] * 3 + [1e-4] * 3 + [1e-2] * 3)
    T = f.state.T_world_camera
    maps = np.array([[0.5, 0.2, 2.0], [-1.0, 0.3, 1.5]])
    obs = maps + [[0.03, 0.0, -0.02], [0.0, 0.05, 0.0]]
    lin = centroid_gate(T, f.P, obs, maps, f.config.r_position)
    ukf = f.innovations(obs, maps)
    assert np.allclose(lin, ukf, rtol=0.05)


def _random_features(rng, n):
    feats = []
    for _ in range(n):
        q = rng.normal(size=4)
        feats.append(
            Feature(
                kind="ellipsoid" if rng.random() < 0.5 else "prism",
                centroid_m=rng.uniform(-2, 2, 3),
                axes_m=rng.uniform(0.01, 0.3, 3),
                quat_xyzw=q / np.linalg.norm(q),
                means={"R": float(rng.uniform(0, 255)), "G": float(rng.uniform(0, 255))},
                sigmas={"x": 0.01, "y": 0.02, "z": 0.03, "R": 4.0},
            )
        )
    return feats


def test_globalise_values_equals_globalise_of_features():
    from cans.slam.association import globalise_values

    rng = np.random.default_rng(11)
    feats = _random_features(rng, 25)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    cam = np.array([f.metric_values(METRICS) for f in feats])
    got = globalise_values(cam, METRICS, T)
    want = np.array([f.metric_values(METRICS) for f in globalise(feats, T)])
    assert np.allclose(got, want, atol=1e-12, equal_nan=True)
    assert np.isnan(got[:, METRICS.index("B")]).all()  # a channel the features lack stays NaN
    # the orientation is the composed rotation, scalar part >= 0
    q = got[:, [METRICS.index(c) for c in ("qx", "qy", "qz", "qw")]]
    assert (q[:, 3] >= 0).all()
    R_true = T[:3, :3] @ Rotation.from_quat([f.quat_xyzw for f in feats]).as_matrix()
    assert np.allclose(Rotation.from_quat(q).as_matrix(), R_true, atol=1e-12)
    with pytest.raises(InputError, match="metrics"):
        globalise_values(cam[:, :2], ["x", "y"], T)
    with pytest.raises(InputError, match="values"):
        globalise_values(cam[:, :5], METRICS, T)


def test_batched_gate_equals_the_per_observation_formula():
    from cans.slam.association import centroid_gate

    rng = np.random.default_rng(12)
    A = rng.normal(size=(12, 12))
    P = A @ A.T * 1e-3 + np.eye(12) * 1e-4
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    maps = rng.uniform(-3, 3, (30, 3))
    obs = (maps - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.05, (30, 3))
    got = centroid_gate(T, P, obs, maps, 4e-3)
    R, p = T[:3, :3], T[:3, 3]
    idx = [0, 1, 2, 6, 7, 8]
    for i in range(30):  # one observation at a time, written out
        d = maps[i] - p
        K = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
        J = np.hstack([-R.T, R.T @ K])
        S = J @ P[np.ix_(idx, idx)] @ J.T + 4e-3 * np.eye(3)
        r = obs[i] - R.T @ d
        assert got[i] == pytest.approx(r @ np.linalg.inv(S) @ r, rel=1e-9)
    assert centroid_gate(T, P, np.zeros((0, 3)), np.zeros((0, 3)), 4e-3).shape == (0,)


def test_associate_arrays_gives_what_associate_gives():
    from cans.slam.association import associate_arrays, observation_arrays

    rng = np.random.default_rng(13)
    store, cfg, feats = _map(rng, n=60)
    pick = rng.choice(len(feats), size=20, replace=False)
    # re-observations, near twins of each other (one-to-one conflicts) and strangers
    obs = [
        _feature(
            feats[i].centroid_m + rng.normal(0, 0.02, 3), rgb=[feats[i].means[k] for k in "RGB"]
        )
        for i in pick
    ]
    obs += [_feature(o.centroid_m + 0.01, rgb=[o.means[k] for k in "RGB"]) for o in obs[:5]]
    obs += [_feature(rng.uniform(5, 6, 3))]
    ps = rng.uniform(0, 0.02, len(obs))
    vals, sig = observation_arrays(obs, METRICS, ps)
    cent = np.array([f.centroid_m for f in obs])
    got = associate_arrays(vals, sig, [f.kind for f in obs], cent, store, cfg, max_candidates=3)
    # brute force: every stored row checked against every box; the matching with a common
    # distance on both sides is the one global greedy gives (smallest distance first)
    from cans.kvdb.ops import define_search_range

    lo, hi = define_search_range(vals, sig, METRICS, cfg)
    rows = store.rows()
    db = np.array([cfg.uncertainty.get(n, cfg.gis_uncertainty) for n in METRICS])
    allowed = []
    for i in range(len(obs)):
        inside = np.all((rows.values >= lo[i]) | np.isnan(lo[i]), axis=1)
        inside &= np.all((rows.values <= hi[i]) | np.isnan(hi[i]), axis=1)
        inside &= np.array(rows.kinds) == obs[i].kind
        diff = np.nan_to_num((rows.values - vals[i]) / np.sqrt(sig[i] ** 2 + db**2))
        d2 = (diff**2).sum(axis=1)
        cands = sorted((d2[r], int(rows.ids[r])) for r in np.flatnonzero(inside))[:3]
        allowed += [(d, i, fid) for d, fid in cands]
    truth, used_obs, used_fid = [], set(), set()
    for _d, i, fid in sorted(allowed):
        if i not in used_obs and fid not in used_fid:
            truth.append((i, fid))
            used_obs.add(i)
            used_fid.add(fid)
    assert sorted(map(tuple, got.pairs.tolist())) == sorted(truth)
    assert got.unmatched.tolist() == sorted(set(range(len(obs))) - used_obs)
    assert len(truth) >= 15
    ref = associate(obs, obs, store, cfg, pose_sigma_m=ps, max_candidates=3)
    assert got.pairs.tolist() == ref.pairs.tolist()
    with pytest.raises(InputError, match="kinds"):
        associate_arrays(vals, sig, ["box"] * len(obs), cent, store, cfg)
