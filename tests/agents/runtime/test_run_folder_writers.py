"""The run folder's writers (cans.agents.runtime.run_folder) and the TUM pose line they use."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.agents.runtime.run_folder import (
    SUMMARY_KEYS,
    RunError,
    TrajectoryWriter,
    append_jsonl,
    prepare_run_dir,
    write_summary,
    write_timing_csv,
)
from cans.imaging.sources.tum import parse_tum_pose_line, tum_pose_line
from cans.slam.evaluation import read_tum_trajectory


def _pose(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 2, 3)
    return T


def test_trajectory_lines_read_back_as_the_poses(tmp_path):
    w = TrajectoryWriter(tmp_path, resume=False)
    poses = [_pose(k) for k in range(5)]
    for k, T in enumerate(poses):
        w.write(10.0 + k / 30, T)
    w.close()
    w.close()  # idempotent
    traj = read_tum_trajectory(tmp_path / "trajectory.tum")
    assert np.allclose(traj.stamps_s, 10.0 + np.arange(5) / 30, atol=1e-6)
    for k, T in enumerate(poses):
        assert np.allclose(traj.positions_m[k], T[:3, 3], atol=1e-6)
        R = Rotation.from_quat(traj.quat_xyzw[k]).as_matrix()
        assert np.allclose(R, T[:3, :3], atol=1e-5)
    with pytest.raises(ValueError, match="closed"):
        w.write(20.0, poses[0])


def test_resume_cuts_a_torn_last_line_and_returns_the_last_pose(tmp_path):
    w = TrajectoryWriter(tmp_path, resume=False)
    w.write(1.0, _pose(1))
    w.write(2.0, _pose(2))
    w.close()
    path = tmp_path / "trajectory.tum"
    with open(path, "a") as fh:
        fh.write("3.000000 0.1 0.2")  # a kill while writing
    r = TrajectoryWriter(tmp_path, resume=True)
    stamp, T = r.last_pose
    assert stamp == pytest.approx(2.0) and np.allclose(T, _pose(2), atol=1e-5)
    r.write(4.0, _pose(4))
    r.close()
    assert [ln.split()[0] for ln in path.read_text().splitlines()] == [
        "1.000000", "2.000000", "4.000000",
    ]  # fmt: skip


def test_tum_pose_line_round_trips_exactly_without_a_precision():
    t, q = np.array([0.1, -2.0 / 3.0, 1e-9]), Rotation.from_rotvec([0.3, -0.2, 0.1]).as_quat()
    line = tum_pose_line(1.0 / 3.0, t, q, digits=None)
    stamp, t2, q2 = parse_tum_pose_line(line)
    assert stamp == 1.0 / 3.0 and np.array_equal(t2, t) and np.array_equal(q2, q)
    assert tum_pose_line(1.5, t, q) == (
        "1.500000 0.100000 -0.666667 0.000000 " + " ".join(f"{v:.6f}" for v in q)
    )
    for bad in ("", "# timestamp tx", "1 2 3", "1 2 3 4 5 6 7 nan", "a b c d e f g h"):
        assert parse_tum_pose_line(bad) is None


def test_summary_needs_the_common_keys_and_timing_has_its_header(tmp_path):
    with pytest.raises(ValueError, match="missing keys"):
        write_summary(tmp_path, {"mode": "lockstep"})
    summary = {k: 0 for k in SUMMARY_KEYS} | {"extra": [1, 2]}
    write_summary(tmp_path, summary)
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    write_timing_csv(tmp_path, [(0, "imaging", 1.23456), (0, "total", 2.0)])
    assert (tmp_path / "timing.csv").read_text().splitlines() == [
        "frame,stage,ms", "0,imaging,1.235", "0,total,2.000",
    ]  # fmt: skip
    append_jsonl(tmp_path, "merges.jsonl", [{"stamp_s": 1.0, "removed": 4, "into": 2}])
    append_jsonl(tmp_path, "merges.jsonl", [])
    append_jsonl(tmp_path, "merges.jsonl", iter([{"stamp_s": 2.0, "removed": 5, "into": 2}]))
    with pytest.raises(ValueError, match="not a JSON-lines run output"):
        append_jsonl(tmp_path, "../escape.jsonl", [{"a": 1}])
    lines = (tmp_path / "merges.jsonl").read_text().splitlines()
    assert [json.loads(x)["removed"] for x in lines] == [4, 5]


def test_prepare_run_dir_refuses_what_it_should(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(RunError, match="not a folder"):
        prepare_run_dir(tmp_path / "f")
    d = tmp_path / "run"
    prepare_run_dir(d)
    (d / "trajectory.tum").write_text("1 0 0 0 0 0 0 1\n")
    with pytest.raises(RunError, match="--resume"):
        prepare_run_dir(d)
    with pytest.raises(RunError, match="exclude each other"):
        prepare_run_dir(d, resume=True, force=True)
    with pytest.raises(RunError, match="does not exist"):
        prepare_run_dir(d, resume=True)
    prepare_run_dir(d, force=True)
    assert not (d / "trajectory.tum").exists()
