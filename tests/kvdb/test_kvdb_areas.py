"""Areas of interest in the store: the kind, the class code in range queries and SQLite, the
plane tests and the union against brute force, and the collapse/update that never fuses
areas of different classes or surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config.kvdb import KvdbConfig
from cans.config.metrics import STORE_DEFAULT
from cans.kvdb.geometry import planes_overlap, union_in_plane
from cans.kvdb.ops import Buffer, collapse_buffer, dbutil_cycle
from cans.kvdb.persist import load_sqlite_store
from cans.kvdb.query import range_rows
from cans.kvdb.store import Store

M = list(STORE_DEFAULT)
J = {n: j for j, n in enumerate(M)}


def _area(c, a, b, yaw_deg=0.0, code=0.0, tilt_deg=0.0) -> np.ndarray:
    v = np.full(len(M), 100.0)
    v[0:3] = c
    v[3:6] = (a, b, 0.003)
    v[6:10] = Rotation.from_euler("zx", [yaw_deg, tilt_deg], degrees=True).as_quat()
    v[J["area_class"]] = code
    return v


def _sig(n: int) -> np.ndarray:
    """Uncertainties as imaging gives an area: its centroid and extents wide (the visible part
    of a surface moves with the view), its class exact."""
    s = np.full((n, len(M)), 0.5)
    s[:, [J[k] for k in "xyzab"]] = 2.0
    s[:, J["area_class"]] = 0.0
    return s


def _points(v: np.ndarray, n: int, rng) -> np.ndarray:
    """Points spread over an area's rectangle (world)."""
    R = Rotation.from_quat(v[6:10]).as_matrix()
    uv = rng.uniform(-1, 1, (n, 2)) * v[3:5]
    return v[:3] + uv @ R[:, :2].T


def test_plane_overlap_against_point_samples():
    rng = np.random.default_rng(3)
    base = _area([0, 0, 0], 1.0, 0.5)
    cases = [
        (_area([1.4, 0.0, 0.0], 0.5, 0.5), True),  # overlapping in x
        (_area([1.6, 0.0, 0.0], 0.5, 0.5), False),  # 0.1 m apart
        (_area([0.5, 0.3, 0.04], 0.5, 0.5), True),  # 4 cm above: the same plane (5 cm)
        (_area([0.5, 0.3, 0.2], 0.5, 0.5), False),  # a table top above a floor
        (_area([0.5, 0.0, 0.0], 0.5, 0.5, tilt_deg=90), False),  # a wall
        (_area([1.3, 0.7, 0.0], 0.5, 0.5, yaw_deg=45), True),  # the base's corner is inside
        (_area([1.5, 1.0, 0.0], 0.5, 0.5, yaw_deg=45), False),  # its edge passes the corner
    ]
    for v, want in cases:
        got = planes_overlap(v[None, :3], v[None, 3:6], v[None, 6:10], base[None, :3],
                             base[None, 3:6], base[None, 6:10], 15.0, 0.05)[0]  # fmt: skip
        assert got == want, v[:3]
        if abs(v[2]) <= 0.05 and abs(Rotation.from_quat(v[6:10]).as_matrix()[2, 2]) > 0.99:
            # coplanar: brute force, some point of the one lies inside the other
            p = _points(v, 20000, rng)
            inside = (np.abs(p[:, 0]) <= 1.0) & (np.abs(p[:, 1]) <= 0.5)
            assert inside.any() == want, v[:3]


def test_union_of_parts_against_their_bounding_rectangle():
    # parts of one strip of floor, axis-aligned (one turned by 90 degrees, the same rectangle
    # frame): the union is their bounding box (brute force: the corners), the smallest
    parts = np.array([_area([0, 0, 0], 1.0, 0.5), _area([1.5, 0.1, 0.0], 1.0, 0.4),
                      _area([0.5, -0.1, 0.0], 0.3, 0.6, yaw_deg=90)])  # fmt: skip
    cen, ext, quat = union_in_plane(np.array([0]), parts[:, :3], parts[:, 3:6], parts[:, 6:10],
                                    parts[:, :3].mean(axis=0)[None], parts[:1, 6:10])  # fmt: skip
    corners = []
    for v in parts:
        R = Rotation.from_quat(v[6:10]).as_matrix()
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                corners.append(v[:3] + s1 * v[3] * R[:, 0] + s2 * v[4] * R[:, 1])
    corners = np.array(corners)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    assert cen[0] == pytest.approx((lo + hi) / 2, abs=1e-9)
    assert sorted(ext[0], reverse=True) == pytest.approx(sorted((hi - lo)[:2] / 2, reverse=True))
    assert ext[0, 0] >= ext[0, 1]
    # a part turned by 30 degrees: inside the bounding box of its corners, and at least the
    # extent of its own inscribed ellipse (its support along each axis)
    turned = np.vstack([parts[:1], _area([1.5, 0.0, 0.0], 1.0, 0.4, yaw_deg=30)])
    cen, ext, _ = union_in_plane(np.array([0]), turned[:, :3], turned[:, 3:6], turned[:, 6:10],
                                 turned[:, :3].mean(axis=0)[None], turned[:1, 6:10])  # fmt: skip
    far = 1.5 + 1.0 * np.cos(np.radians(30)) + 0.4 * np.sin(np.radians(30))  # corner bound
    ell = 1.5 + np.hypot(1.0 * np.cos(np.radians(30)), 0.4 * np.sin(np.radians(30)))
    assert ell - 1e-9 <= cen[0, 0] + ext[0, 0] <= far + 1e-9
    # one part: itself
    c1, e1, q1 = union_in_plane(np.array([0]), parts[:1, :3], parts[:1, 3:6], parts[:1, 6:10],
                                parts[:1, :3], parts[:1, 6:10])  # fmt: skip
    assert c1[0] == pytest.approx(parts[0, :3]) and e1[0] == pytest.approx([1.0, 0.5])


