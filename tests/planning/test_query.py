"""The plan-query-replan loop (thesis section V.B) against brute-force prism tests."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config import InputError, PlanningConfig
from cans.planning import (
    Obstacle,
    StoreSource,
    brute_force_source,
    clearance,
    obstacles_in_prism,
    path_prism,
    plan_with_queries,
)


def _field(seed: int, n: int):
    rng = np.random.default_rng(seed)
    obs = []
    while len(obs) < n:
        q = rng.normal(size=4)
        kind = "prism" if rng.random() < 0.3 else "ellipsoid"
        o = Obstacle(
            kind,
            rng.uniform([-2, -4, -2], [6, 4, 2]),
            rng.uniform(0.08, 0.4, 3),
            q / np.linalg.norm(q),
            id=100 + len(obs),
        )
        if clearance(np.array([[0.0, 0, 0], [3.6, 0, 0]]), [o]).min() > 0.15:
            obs.append(o)
    return obs


def _brute_in_prism(obs, prism, margin):
    """Independent truth: distance from each obstacle's centre to the box (centre and half
    extents in the prism frame) against its inflated bounding radius."""
    mid = 0.5 * (prism.lo + prism.hi)
    half = 0.5 * (prism.hi - prism.lo)
    out = set()
    for o in obs:
        q = np.abs(prism.rotation.T @ o.center_m - mid)
        if np.linalg.norm(np.maximum(q - half, 0.0)) <= o.bounding_radius(margin):
            out.add(o.id)
    return out


class CountingSource:
    def __init__(self, obs):
        self.inner = brute_force_source(obs)
        self.boxes = []

    def __call__(self, lo, hi):
        self.boxes.append((np.array(lo), np.array(hi)))
        return self.inner(lo, hi)


@pytest.mark.parametrize("oriented", [True, False])
def test_loop_converges_and_fetches_exactly_the_prism_obstacles(oriented):
    obs = _field(0, 150)
    cfg = PlanningConfig(prism_oriented=oriented)
    src = CountingSource(obs)
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], src, cfg)
    assert res.converged
    assert res.trajectory.success, res.trajectory.reason
    assert res.queries == len(src.boxes) >= res.rounds >= 2
    truth = set()
    for prism in res.prisms:
        truth |= _brute_in_prism(obs, prism, cfg.safety_margin_m)
    assert {o.id for o in res.obstacles} == truth
    assert 0 < len(truth) < len(obs)  # the query is selective
    # The final path avoids every obstacle of the map, not only those fetched.
    assert clearance(res.trajectory.sample(1000)[1], obs).min() > 0
    # The last prism holds nothing that was not already known.
    prism = path_prism(
        res.trajectory.sample(cfg.check_samples)[1], cfg.prism_margin_m, oriented=oriented
    )
    assert _brute_in_prism(obs, prism, cfg.safety_margin_m) <= truth


def test_large_obstacle_centred_outside_the_prism_is_found():
    big = Obstacle("ellipsoid", [1.8, 2.4, 0.0], [0.3, 2.5, 0.3], id=1)  # reaches y = -0.1
    small = Obstacle("ellipsoid", [1.8, 0.0, 0.0], [0.15, 0.15, 0.15], id=2)
    cfg = PlanningConfig(prism_margin_m=0.1, max_extent_m=0.5)
    # A source with larger_than() finds it wherever its centre is.
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], brute_force_source([big, small]), cfg)
    assert {o.id for o in res.obstacles} == {1, 2}
    assert clearance(res.trajectory.sample(1000)[1], [big, small]).min() > 0
    # A bare box query needs max_extent_m to cover the largest obstacle ...
    inner = brute_force_source([big, small])
    bare = lambda lo, hi: inner(lo, hi)  # noqa: E731
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], bare, cfg)
    assert {o.id for o in res.obstacles} == {2}  # the documented limitation
    res = plan_with_queries(
        [0, 0, 0], [3.6, 0, 0], bare, cfg.model_copy(update={"max_extent_m": 2.5})
    )
    assert {o.id for o in res.obstacles} == {1, 2}


def test_max_replans_limits_the_loop():
    obs = _field(1, 120)
    cfg = PlanningConfig(max_replans=1)
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], brute_force_source(obs), cfg)
    assert res.rounds == 2 and not res.converged
    assert len(res.obstacles) > 0


@pytest.mark.parametrize("oriented", [True, False])
def test_obstacles_in_prism_matches_brute_force(oriented):
    obs = _field(2, 200)
    s = np.linspace(0, 1, 50)[:, None]
    path = (1 - s) * np.array([-1.0, -3.0, -1.0]) + s * np.array([4.0, 3.0, 1.0])
    path[:, 2] += 0.3 * np.sin(np.pi * s[:, 0])
    prism = path_prism(path, 0.3, oriented=oriented)
    got = {o.id for o in obstacles_in_prism(obs, prism, 0.05)}
    assert got == _brute_in_prism(obs, prism, 0.05) and got
    # The prism holds the path with the margin; its hull holds the prism.
    local = path @ prism.rotation
    assert (local >= prism.lo + 0.3 - 1e-9).all() and (local <= prism.hi - 0.3 + 1e-9).all()
    lo, hi = prism.aabb()
    assert (path >= lo).all() and (path <= hi).all()
    np.testing.assert_allclose(prism.rotation.T @ prism.rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(prism.rotation) == pytest.approx(1.0)


def test_oriented_prism_is_smaller_for_a_diagonal_path():
    s = np.linspace(0, 1, 100)[:, None]
    path = s * np.array([3.0, 3.0, 1.0])
    oriented = path_prism(path, 0.2)
    aligned = path_prism(path, 0.2, oriented=False)
    assert oriented.volume_m3 < 0.1 * aligned.volume_m3
    np.testing.assert_allclose(aligned.rotation, np.eye(3))


def test_bad_query_input():
    with pytest.raises(InputError, match="query"):
        plan_with_queries([0, 0, 0], [1, 0, 0], "not callable")
    with pytest.raises(InputError, match="positions"):
        path_prism(np.zeros((0, 3)), 0.1)


class FakeStore:
    """A minimal stand-in with the kvdb Store's search/get contract (NaN = unbounded)."""

    metrics = ["L", "x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw"]

    def __init__(self, obs):
        self.values = np.array([[50.0, *o.center_m, *o.axes_m, *o.quat_xyzw] for o in obs])
        self.kinds = [o.kind for o in obs]
        self.ids = np.array([o.id for o in obs])

    def search(self, lo, hi):
        lo = np.where(np.isnan(lo), -np.inf, lo)
        hi = np.where(np.isnan(hi), np.inf, hi)
        ok = ((self.values >= lo) & (self.values <= hi)).all(axis=1)
        return self.ids[ok]

    def get(self, ids):
        rows = [int(np.nonzero(self.ids == i)[0][0]) for i in ids]
        return {"values": self.values[rows], "kinds": [self.kinds[r] for r in rows]}


