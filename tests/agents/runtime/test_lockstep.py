"""The lockstep runtime end to end on a small synthetic sequence."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cans.agents.runtime.lockstep import run_lockstep
from cans.agents.runtime.run_folder import RunError
from cans.config import load_config
from cans.imaging.sources.synthetic import SyntheticSource
from cans.slam.evaluation import Trajectory, evaluate_trajectories, read_tum_trajectory

FRAMES = 12


def _source(seed: int = 1) -> SyntheticSource:
    return SyntheticSource(seed, frames=FRAMES, width=320, height=240)


def _config():
    # smaller frames: scale the pixel-count predicates by the area ratio (1/4)
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=57",
            "imaging.predicates.max_pixels=2000",
            "imaging.extraction.min_patch_points=40",
        ],
        env={},
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    summary = run_lockstep(_source(), out / "a", _config(), dump_features=True, progress=False)
    return out, summary


def test_outputs_are_written(run_dir):
    out, summary = run_dir
    a = out / "a"
    for name in (
        "trajectory.tum",
        "map.sqlite",
        "map.json",
        "timing.csv",
        "summary.json",
        "features.jsonl",
    ):
        assert (a / name).is_file(), name
    traj = read_tum_trajectory(a / "trajectory.tum")
    assert len(traj) == FRAMES
    assert summary["frames"] == FRAMES
    lines = (a / "features.jsonl").read_text().splitlines()
    assert len(lines) == FRAMES and "features" in json.loads(lines[0])
    m = json.loads((a / "map.json").read_text())
    assert m["features"] and {"id", "kind", "centroid", "axes", "quat_xyzw", "n_obs"} <= set(
        m["features"][0]
    )
    timing = (a / "timing.csv").read_text().splitlines()
    assert timing[0] == "frame,stage,ms" and sum(",total," in t for t in timing) == FRAMES


def test_same_input_gives_identical_outputs(run_dir):
    # "a" ran with the default read-ahead (imaging in a thread), "b" without: same bytes
    out, summary = run_dir
    assert summary["read_ahead"] > 0
    run_lockstep(_source(), out / "b", _config(), dump_features=True, progress=False, read_ahead=0)
    for name in ("trajectory.tum", "map.json", "features.jsonl"):
        assert (out / "a" / name).read_bytes() == (out / "b" / name).read_bytes(), name


def test_trajectory_follows_the_ground_truth(run_dir):
    out, _ = run_dir
    src = _source()
    from scipy.spatial.transform import Rotation

    poses, stamps = src.trajectory()
    poses, stamps = poses[:FRAMES], stamps[:FRAMES]
    gt = Trajectory(stamps, poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]).as_quat())
    est = read_tum_trajectory(out / "a" / "trajectory.tum")
    r = evaluate_trajectories(gt, est)
    assert r.ate_rmse_m < 0.05 and r.rotation_rmse_deg < 2.0, r


def test_existing_folder_is_refused(run_dir, tmp_path):
    out, _ = run_dir
    with pytest.raises(RunError, match="--resume"):
        run_lockstep(_source(), out / "a", _config(), progress=False)
    with pytest.raises(RunError, match="does not exist"):
        run_lockstep(_source(), tmp_path / "new", _config(), resume=True, progress=False)


def test_planner_agent_plans_to_the_configured_goal(tmp_path):
    cfg = load_config(
        overrides=[
            "imaging.predicates.min_pixels=57",
            "imaging.predicates.max_pixels=2000",
            "imaging.extraction.min_patch_points=40",
            "planning.goal=[0.0, 0.0, 1.0]",
            "planning.rate_hz=10.0",
        ],
        env={},
    )
    s = run_lockstep(
        SyntheticSource(2, frames=6, width=320, height=240), tmp_path / "p", cfg, progress=False
    )
    c = s["agents"]["planner"]["counters"]
    assert c.get("plans", 0) >= 2  # 10 Hz over 0.2 s of frames
    assert c.get("queries", 0) >= c["plans"]  # each plan queried the store


def test_map_updates_correct_the_pose_when_enabled(tmp_path):
    base = [
        "imaging.predicates.min_pixels=57",
        "imaging.predicates.max_pixels=2000",
        "imaging.extraction.min_patch_points=40",
    ]
    cfg = load_config(overrides=[*base, "slam.update_map_features=true"], env={})
    s = run_lockstep(_source(), tmp_path / "u", cfg, progress=False)
    c = s["agents"]["slam"]["counters"]
    assert c.get("updates", 0) >= 1 and c.get("update_features", 0) >= c["updates"]
    traj = read_tum_trajectory(tmp_path / "u" / "trajectory.tum")
    assert len(traj) == FRAMES and np.all(np.isfinite(traj.positions_m))