def test_the_store_keeps_areas_and_their_class_code(tmp_path):
    s = Store.open(tmp_path / "map.sqlite", M, KvdbConfig())
    vals = np.array([_area([0, 0, 0], 1, 1, code=0), _area([2, 0, 0], 1, 1, code=2),
                     _area([4, 0, 0], 1, 1, code=0)])  # fmt: skip
    ell = vals[0].copy()
    ell[J["area_class"]] = -1
    ids = s.add(np.vstack([vals, ell]), _sig(4), ["area", "area", "area", "ellipsoid"])
    s.commit()
    lo = np.full(len(M), np.nan)
    hi = np.full(len(M), np.nan)
    lo[J["area_class"]] = hi[J["area_class"]] = 0.0
    rows, n = s.search_rows(lo, hi, kind="area")
    assert rows.ids.tolist() == [ids[0], ids[2]] and rows.kinds == ("area", "area") and n == 2
    rows, _ = s.search_rows(np.full(len(M), np.nan), np.full(len(M), np.nan))
    assert rows.kinds == ("area", "area", "area", "ellipsoid")  # not taken for ellipsoids
    got = range_rows(s, lo[None].copy(), hi[None].copy(), np.array([J["area_class"]]), 2, 10)
    assert got.ids.tolist() == [ids[0], ids[2]]
    s.close()
    back = load_sqlite_store(tmp_path / "map.sqlite")
    r = back.rows()
    assert r.kinds == ("area", "area", "area", "ellipsoid")
    assert r.values[:, J["area_class"]].tolist() == [0.0, 2.0, 0.0, -1.0]
    with pytest.raises(Exception, match="kind"):
        s2 = Store(M)
        s2.search_rows(lo, hi, kind="blob")


def test_collapse_fuses_parts_of_one_surface_of_one_class_only():
    parts = [
        _area([0.0, 0, 0], 1.0, 0.5, code=0),
        _area([1.2, 0, 0], 0.5, 0.5, code=0),  # overlaps the first: one floor
        _area([0.5, 0, 0], 0.5, 0.5, code=1),  # overlaps, another class: apart
        _area([0.5, 0, 0.3], 0.5, 0.5, code=0),  # 30 cm above: another surface
    ]
    b = Buffer(M)
    b.add(np.array(parts), _sig(4), "area", [-1] * 4)
    col = collapse_buffer(b, KvdbConfig())
    assert len(col) == 3
    fused = col.values[0]
    assert fused[J["area_class"]] == 0 and col.n_obs[0] == 2
    # the union of the two floor parts: x from -1 to 1.7, y from -0.5 to 0.5
    assert fused[0] == pytest.approx(0.35, abs=1e-6) and fused[3] == pytest.approx(1.35, abs=1e-6)
    assert fused[4] == pytest.approx(0.5, abs=1e-6)
    assert sorted(col.values[1:, J["area_class"]].tolist()) == [0.0, 1.0]


def test_update_grows_a_stored_area_by_its_new_part():
    s = Store(M)
    (fid,) = s.add(_area([0, 0, 0], 1.0, 0.5)[None], _sig(1), "area")
    b = Buffer(M)
    b.add(_area([1.5, 0, 0], 1.0, 0.5)[None], _sig(1), "area", [fid])
    dbutil_cycle(s, b)
    r = s.get([fid])
    assert r.n_obs[0] == 2 and r.values[0, J["area_class"]] == 0.0
    assert r.values[0, 0] == pytest.approx(0.75, abs=1e-6)
    assert r.values[0, 3] == pytest.approx(1.75, abs=1e-6)
    assert r.values[0, 4] == pytest.approx(0.5, abs=1e-6)
