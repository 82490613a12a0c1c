"""The occupancy-grid reference the planners are measured against."""

from __future__ import annotations

import numpy as np
import pytest

from cans.planning import Obstacle
from cans.planning.grid import grid_shortest_path, occupancy_grid

LO, HI = np.zeros(3), np.array([2.0, 1.0, 1.0])


def test_empty_room_paths_are_lattice_distances():
    grid = occupancy_grid([], LO, HI, 0.1)
    assert grid.occupied.shape == (20, 10, 10)
    a, b = grid.center((1, 2, 3)), grid.center((11, 2, 3))
    assert grid_shortest_path(grid, a, b) == pytest.approx(1.0)
    c = grid.center((6, 7, 8))  # (5, 5, 5) cells away: a pure diagonal
    assert grid_shortest_path(grid, a, c) == pytest.approx(0.5 * np.sqrt(3))


def test_wall_with_and_without_a_hole():
    wall = [
        Obstacle("prism", [1.0, 0.5, 0.25], [0.05, 0.6, 0.25]),  # lower part of a wall
    ]
    grid = occupancy_grid(wall, LO, HI, 0.05)
    a, b = np.array([0.3, 0.5, 0.2]), np.array([1.7, 0.5, 0.2])
    d = grid_shortest_path(grid, a, b)
    assert np.isfinite(d) and d > np.linalg.norm(b - a) + 0.3  # over the top of the wall
    closed = wall + [Obstacle("prism", [1.0, 0.5, 0.75], [0.05, 0.6, 0.3])]
    assert grid_shortest_path(occupancy_grid(closed, LO, HI, 0.05), a, b) == np.inf
    # Occupancy matches a direct inside test of the cell centres.
    inside = [
        abs(grid.center(i)[0] - 1.0) < 0.05 and grid.center(i)[2] < 0.5
        for i in np.ndindex(grid.occupied.shape)
    ]
    assert np.array_equal(grid.occupied.ravel(), np.array(inside))
