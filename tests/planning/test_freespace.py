"""The free-space record against a closed-form scene: a camera facing a wall."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from cans.config import InputError
from cans.planning.freespace import FREE, OCCUPIED, UNKNOWN, FreeSpace

INTR = SimpleNamespace(fx=40.0, fy=40.0, cx=32.0, cy=24.0)  # 64 x 48: tan(half fov) 0.8, 0.6
EYE = np.array([0.25, 1.5, 1.5])
WALL_X = 2.05  # the middle of the voxels x in [2.0, 2.1]


def _pose():
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical z = world x
    T[:3, 3] = EYE
    return T


def _grid():
    fs = FreeSpace([0, 0, 0], [3, 3, 3], 0.1)
    depth = np.full((48, 64), WALL_X - EYE[0])  # a wall across the optical axis: depth constant
    assert fs.integrate(depth, INTR, _pose(), stride=1) == 48 * 64
    return fs


def _in_frustum(p, shrink=1.0):
    """Points (n, 3) inside the pyramid of the view (lateral limits scaled by ``shrink``)."""
    t = p[:, 0] - EYE[0]
    return (
        (t > 0)
        & (np.abs(p[:, 1] - EYE[1]) < 0.8 * shrink * t)
        & (np.abs(p[:, 2] - EYE[2]) < 0.6 * shrink * t)
    )


def test_voxels_before_the_wall_are_free_the_wall_occupied_behind_unknown():
    fs = _grid()
    st = fs.states()
    corners = np.array(list(itertools.product((0, 1), repeat=3)), float) * 0.1
    n_free = n_occ = 0
    for idx in itertools.product(*(range(s) for s in fs.shape)):
        lo = fs.lo + np.array(idx) * 0.1
        cube = lo + corners
        s = st[idx]
        if lo[0] >= 2.1 - 1e-9:
            assert s == UNKNOWN  # behind the wall
        elif not _in_frustum(cube, 1.03).any() and not (np.floor((EYE - lo) / 0.1) == 0).all():
            assert s == UNKNOWN, idx  # no ray enters it (the camera's own voxel aside)
        elif _in_frustum(cube, 0.97).all() and lo[0] + 0.1 <= 2.0 + 1e-9:
            assert s == FREE, idx  # wholly inside the view, before the wall
            n_free += 1
        elif abs(lo[0] - 2.0) < 1e-9 and _in_frustum(cube + [0.1, 0, 0], 0.9).all():
            assert s == OCCUPIED, idx  # the wall's voxels where the rays end
            n_occ += 1
    assert n_free > 300 and n_occ > 100
    assert fs.state(EYE[None])[0] == FREE  # the camera's own voxel
    assert fs.state(np.array([[WALL_X, 1.5, 1.5], [2.5, 1.5, 1.5], [9.0, 0, 0]])).tolist() == [
        OCCUPIED,
        UNKNOWN,
        -1,
    ]


def test_frontiers_are_free_voxels_next_to_unknown_ones():
    fs = _grid()
    st = fs.states()
    fr = fs.frontiers()
    idx, inside = fs.index(fr)
    assert inside.all() and len(fr) > 50
    assert (st[idx[:, 0], idx[:, 1], idx[:, 2]] == FREE).all()
    # brute force: every free voxel with an unknown face-neighbour, and only those
    want = set()
    for i in map(tuple, np.argwhere(st == FREE)):
        for a, s in itertools.product(range(3), (-1, 1)):
            j = list(i)
            j[a] += s
            if 0 <= j[a] < fs.shape[a] and st[tuple(j)] == UNKNOWN:
                want.add(i)
    assert set(map(tuple, idx)) == want
    assert (fr[:, 0] < 2.0).all()  # nothing behind the wall


def test_far_returns_clear_space_without_a_hit_and_bad_input_is_refused():
    fs = FreeSpace([0, 0, 0], [3, 3, 3], 0.1)
    fs.integrate(np.full((48, 64), WALL_X - EYE[0]), INTR, _pose(), max_range_m=1.0)
    st = fs.states()
    assert (st != OCCUPIED).all() and (st == FREE).sum() > 20
    assert fs.state(np.array([[1.6, 1.5, 1.5]]))[0] == UNKNOWN  # beyond the 1 m range
    with pytest.raises(InputError, match="lo_m < hi_m"):
        FreeSpace([0, 0, 0], [1, 0, 1])
    with pytest.raises(InputError, match="voxel_m"):
        FreeSpace([0, 0, 0], [1, 1, 1], 0.0)
    with pytest.raises(InputError, match="stride"):
        fs.integrate(np.ones((4, 4)), INTR, _pose(), stride=0)
    with pytest.raises(InputError, match="intrinsics"):
        fs.integrate(np.ones((4, 4)), object(), _pose())


def test_an_obstacle_in_space_seen_free_is_vetoed_one_on_the_wall_kept(tmp_path):
    from cans.planning.freespace import veto_obstacles
    from cans.planning.obstacles import Obstacle

    fs = _grid()
    ghost = Obstacle("prism", [1.2, 1.5, 1.5], [0.1, 0.1, 0.1], id=1)  # in the view, before it
    plate = Obstacle("prism", [WALL_X, 1.5, 1.5], [0.005, 0.5, 0.4], id=2)  # the wall itself
    behind = Obstacle("ellipsoid", [2.5, 1.5, 1.5], [0.2, 0.2, 0.2], id=3)  # never seen
    kept, vetoed = veto_obstacles([ghost, plate, behind], fs)
    assert [o.id for o in vetoed] == [1] and [o.id for o in kept] == [2, 3]
    # the record round-trips through a file
    fs.save(tmp_path / "fs.npz")
    back = FreeSpace.load(tmp_path / "fs.npz")
    assert np.array_equal(back.odds, fs.odds) and np.array_equal(back.touched, fs.touched)
    assert back.shape == fs.shape and np.allclose(back.lo, fs.lo)
