"""The operations of thesis Figures IV.2-IV.4 against closed forms and brute force."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.imaging.features import Feature
from cans.kvdb import ops
from cans.kvdb.store import Store

M = ["x", "y", "z", "L"]


def test_define_search_range_formula():
    cfg = KvdbConfig(search_sigma=2.0, weights={"y": 2.0, "L": 0.0})
    v = np.array([1.0, 2.0, 3.0, 50.0])
    s = np.array([0.3, 0.4, 0.0, 5.0])
    lo, hi = ops.define_search_range(v, s, M, cfg)
    # h = k sqrt(s^2 + S^2) / w with S = 0.1 (centroid, Table V.1)
    h = 2.0 * np.sqrt(s[:3] ** 2 + 0.01) / np.array([1.0, 2.0, 1.0])
    assert np.allclose(hi[:3] - v[:3], h) and np.allclose(v[:3] - lo[:3], h)
    assert np.isnan(lo[3]) and np.isnan(hi[3])  # weight 0: unbounded
    lo2, _ = ops.define_search_range(np.array([[np.nan, 0, 0, 0]]), None, M, cfg)
    assert np.isnan(lo2[0, 0])
    with pytest.raises(InputError, match="unknown metrics"):
        ops.define_search_range(v, s, M, cfg, weights={"w": 1.0})
    with pytest.raises(InputError, match="shape"):
        ops.define_search_range(v[:3], None, M, cfg)


def test_associate_matches_the_nearest_stored_feature_or_new():
    rng = np.random.default_rng(0)
    s = Store(M)
    v = np.column_stack(
        [
            rng.uniform(0, 20, 400),
            rng.uniform(0, 20, 400),
            rng.uniform(0, 3, 400),
            rng.uniform(0, 100, 400),
        ]
    )
    s.add(v, None, "ellipsoid")
    obs = v[:50] + rng.normal(0, 0.01, (50, 4))
    obs[40:, 0] += 5.0  # ten of them far from their source: a new feature or another one
    got = ops.associate(s, obs, np.full((50, 4), 0.01))
    lo, hi = ops.define_search_range(obs, np.full((50, 4), 0.01), M, s.config)
    scale = np.sqrt(0.01**2 + np.array([0.1, 0.1, 0.1, 130.0]) ** 2)
    for i in range(50):
        inside = np.flatnonzero(np.all((v >= lo[i]) & (v <= hi[i]), axis=1))
        if inside.size == 0:
            assert got[i] == -1
        else:
            d = (((v[inside] - obs[i]) / scale) ** 2).sum(axis=1)
            assert got[i] == inside[np.argmin(d)]
    assert (got[:40] == np.arange(40)).mean() > 0.9
    assert ops.trim(s, obs[0], []) is None


def test_collapse_buffer_fuses_same_id_and_groups_matching_new_features():
    b = ops.Buffer(M)
    b.add([[1.0, 1.0, 1.0, 10.0], [1.2, 1.0, 1.0, 10.0]], [[0.1] * 4, [0.2] * 4], "ellipsoid", [7, 7],
          stamp_s=[1.0, 2.0])  # fmt: skip
    # two new features close together (merge), one far (separate), one close but a prism
    b.add(
        [
            [5.0, 5.0, 1.0, 50.0],
            [5.05, 5.0, 1.0, 52.0],
            [9.0, 9.0, 1.0, 50.0],
            [5.0, 5.0, 1.0, 50.0],
        ],
        np.full((4, 4), 0.05),
        ["ellipsoid", "ellipsoid", "ellipsoid", "prism"],
        stamp_s=3.0,
    )
    c = ops.collapse_buffer(b)
    assert c.ids.tolist() == [7, -1, -1, -1] and c.n_obs.tolist() == [2, 2, 1, 1]
    w1, w2 = 1 / 0.1**2, 1 / 0.2**2
    assert c.values[0, 0] == pytest.approx((1.0 * w1 + 1.2 * w2) / (w1 + w2))
    assert c.sigmas[0, 0] == pytest.approx((w1 + w2) ** -0.5)
    assert c.last_seen[0] == 2.0
    assert c.values[1].tolist() == pytest.approx([5.025, 5.0, 1.0, 51.0])
    assert c.kinds == ("ellipsoid", "ellipsoid", "ellipsoid", "prism")
    with pytest.raises(InputError, match="kinds"):
        b.add([[0.0] * 4], [[0.0] * 4], "cube")
    with pytest.raises(InputError, match="finite"):
        b.add([[np.nan] * 4], [[0.0] * 4], "prism")
    assert len(b) == 6


def test_dbutil_cycle_updates_adds_and_commits(tmp_path):
    store = Store.open(tmp_path / "map.sqlite", M)
    ids = store.add(
        [[1.0, 1.0, 1.0, 10.0], [3.0, 3.0, 1.0, 10.0]], np.full((2, 4), 0.1), "ellipsoid"
    )
    store.commit()
    b = ops.Buffer(M)
    b.add([[1.1, 1.0, 1.0, 10.0]], [[0.1] * 4], "ellipsoid", [ids[0]], stamp_s=5.0)
    b.add([[8.0, 8.0, 1.0, 10.0]], [[0.1] * 4], "prism", stamp_s=5.0)
    out = ops.dbutil_cycle(store, b)
    assert out["updated"] == 1 and out["added"] == 1 and out["committed"] == 2 and len(b) == 0
    r = store.get([ids[0]])
    assert r.values[0, 0] == pytest.approx(1.05) and r.n_obs[0] == 2 and r.last_seen[0] == 5.0
    assert r.sigmas[0, 0] == pytest.approx(0.1 / np.sqrt(2))
    store.close()
    again = Store.open(tmp_path / "map.sqlite", M)
    assert len(again) == 3 and again.get([2]).kinds == ("prism",)
    assert again.get([ids[0]]).values[0, 0] == pytest.approx(1.05)
    again.close()


def test_buffer_takes_feature_records():
    f = Feature("prism", np.array([1.0, 2.0, 0.5]), np.ones(3), np.array([0, 0, 0, 1.0]),
                means={"L": 40.0}, sigmas={"x": 0.05, "L": 3.0})  # fmt: skip
    b = ops.Buffer(M)
    b.add_features([f], stamp_s=1.5)
    ids, kinds, v, s, t = b.arrays()
    assert ids.tolist() == [-1] and v.tolist() == [[1.0, 2.0, 0.5, 40.0]]
    assert s.tolist() == [[0.05, 0.0, 0.0, 3.0]] and t.tolist() == [1.5]


def test_collapse_buffer_random_ids_match_the_closed_form():
    rng = np.random.default_rng(11)
    b = ops.Buffer(M)
    ids = rng.integers(0, 20, 300)
    v = rng.uniform(0, 10, (300, 4))
    s = rng.uniform(0.05, 1.0, (300, 4))
    t = rng.uniform(0, 100, 300)
    b.add(v, s, "ellipsoid", ids, stamp_s=t)
    far = np.column_stack([np.arange(10) * 50.0, np.zeros(10), np.zeros(10), np.zeros(10)])
    b.add(far, np.full((10, 4), 0.01), "prism", stamp_s=7.0)  # ten separate new features
    c = ops.collapse_buffer(b)
    known = c.ids >= 0
    assert sorted(c.ids[known].tolist()) == sorted(set(ids.tolist()))
    for k, fid in enumerate(c.ids[known]):
        sel = ids == fid
        w = 1 / s[sel] ** 2
        assert np.allclose(c.values[k], (v[sel] * w).sum(0) / w.sum(0))
        assert np.allclose(c.sigmas[k], w.sum(0) ** -0.5)
        assert c.n_obs[k] == sel.sum() and c.last_seen[k] == t[sel].max()
    assert (~known).sum() == 10 and np.allclose(c.values[~known], far)


def test_gis_metrics_go_through_buffer_collapse_and_update_like_the_others():
    from cans.kvdb.export import map_json

    cfg = KvdbConfig()  # the default metrics hold the four GIS metrics of Table III.4
    gis = ["slope_azimuth_divergence", "slope_azimuth_convergence"]
    gis += ["slope_azimuth_homogeneity", "surface_roughness"]
    assert all(g in cfg.metrics for g in gis)
    store = Store(cfg.metrics, cfg)
    buf = ops.Buffer(cfg.metrics)
    means = {n: 100.0 for n in ("R", "G", "B", "L", "u", "v")}

    def feat(g0, sig):
        return Feature(
            kind="ellipsoid",
            centroid_m=np.array([1.0, 2.0, 0.5]),
            axes_m=np.array([0.1, 0.08, 0.05]),
            quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
            means={**means, **{g: g0 + k for k, g in enumerate(gis)}},
            sigmas={**{n: 0.01 for n in cfg.metrics}, **{g: sig for g in gis}},
        )

    buf.add_features([feat(2.0, 1.0), feat(4.0, 1.0)])  # one feature seen twice
    ops.dbutil_cycle(store, buf)
    r = store.get(store.ids())
    cols = [cfg.metrics.index(g) for g in gis]
    assert len(r) == 1 and np.allclose(r.values[0, cols], [3.0, 4.0, 5.0, 6.0])
    assert np.allclose(r.sigmas[0, cols], 1 / np.sqrt(2))
    buf.add_features([feat(6.0, 1.0 / np.sqrt(2))], ids=r.ids)  # inverse-variance update
    ops.dbutil_cycle(store, buf)
    r = store.get(store.ids())
    assert np.allclose(r.values[0, cols], [4.5, 5.5, 6.5, 7.5]) and r.n_obs[0] == 3
    rec = map_json(store)["features"][0]
    assert rec["means"]["surface_roughness"] == pytest.approx(7.5)
