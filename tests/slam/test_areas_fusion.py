"""Areas of interest through the association and map upkeep: several parts of one surface take
one map area, classes never mix, stored parts of one surface merge; over a lap of the synthetic
orbit (true poses) each true surface ends as one area of its class, near its seen part."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.agents.runtime.convert import feature_arrays
from cans.agents.runtime.messages import FeaturesMsg
from cans.config import CansConfig
from cans.config.kvdb import KvdbConfig
from cans.config.metrics import STORE_DEFAULT
from cans.imaging.areas import classify_areas, extract_areas
from cans.imaging.channels import compute_channels
from cans.imaging.evaluation.areas import SurfaceCoverage, scene_surfaces, score_areas
from cans.imaging.pipeline import ImagingPipeline
from cans.imaging.sources.synthetic import SyntheticSource
from cans.kvdb.ops import Buffer, dbutil_cycle
from cans.kvdb.store import Store
from cans.slam.association import associate_arrays, globalise_values
from cans.slam.mapping import merge_areas

M = list(STORE_DEFAULT)
J = {n: j for j, n in enumerate(M)}


def _area(c, a, b, code=0.0, tilt_deg=0.0) -> np.ndarray:
    v = np.full(len(M), 100.0)
    v[0:3] = c
    v[3:6] = (a, b, 0.003)
    v[6:10] = Rotation.from_euler("x", tilt_deg, degrees=True).as_quat()
    v[J["area_class"]] = code
    return v


def _sig(n: int) -> np.ndarray:
    s = np.full((n, len(M)), 0.5)
    s[:, [J[k] for k in "xyzab"]] = 2.0
    s[:, J["area_class"]] = 0.0
    return s


def test_parts_of_a_surface_share_its_map_area_and_classes_never_mix():
    store = Store(M)
    floor, steep = store.add(
        np.array([_area([0, 0, 0], 2.0, 2.0), _area([0, 2, 1], 2.0, 1.0, 2.0, 90.0)]),
        _sig(2), "area",
    )  # fmt: skip
    obs = np.array([
        _area([-1.0, 0.5, 0.01], 0.6, 0.4),  # two parts of the floor beside a table
        _area([1.2, -0.5, 0.0], 0.5, 0.4),
        _area([0.0, 0.0, 0.0], 0.5, 0.5, code=1.0),  # on the floor, but rough: no match
        _area([0.3, 2.0, 1.2], 0.8, 0.5, 2.0, 90.0),  # part of the wall
        _area([0.0, 0.0, 0.5], 0.5, 0.5),  # a table top above the floor: no match
    ])  # fmt: skip
    far = np.tile([0.0, 0.0, 3.0], (len(obs), 1))  # camera-frame centroids for the gate

    def gate(o, mp):  # a gate that refuses every pair: areas do not go through it
        return np.full(len(o), np.inf)

    res = associate_arrays(obs, _sig(len(obs)), ["area"] * len(obs), far, store, KvdbConfig(),
                           gate=gate, gate_threshold=1.0)  # fmt: skip
    assert res.pairs.tolist() == [[0, floor], [1, floor], [3, steep]]
    assert res.unmatched.tolist() == [2, 4]


def test_stored_parts_of_one_surface_merge_into_one_area():
    store = Store(M)
    ids = store.add(
        np.array([
            _area([0, 0, 0], 1.0, 0.5), _area([1.8, 0, 0.01], 1.0, 0.5),  # overlap: one
            _area([0.5, 0, 0], 0.5, 0.5, code=1.0),  # another class
            _area([5.0, 0, 0], 0.5, 0.5),  # apart
        ]),
        _sig(4), "area", n_obs=np.array([5, 3, 4, 2]),
    )  # fmt: skip
    log: list = []
    assert merge_areas(store, log=log) == 1
    assert log == [(int(ids[1]), int(ids[0]))]
    r = store.get([ids[0]])
    assert r.n_obs[0] == 8
    assert r.values[0, 0] == pytest.approx(0.9, abs=1e-6)  # x from -1 to 2.8
    assert r.values[0, 3] == pytest.approx(1.9, abs=1e-6)
    assert sorted(store.ids().tolist()) == sorted([ids[0], ids[2], ids[3]])
    assert merge_areas(store) == 0


def test_a_lap_maps_each_true_surface_as_one_area_of_its_class():
    cfg = CansConfig()
    src = SyntheticSource(0)
    p = ImagingPipeline(cfg)
    store = Store(M, cfg.kvdb)
    surfaces = scene_surfaces(src.scene)
    cov = SurfaceCoverage(surfaces)
    for k in range(0, 300, 15):
        f = src.frame(k)
        cov.add(f.depth_m, f.intrinsics, f.T_world_camera_gt)
        ch = compute_channels(f, p.channel_names, cfg.imaging.channels)
        areas = extract_areas(ch, p.feature_channels, cfg.imaging.areas, focal_px=f.intrinsics.fx)
        cam = feature_arrays(FeaturesMsg.from_features(f.stamp_s, k, areas), M)
        w = classify_areas(globalise_values(cam.values, M, f.T_world_camera_gt), cam.kinds, M,
                           cfg.imaging.areas)  # fmt: skip
        ok = np.isfinite(w).all(axis=1)
        kinds = [x for x, o in zip(cam.kinds, ok, strict=True) if o]
        ids = np.full(int(ok.sum()), -1)
        if len(store):
            res = associate_arrays(w[ok], cam.sigmas[ok], kinds, cam.centroid_m[ok], store,
                                   cfg.kvdb)  # fmt: skip
            ids[res.pairs[:, 0]] = res.pairs[:, 1]
        buf = Buffer(M)
        buf.add(w[ok], cam.sigmas[ok], kinds, ids, stamp_s=f.stamp_s)
        dbutil_cycle(store, buf)
        merge_areas(store)
    r = store.rows()
    v = r.values
    names = cfg.imaging.areas.classes
    score = score_areas(v[:, 0:3], v[:, 3:6], v[:, 6:10], [names[int(c)] for c in v[:, J["area_class"]]],
                        surfaces, cov)  # fmt: skip
    got = score["surfaces"]
    for name in ("floor", "table_top", "wall_x-", "wall_x+", "wall_y-", "wall_y+"):
        want = got[name]["class"]
        # one area of the surface's class (small ones of another class may lie on it too:
        # the bases of objects on the table)
        assert got[name]["classes"].count(want) == 1, (name, got[name])
        # against the part seen (measured: centroids 0.06-0.20 m, extents 0.08-0.58 m off;
        # the table top, seen whole, 0.08 and 0.09 m)
        tol = 0.15 if name == "table_top" else 0.6
        assert got[name]["centroid_error_m"] < min(tol, 0.3), (name, got[name])
        assert got[name]["extent_error_m"] < tol, (name, got[name])
    assert score["precision"] == {"flat": 1.0, "steep": 1.0}
