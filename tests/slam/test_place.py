"""Place recognition through the k-vector of pair distances, on synthetic maps with a known rigid
transform (issue 14, item 3)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import InputError
from cans.slam.place import PlaceIndex, PlaceParams, recognise_place, rigid_fit


def _map(rng, n=60):
    """A room of ``n`` ellipsoid features: centroids in 6 × 6 × 1.5 m, axes 4–20 cm, colours
    (L u v) spread."""
    c = rng.uniform([-3, -3, 0], [3, 3, 1.5], size=(n, 3))
    a = rng.uniform(0.04, 0.2, size=(n, 3))
    k = np.column_stack([rng.uniform(20, 90, n), rng.uniform(-80, 80, n), rng.uniform(-80, 80, n)])
    return c, a, k


def _view(rng, c, a, k, T_map_query, n_seen=10, n_spurious=3, sigma_m=0.01):
    """Features near one map point seen in the query frame: centroid noise, shrunk and noisy
    axes (partial views), colour noise, a few spurious features."""
    centre = c[rng.integers(len(c))]
    near = np.argsort(np.linalg.norm(c - centre, axis=1))[:n_seen]
    T_qm = np.linalg.inv(T_map_query)
    qc = c[near] @ T_qm[:3, :3].T + T_qm[:3, 3] + rng.normal(scale=sigma_m, size=(n_seen, 3))
    qa = a[near] * rng.uniform(0.8, 1.05, size=(n_seen, 3))
    qk = k[near] + rng.normal(scale=4.0, size=(n_seen, 3))
    sc = qc.mean(axis=0) + rng.normal(scale=1.0, size=(n_spurious, 3))
    sa = rng.uniform(0.04, 0.2, size=(n_spurious, 3))
    sk = rng.uniform(-80, 90, size=(n_spurious, 3))
    order = rng.permutation(n_seen + n_spurious)
    qc, qa, qk = (np.vstack(x)[order] for x in ((qc, sc), (qa, sa), (qk, sk)))
    truth = {int(np.flatnonzero(order == i)[0]): int(near[i]) for i in range(n_seen)}
    return qc, qa, qk, truth


def _random_T(rng, trans=3.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = rng.uniform(-trans, trans, size=3)
    return T


def test_rigid_fit_recovers_a_transform():
    rng = np.random.default_rng(0)
    T = _random_T(rng)
    X = rng.normal(size=(8, 3))
    Y = X @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(rigid_fit(X, Y), T, atol=1e-9)
    with pytest.raises(InputError, match="at least 3"):
        rigid_fit(X[:2], Y[:2])


@pytest.mark.parametrize("seed", range(8))
def test_a_view_of_the_map_is_placed_at_the_true_transform(seed):
    rng = np.random.default_rng(seed)
    c, a, k = _map(rng)
    index = PlaceIndex(c, a, k)
    T = _random_T(rng)
    qc, qa, qk, truth = _view(rng, c, a, k, T)
    match = recognise_place(index, qc, qa, qk)
    assert match is not None
    # the seen features land within 3 cm of where the true transform puts them (their
    # observed centroids carry 1 cm of noise per axis); the rotation within 2°
    seen = np.array(list(truth))
    X = qc[seen]
    moved_est = X @ match.T_map_query[:3, :3].T + match.T_map_query[:3, 3]
    moved_true = X @ T[:3, :3].T + T[:3, 3]
    assert np.max(np.linalg.norm(moved_est - moved_true, axis=1)) < 0.03
    dR = T[:3, :3].T @ match.T_map_query[:3, :3]
    assert np.degrees(Rotation.from_matrix(dR).magnitude()) < 2.0
    # the correspondences are the true ones, the spurious features are left out
    for q, m in match.pairs:
        assert truth.get(int(q)) == int(m)
    assert match.inliers >= 8


@pytest.mark.parametrize("seed", range(8))
def test_features_of_another_place_are_not_recognised(seed):
    rng = np.random.default_rng(100 + seed)
    c, a, k = _map(rng)
    index = PlaceIndex(c, a, k)
    other = _map(np.random.default_rng(200 + seed))
    qc, qa, qk, _ = _view(rng, *other, _random_T(rng))
    assert recognise_place(index, qc, qa, qk) is None


def test_a_symmetric_map_is_ambiguous_not_a_place():
    # two copies of the same arrangement of features, 2.5 m apart: a view of one fits both
    rng = np.random.default_rng(7)
    c, a, k = _map(rng, n=12)
    c = c * [0.3, 0.3, 0.5]
    index = PlaceIndex(np.vstack([c, c + [2.5, 0, 0]]), np.vstack([a, a]), np.vstack([k, k]))
    qc, qa, qk, _ = _view(rng, c, a, k, np.eye(4), n_seen=8, n_spurious=0, sigma_m=0.002)
    assert recognise_place(index, qc, qa, qk) is None


def test_deterministic_and_small_inputs():
    rng = np.random.default_rng(3)
    c, a, k = _map(rng)
    index = PlaceIndex(c, a, k)
    qc, qa, qk, _ = _view(rng, c, a, k, _random_T(rng))
    m1, m2 = recognise_place(index, qc, qa, qk), recognise_place(index, qc, qa, qk)
    assert np.array_equal(m1.T_map_query, m2.T_map_query) and np.array_equal(m1.pairs, m2.pairs)
    assert recognise_place(index, qc[:2], qa[:2], qk[:2]) is None
    assert recognise_place(PlaceIndex(c[:2], a[:2], k[:2]), qc, qa, qk) is None
    with pytest.raises(InputError, match="query axes"):
        recognise_place(index, qc, qa[:3], qk)
    strict = PlaceParams(min_inliers=50)
    assert recognise_place(index, qc, qa, qk, strict) is None


def test_relocalise_frames_of_a_run_folder(tmp_path):
    """The harness on a fake run folder: map.json ellipsoids and features.jsonl frames that are
    views of them from known poses (the references)."""
    import json

    from cans.slam.place_eval import map_index, relocalise_frames

    rng = np.random.default_rng(11)
    c, a, k = _map(rng)
    feats = [
        {"id": i, "kind": "ellipsoid", "centroid": c[i].tolist(), "axes": a[i].tolist(),
         "means": {"L": k[i, 0], "u": k[i, 1], "v": k[i, 2]}}
        for i in range(len(c))
    ]  # fmt: skip
    feats.append({"id": 99, "kind": "prism", "centroid": [0, 0, 0], "axes": [1, 1, 1],
                  "means": {"L": 0, "u": 0, "v": 0}})  # fmt: skip
    (tmp_path / "map.json").write_text(json.dumps({"features": feats}))
    refs, lines = [], []
    for _ in range(6):
        T = _random_T(rng)
        qc, qa, qk, _ = _view(rng, c, a, k, T, n_spurious=1, sigma_m=0.005)
        refs.append(T)
        fr = [
            {"kind": "ellipsoid", "centroid": qc[i].tolist(), "axes": qa[i].tolist(),
             "metrics": {"L": qk[i, 0], "u": qk[i, 1], "v": qk[i, 2]}}
            for i in range(len(qc))
        ]  # fmt: skip
        lines.append(json.dumps({"stamp": float(len(lines)), "features": fr}))
    lines.append(json.dumps({"stamp": 9.0, "features": []}))  # a frame with nothing to place
    refs.append(np.eye(4))
    (tmp_path / "features.jsonl").write_text("\n".join(lines) + "\n")
    index = map_index(tmp_path)
    assert len(index) == len(c)  # prisms are not indexed
    out = relocalise_frames(index, tmp_path, step=1, reference=np.array(refs))
    assert out["queried"] == 6 and out["placed"] == 6
    assert out["beyond_20cm"] == 0 and out["position_error_max_m"] < 0.05
