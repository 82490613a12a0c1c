"""The lockstep run on bad input (issue 5, "Bad input"): frames without depth, time gaps,
non-monotonic and repeated timestamps, an IMU that stops, featureless colour, NaN/inf depth and a
source that fails midway. Never a crash, never a NaN in the outputs, and the summary counts what
was skipped.

Every case wraps a small seeded synthetic sequence (160 x 120, six frames) whose ground truth
checks that the estimate stays on the true path where it should.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.agents.runtime.lockstep import run_lockstep
from cans.config import DataError, load_config
from cans.imaging.frames import Source
from cans.imaging.sources.synthetic import SyntheticSource
from cans.kvdb.store import Store
from cans.slam.evaluation import Trajectory, evaluate_trajectories, read_tum_trajectory
from cans.slam.frontend import initial_pose

W, H, N = 160, 120, 6


def _config(*extra: str):
    # 160 x 120 frames: the pixel-count predicates scaled by the area ratio (1/16) of 640 x 480
    return load_config(
        overrides=[
            "imaging.predicates.min_pixels=14",
            "imaging.predicates.max_pixels=500",
            "imaging.extraction.min_patch_points=10",
            *extra,
        ],
        env={},
    )


class AlteredSource(Source):
    """The frames of ``SyntheticSource(seed, 160 x 120)``, each passed through ``alter``, which
    returns a frame, a list of frames (yielded in order) or None (dropped), or raises."""

    def __init__(self, alter, frames: int = N, seed: int = 1) -> None:
        self.base = SyntheticSource(seed, frames=frames, width=W, height=H)
        self.intrinsics = self.base.intrinsics
        self._alter = alter

    def __len__(self) -> int:
        return len(self.base)

    def __iter__(self):
        for f in self.base:
            out = self._alter(f)
            yield from ([] if out is None else out if isinstance(out, list) else [out])

    def truth(self, shift=lambda k: 0.0) -> Trajectory:
        """Ground truth of the base frames, frame k stamped ``k / rate + shift(k)``."""
        poses, stamps = self.base.trajectory()
        stamps = stamps + np.array([shift(k) for k in range(len(stamps))])
        return Trajectory(stamps, poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]).as_quat())


def _reject_constant(name: str):
    raise AssertionError(f"non-finite number {name} in a JSON output")


def _finite_json(text: str):
    return json.loads(text, parse_constant=_reject_constant)


def _check_run(out: Path, lines: int) -> tuple[Trajectory, dict, dict]:
    """The outputs of a run over ``lines`` frames are complete and hold finite numbers only."""
    text = (out / "trajectory.tum").read_text()
    assert len(text.splitlines()) == lines
    assert "nan" not in text.lower() and "inf" not in text.lower()
    # finite numbers, increasing times, unit quaternions (read_tum_trajectory checks them)
    traj = read_tum_trajectory(out / "trajectory.tum") if lines else None
    map_doc = _finite_json((out / "map.json").read_text())
    for f in map_doc["features"]:
        assert all(math.isfinite(v) for v in f["centroid"] + f["axes"] + f["quat_xyzw"])
    summary = _finite_json((out / "summary.json").read_text())
    assert summary["frames"] == lines
    assert summary["features"]["map_total"] == len(map_doc["features"])
    timing = (out / "timing.csv").read_text().splitlines()
    assert sum(",total," in t for t in timing) == lines
    feats = out / "features.jsonl"
    if feats.is_file():
        rows = [_finite_json(t) for t in feats.read_text().splitlines()]
        assert len(rows) == lines
        np.testing.assert_allclose([r["stamp"] for r in rows], traj.stamps_s, atol=2e-6)
    return traj, map_doc, summary


def _run(src: Source, out: Path, *extra: str, **kw) -> dict:
    return run_lockstep(src, out, _config(*extra), progress=False, **kw)


def _slam_counters(summary: dict) -> dict:
    return summary["agents"]["slam"]["counters"]


def _predictions(summary: dict) -> int:
    return sum(v for k, v in _slam_counters(summary).items() if k.startswith("predict_"))


def test_frames_without_valid_depth_predict_only(tmp_path):
    depthless = (2, 3, 4)

    def alter(f):
        return (
            dataclasses.replace(f, depth_m=np.zeros_like(f.depth_m)) if f.index in depthless else f
        )

    src = AlteredSource(alter)
    s = _run(src, tmp_path / "run", dump_features=True)
    traj, _, _ = _check_run(tmp_path / "run", N)
    assert _predictions(s) == N
    rows = [json.loads(t) for t in (tmp_path / "run" / "features.jsonl").read_text().splitlines()]
    assert [len(rows[k]["features"]) == 0 for k in range(N)] == [k in depthless for k in range(N)]
    r = evaluate_trajectories(src.truth(), traj)
    assert r.ate_rmse_m < 0.05 and r.rotation_rmse_deg < 2.0, r


def test_no_valid_depth_at_all_keeps_an_empty_map_and_a_finite_state(tmp_path):
    src = AlteredSource(lambda f: dataclasses.replace(f, depth_m=np.zeros_like(f.depth_m)))
    s = _run(src, tmp_path / "run")
    traj, map_doc, summary = _check_run(tmp_path / "run", N)
    assert map_doc["features"] == [] and summary["features"]["map_total"] == 0
    c = _slam_counters(s)
    assert c["odometry_failures"] == N and c.get("updates", 0) == 0
    # no depth, no odometry: the gyro alone carries the attitude along the true one
    assert c["predict_gyro"] == N
    r = evaluate_trajectories(src.truth(), traj)
    assert r.rotation_rmse_deg < 1.0, r


@pytest.mark.parametrize("motion", ["auto", "constant_velocity"])
def test_a_two_second_gap_in_time(tmp_path, motion):
    def shift(k):
        return 2.0 if k >= 3 else 0.0

    def alter(f):
        imu = f.imu.copy()
        imu[:, 0] += shift(f.index)
        return dataclasses.replace(f, stamp_s=f.stamp_s + shift(f.index), imu=imu)

    src = AlteredSource(alter)
    _run(src, tmp_path / "run", f"slam.motion={motion}")
    traj, _, _ = _check_run(tmp_path / "run", N)
    truth = src.truth(shift)
    np.testing.assert_allclose(traj.stamps_s, truth.stamps_s, atol=1e-6)
    if motion == "auto":  # odometry does not care about the gap
        r = evaluate_trajectories(truth, traj)
        assert r.ate_rmse_m < 0.05 and r.rotation_rmse_deg < 2.0, r


def test_non_monotonic_and_repeated_timestamps_are_skipped_and_counted(tmp_path):
    def alter(f):
        if f.index == 2:
            return [f, f]  # the same frame twice: a repeated timestamp
        if f.index == 4:
            return dataclasses.replace(f, stamp_s=0.05)  # before frame 3 (0.1 s)
        return f

    src = AlteredSource(alter)
    s = _run(src, tmp_path / "run", dump_features=True)
    traj, _, summary = _check_run(tmp_path / "run", N - 1)
    kept = [0, 1, 2, 3, 5]
    np.testing.assert_allclose(traj.stamps_s, src.base.stamps_s[kept], atol=1e-6)
    assert summary["skipped_frames"] == {
        "non_monotonic": 2,
        "intrinsics_changed": 0,
        "unreadable": 0,
    }
    sensor = s["agents"]["sensor"]["counters"]
    assert sensor["non_monotonic"] == 2
    # the repeated frame's IMU samples are not published twice; those of the frame stamped
    # back in time are newer than any published, so they are kept
    assert sensor["imu_samples_dropped"] == len(src.base.imu_for_frame(2))


def test_an_imu_stream_that_stops_midway(tmp_path):
    def alter(f):
        return f if f.index < 3 else dataclasses.replace(f, imu=np.zeros((0, 7)))

    src = AlteredSource(alter)
    s = _run(src, tmp_path / "run", "slam.motion=imu")
    traj, _, _ = _check_run(tmp_path / "run", N)
    c = _slam_counters(s)
    assert c["predict_gyro"] == 3 and c["predict_constant_velocity"] == 3
    # the last measured rate carries the attitude on (constant velocity alone: 2.6 deg here;
    # the position of an IMU-only run is constant velocity plus updates: 6 cm either way)
    r = evaluate_trajectories(src.truth(), traj)
    assert r.ate_rmse_m < 0.10 and r.rotation_rmse_deg < 2.2, r


def test_imu_samples_with_bad_or_backward_times_are_dropped(tmp_path):
    def alter(f):
        imu = f.imu.copy()
        if f.index == 2:
            imu[:, 0] = np.nan
        elif f.index == 4:
            imu = f_imu_1.copy()  # samples from the past
        return dataclasses.replace(f, imu=imu)

    src = AlteredSource(alter)
    f_imu_1 = src.base.imu_for_frame(1)
    s = _run(src, tmp_path / "run", "slam.motion=imu")
    _check_run(tmp_path / "run", N)
    dropped = len(src.base.imu_for_frame(2)) + len(f_imu_1)
    assert s["agents"]["sensor"]["counters"]["imu_samples_dropped"] == dropped
    c = _slam_counters(s)
    assert c["predict_gyro"] == N - 2 and c["predict_constant_velocity"] == 2


def test_frames_whose_intrinsics_change_are_skipped_and_counted(tmp_path):
    larger = SyntheticSource(1, frames=N, width=2 * W, height=2 * H)

    def alter(f):
        return larger.frame(f.index) if f.index in (2, 4) else f

    src = AlteredSource(alter)
    s = _run(src, tmp_path / "run", dump_features=True)
    traj, _, summary = _check_run(tmp_path / "run", N - 2)
    np.testing.assert_allclose(traj.stamps_s, src.base.stamps_s[[0, 1, 3, 5]], atol=1e-6)
    assert summary["skipped_frames"]["intrinsics_changed"] == 2
    assert s["agents"]["sensor"]["counters"]["frames"] == N - 2


@pytest.mark.parametrize("flat_depth", [False, True])
def test_frames_of_constant_colour(tmp_path, flat_depth):
    def alter(f):
        depth = np.full_like(f.depth_m, 2.0) if flat_depth else f.depth_m
        return dataclasses.replace(f, rgb=np.full_like(f.rgb, 128), depth_m=depth)

    src = AlteredSource(alter)
    s = _run(src, tmp_path / "run", dump_features=True)
    _check_run(tmp_path / "run", N)
    # no texture, no odometry: every frame falls back to the gyro
    c = _slam_counters(s)
    assert c["odometry_failures"] == N and c["predict_gyro"] == N


def _poisoned(depth: np.ndarray) -> np.ndarray:
    # bands and blocks, as a driver marks dropouts (salt-and-pepper holes would starve the
    # odometry of depth for a reason other than the one tested here)
    raw = depth.copy()
    raw[:12] = np.nan
    raw[:, -10:] = np.inf
    raw[60:80, 20:50] = -np.inf
    raw[90:100, 100:130] = -1.0
    raw[100:, :20] = np.nan
    return raw


def test_nan_and_inf_depth_from_a_raw_source_are_sanitised(tmp_path):
    # the source hands its raw depth to RGBDFrame, whose validation must clean it
    base = SyntheticSource(1, frames=1, width=W, height=H).frame(0)
    raw = _poisoned(base.depth_m)
    frame = dataclasses.replace(base, depth_m=raw)
    bad = ~np.isfinite(raw) | (raw <= 0)
    assert bad.sum() > raw.size // 6
    assert np.all(np.isfinite(frame.depth_m)) and frame.depth_m.dtype == np.float32
    np.testing.assert_array_equal(frame.depth_m[bad], 0.0)
    np.testing.assert_array_equal(frame.depth_m[~bad], raw[~bad])
    assert np.isnan(raw).any()  # the caller's array is untouched

    src = AlteredSource(lambda f: dataclasses.replace(f, depth_m=_poisoned(f.depth_m)))
    _run(src, tmp_path / "run", dump_features=True)
    traj, map_doc, _ = _check_run(tmp_path / "run", N)
    assert map_doc["features"]
    r = evaluate_trajectories(src.truth(), traj)
    assert r.ate_rmse_m < 0.05 and r.rotation_rmse_deg < 2.0, r


def test_a_source_that_fails_midway_leaves_consistent_outputs(tmp_path):
    def alter(f):
        if f.index == 3:
            raise DataError("frame 3: rgb/0003.png is truncated")
        return f

    out = tmp_path / "run"
    keep_all = ("slam.merge_reach=0", "slam.prune_after_s=0")  # nothing leaves the map
    with pytest.raises(DataError, match="frame 3: rgb/0003.png is truncated"):
        _run(AlteredSource(alter), out, *keep_all)
    _, map_doc, summary = _check_run(out, 3)
    assert summary["error"] == "DataError: frame 3: rgb/0003.png is truncated"
    # map.json is the committed store, and the store is closed (no WAL left behind)
    assert not (out / "map.sqlite-wal").exists()
    cfg = _config()
    store = Store.open(out / "map.sqlite", cfg.kvdb.metrics, cfg.kvdb)
    try:
        ids = sorted(int(i) for i in store.rows().ids)
    finally:
        store.close()
    assert ids and ids == sorted(f["id"] for f in map_doc["features"])
    # and the folder can be resumed: the committed map is kept, new ids come after it
    # the same 3 frames again, then new views
    _run(AlteredSource(lambda f: f), out, *keep_all, resume=True)
    after = _finite_json((out / "map.json").read_text())["features"]
    assert set(ids) <= {f["id"] for f in after}
    n_obs = {f["id"]: f["n_obs"] for f in map_doc["features"]}
    assert sum(f["n_obs"] for f in after if f["id"] in n_obs) > sum(n_obs.values())
    new = [f["id"] for f in after if f["id"] not in ids]
    assert new and min(new) > max(ids)


def test_an_empty_source(tmp_path):
    _run(AlteredSource(lambda f: None), tmp_path / "run")
    _, map_doc, summary = _check_run(tmp_path / "run", 0)
    assert map_doc["features"] == [] and summary["fps"] == 0.0


def test_a_gyro_only_imu_with_the_gravity_initial_attitude(tmp_path):
    # accelerometer columns NaN (a gyro-only IMU): the run keeps the camera-derived attitude
    def alter(f):
        imu = f.imu.copy()
        imu[:, 4:7] = np.nan
        return dataclasses.replace(f, imu=imu)

    src = AlteredSource(alter, frames=2)
    _run(src, tmp_path / "run", "slam.initial_attitude=gravity")
    traj, _, _ = _check_run(tmp_path / "run", 2)
    default = initial_pose("camera", None)
    np.testing.assert_allclose(traj.rotations()[0].as_matrix(), default[:3, :3], atol=1e-5)


def test_initial_pose_from_gravity_skips_non_finite_rows():
    rng = np.random.default_rng(3)
    up_cam = np.array([0.1, -0.95, 0.2])
    up_cam /= np.linalg.norm(up_cam)
    imu = np.zeros((8, 7))
    imu[:, 4:7] = 9.81 * up_cam + rng.normal(0, 0.01, (8, 3))
    imu[2, 5] = np.nan
    imu[5, 4:7] = np.inf
    T = initial_pose("gravity", imu)
    # the measured up direction becomes the world's z
    np.testing.assert_allclose(T[:3, :3] @ up_cam, [0, 0, 1], atol=5e-3)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    # a level camera (up = -y in the optical frame) gives the camera convention itself
    level = np.tile([0.0, 0, 0, 0, 0, -9.81, 0], (3, 1))
    np.testing.assert_allclose(initial_pose("gravity", level), initial_pose("camera", None))
    # nothing usable: the camera convention
    imu[:, 4:7] = np.nan
    np.testing.assert_array_equal(initial_pose("gravity", imu), initial_pose("camera", None))
