"""A smoke run of the planning benchmark (``cans bench planning``)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest


def test_bench_smoke(tmp_path, capsys):
    from cans.agents.bench import planning as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    png = tmp_path / "b.png"
    args = parser.parse_args(
        ["--sizes", "5", "--fields", "2", "--rrt-time", "0", "--plot", str(png), "--json",
         "--map-seeds"]
    )  # fmt: skip
    assert bench.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    s = out["sizes"]["5"]
    assert s["fields"] == 2 and s["astro"]["success_rate"] == 1.0
    assert s["astro"]["max_bc_error_m"] < 1e-9
    assert png.stat().st_size > 1000


def _fake_run(path, obstacles, positions):
    """A run folder with ``map.json`` (the given obstacles) and ``trajectory.tum``."""
    path.mkdir()
    feats = [
        {"id": i, "kind": k, "centroid": list(c), "axes": list(a), "quat_xyzw": [0, 0, 0, 1]}
        for i, (k, c, a) in enumerate(obstacles)
    ]
    (path / "map.json").write_text(json.dumps({"features": feats}))
    lines = [f"{0.1 * i:.3f} {x} {y} {z} 0 0 0 1" for i, (x, y, z) in enumerate(positions)]
    (path / "trajectory.tum").write_text("\n".join(lines) + "\n")


def test_map_case_counts_visited_space_inside_obstacles_and_plans_between_poses(tmp_path):
    from cans.agents.bench import planning as bench

    # a camera ring of radius 1 m around a box 0.3 m half wide at the centre; a thin plate
    # (a wall patch) at x = 2; one extra pose inside the plate
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), np.full(24, 0.5)], axis=1)
    obstacles = [("prism", (0, 0, 0.5), (0.3, 0.3, 0.3)), ("prism", (2, 0, 0.5), (0.005, 1, 1))]
    _fake_run(tmp_path / "ok", obstacles, ring)
    _fake_run(tmp_path / "bad", obstacles, np.vstack([ring, [[2.0, 0.0, 0.5]]]))
    ok = bench.map_case(tmp_path / "ok", pairs=6, seed=1)
    assert ok["poses_inside"] == 0 and ok["pairs"] == 6
    # nearest pose to the box: at 45 degrees, to its vertical edge (0.3, 0.3)
    assert ok["pose_clearance_m"] == pytest.approx(np.sqrt(2) * (np.cos(np.pi / 4) - 0.3))
    assert ok["success_rate"] == 1.0 and ok["clearance_m"]["min"] > 0
    # straight lines through the box's side of the ring need detours: some paths are longer
    assert all(r["distance_m"] >= 0.5 for r in ok["rows"])
    bad = bench.map_case(tmp_path / "bad", pairs=6, seed=1)
    assert bad["poses_inside"] == 1 and bad["pose_clearance_m"] < 0
