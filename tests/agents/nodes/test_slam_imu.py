"""The slam agent's per-frame status and the visual-inertial filter in a lockstep run (issue 14,
items 1 and 5): a frame whose odometry fails is predicted and flagged, the counts reach
``summary.json``, and the run with ``slam.imu_fusion`` is deterministic."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from cans.agents.runtime.lockstep import run_lockstep
from cans.config import load_config
from cans.config.imaging import SyntheticConfig
from cans.imaging.frames import Source
from cans.imaging.sources.synthetic import SyntheticSource
from cans.slam.evaluation import read_tum_trajectory

W, H, N, BLANK = 160, 120, 12, 6


class _BlankOne(Source):
    """``SyntheticSource(1)`` at 160 × 120 with frame ``BLANK``'s colour image black (no
    corners: the odometry fails there). Without the per-frame colour gain: at 160 × 120 the
    KLT odometry drifts 7 mm per frame under it (3 mm without), which would swamp the
    prediction over the blank frame that this file checks (docs/odometry.md, "Motion bias")."""

    def __init__(self) -> None:
        self.base = SyntheticSource(
            1, SyntheticConfig(colour_gain_sigma=0.0), frames=N, width=W, height=H
        )
        self.intrinsics = self.base.intrinsics

    def __len__(self) -> int:
        return len(self.base)

    def __iter__(self):
        for f in self.base:
            yield dataclasses.replace(f, rgb=np.zeros_like(f.rgb)) if f.index == BLANK else f


def _config(*extra: str):
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=14",
            "imaging.predicates.max_pixels=500",
            "imaging.extraction.min_patch_points=10",
            *extra,
        ],
        env={},
    )


def _status(out):
    with open(out / "slam_status.csv", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("fusion", [False, True])
def test_a_failed_odometry_frame_is_predicted_and_flagged(tmp_path, fusion):
    out = tmp_path / "run"
    cfg = _config(f"slam.imu_fusion={str(fusion).lower()}")
    run_lockstep(_BlankOne(), out, cfg, progress=False, read_ahead=0)
    rows = _status(out)
    assert [int(r["frame"]) for r in rows] == list(range(N))
    assert rows[BLANK]["odometry"] == "failed"
    assert rows[BLANK]["motion"] == ("imu" if fusion else "gyro")
    assert all(r["odometry"] in ("keyframe", "descriptor") for r in rows[1:BLANK])
    summary = json.loads((out / "summary.json").read_text())
    slam = summary["slam"]
    assert slam["filter"] == ("inertial" if fusion else "odometry")
    assert slam["odometry_failures"] >= 1
    assert slam["covariance_resets"] == 0
    traj = read_tum_trajectory(out / "trajectory.tum")
    assert len(traj) == N and np.all(np.isfinite(traj.positions_m))
    # the blank frame's pose stays near the true path (IMU or gyro prediction)
    gt = SyntheticSource(1, frames=N, width=W, height=H).frame(BLANK).T_world_camera_gt
    g0 = SyntheticSource(1, frames=N, width=W, height=H).frame(0).T_world_camera_gt
    step_true = np.linalg.norm(gt[:3, 3] - g0[:3, 3])
    step_est = np.linalg.norm(traj.positions_m[BLANK] - traj.positions_m[0])
    # measured: 1.7 cm (odometry filter, gyro over the blank frame), 2.3 cm (inertial filter,
    # whose velocity and biases are still settling six frames in) of a 22 cm path
    assert abs(step_est - step_true) < 0.03


def test_inertial_lockstep_is_deterministic(tmp_path):
    cfg = _config("slam.imu_fusion=true")
    for name in ("a", "b"):
        run_lockstep(_BlankOne(), tmp_path / name, cfg, progress=False, read_ahead=0)
    a, b = tmp_path / "a", tmp_path / "b"
    assert (a / "trajectory.tum").read_bytes() == (b / "trajectory.tum").read_bytes()
    assert (a / "slam_status.csv").read_bytes() == (b / "slam_status.csv").read_bytes()