def test_store_source_agrees_with_brute_force():
    obs = _field(3, 100)
    src = StoreSource(FakeStore(obs))
    ref = brute_force_source(obs)
    lo, hi = np.array([0.0, -1, -1]), np.array([3.0, 1, 1])
    a = sorted(o.id for o in src(lo, hi))
    b = sorted(o.id for o in ref(lo, hi))
    assert a == b and len(a) > 0
    by_id = {o.id: o for o in obs}
    for o in src(lo, hi):
        assert o.kind == by_id[o.id].kind
        np.testing.assert_allclose(o.axes_m, by_id[o.id].axes_m)
    big = sorted(o.id for o in src.larger_than(0.45))
    assert big == sorted(o.id for o in obs if o.bounding_radius() > 0.45) and big
    with pytest.raises(InputError, match="missing"):
        StoreSource(type("S", (), {"metrics": ["x", "y"]})())


def test_store_source_with_the_kvdb_store():
    from cans.kvdb import store as store_mod

    obs = _field(4, 60)
    names = list(StoreSource.NAMES)
    store = store_mod.Store(names)
    vals = np.array([[*o.center_m, *o.axes_m, *o.quat_xyzw] for o in obs])
    ids = store.add(vals, None, [o.kind for o in obs])
    src = StoreSource(store)
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], src, PlanningConfig())
    assert res.converged and res.trajectory.success
    assert src.queries >= res.queries  # larger_than() makes three range searches
    ref = plan_with_queries([0, 0, 0], [3.6, 0, 0], brute_force_source(obs), PlanningConfig())
    id_map = dict(zip([o.id for o in obs], np.asarray(ids).tolist(), strict=True))
    assert sorted(o.id for o in res.obstacles) == sorted(id_map[o.id] for o in ref.obstacles)


def test_loop_time_limit_stops_new_rounds():
    obs = _field(5, 120)
    cfg = PlanningConfig(loop_time_limit_s=1e-6)
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], brute_force_source(obs), cfg)
    assert res.rounds == 1 and res.queries == 0 and not res.converged


def test_replanner_carries_obstacles_and_takes_updates():
    from cans.planning import Replanner

    ob = Obstacle("ellipsoid", [1.8, 0.05, 0.0], [0.3, 0.3, 0.3], id=9)
    world = [ob]
    rp = Replanner(lambda lo, hi: brute_force_source(world)(lo, hi))
    first = rp.step([0, 0, 0, 0, 0, 0], [3.6, 0, 0])
    assert first.trajectory.success and [o.id for o in first.obstacles] == [9]
    # The feature moves in the map: the next cycle uses its new geometry.
    world[0] = Obstacle("ellipsoid", [1.8, -0.05, 0.0], [0.35, 0.35, 0.35], id=9)
    second = rp.step([0, 0, 0], [3.6, 0, 0])
    (o,) = second.obstacles
    np.testing.assert_array_equal(o.axes_m, [0.35, 0.35, 0.35])
    assert clearance(second.trajectory.sample(1000)[1], world).min() > 0
    rp.reset()
    assert rp.known == [] and rp.last is None


def test_loop_with_warm_starts():
    obs = _field(0, 150)
    cfg = PlanningConfig(warm_start=True)
    res = plan_with_queries([0, 0, 0], [3.6, 0, 0], brute_force_source(obs), cfg)
    assert res.converged and res.trajectory.success
    assert clearance(res.trajectory.sample(1000)[1], obs).min() > 0
