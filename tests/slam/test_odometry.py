"""Visual odometry against ground truth (synthetic and TUM fr1_rpy), determinism, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cans.config import InputError
from cans.imaging.frames import Intrinsics
from cans.imaging.sources import open_source
from cans.imaging.sources.synthetic import SyntheticSource
from cans.slam.evaluation import evaluate_trajectories
from cans.slam.odometry import VisualOdometry
from cans.slam.vo_eval import run_odometry, trajectory_from_poses


@pytest.fixture(scope="module")
def synthetic_frames():
    """25 frames of the synthetic loop (seed 0) at 320 × 240, ground truth attached."""
    return list(SyntheticSource(0, width=320, height=240, frames=25))


@pytest.fixture(scope="module")
def rpy_frames(shared_data):
    path = shared_data / "tum_fr1_rpy"
    if not path.is_dir():
        pytest.skip(f"{path} is absent")
    with open_source(f"tum:{path}", frames=20) as src:
        return list(src)


def _static_ate(run) -> float:
    """ATE of a camera that never moves: the yardstick of how much there is to track."""
    gt = run.ground_truth
    still = trajectory_from_poses(gt.stamps_s, np.repeat(np.eye(4)[None], len(gt), axis=0))
    return evaluate_trajectories(gt, still, max_dt_s=1e-6).ate_rmse_m


def test_synthetic_sequence_matches_ground_truth(synthetic_frames):
    run = run_odometry(synthetic_frames)
    assert run.ok_fraction == 1.0
    assert all(r.reference == "keyframe" for r in run.results)
    e = run.evaluation
    # measured: ATE 0.69 cm, rotation 0.19 deg, RPE 1.4 mm and 0.037 deg per frame
    assert e.ate_rmse_m < 0.015
    assert e.rotation_rmse_deg < 0.5
    assert e.rpe_trans_rmse_m < 0.006
    assert e.rpe_rot_rmse_deg < 0.15
    # the camera moves about 0.8 m over these frames (a still camera scores 23 cm)
    assert e.ate_rmse_m < 0.1 * _static_ate(run)


def test_motion_increments_compose_to_the_pose(synthetic_frames):
    vo = VisualOdometry(synthetic_frames[0].intrinsics)
    T = np.eye(4)
    for f in synthetic_frames[:8]:
        res = vo.step(f.rgb, f.depth_m)
        assert res.ok
        T = T @ res.T_prev_curr
        np.testing.assert_allclose(T, vo.T_world_curr, atol=1e-9)
    # the increment agrees with the true relative motion of the last two frames
    a, b = synthetic_frames[6].T_world_camera_gt, synthetic_frames[7].T_world_camera_gt
    true_rel = np.linalg.inv(a) @ b
    assert np.linalg.norm(res.T_prev_curr[:3, 3] - true_rel[:3, 3]) < 0.005


def test_tum_rpy_first_frames(rpy_frames):
    run = run_odometry(rpy_frames)
    assert run.ok_fraction == 1.0
    e = run.evaluation
    # measured: ATE 0.62 cm, rotation 0.59 deg; a camera that never moves scores 1.6 cm
    assert e.ate_rmse_m < 0.015
    assert e.rotation_rmse_deg < 1.2
    assert e.ate_rmse_m < 0.6 * _static_ate(run)


def test_same_input_same_output(synthetic_frames):
    frames = synthetic_frames[:6]
    a = run_odometry(frames)
    b = run_odometry(frames)
    np.testing.assert_array_equal(a.estimate.positions_m, b.estimate.positions_m)
    np.testing.assert_array_equal(a.estimate.quat_xyzw, b.estimate.quat_xyzw)
    # a fresh odometry after reset() repeats the run
    vo = VisualOdometry(frames[0].intrinsics)
    for f in frames:
        vo.step(f.rgb, f.depth_m)
    first = vo.T_world_curr.copy()
    vo.reset()
    for f in frames:
        vo.step(f.rgb, f.depth_m)
    np.testing.assert_array_equal(first, vo.T_world_curr)


def test_step_clean_is_step_for_clean_images(synthetic_frames):
    frames = synthetic_frames[:6]
    a = VisualOdometry(frames[0].intrinsics)
    b = VisualOdometry(frames[0].intrinsics)
    for f in frames:
        ra = a.step(f.rgb, f.depth_m)
        rb = b.step_clean(np.ascontiguousarray(f.rgb), np.ascontiguousarray(f.depth_m))
        np.testing.assert_array_equal(ra.T_prev_curr, rb.T_prev_curr)
        assert (ra.ok, ra.inliers) == (rb.ok, rb.inliers)
    np.testing.assert_array_equal(a.T_world_curr, b.T_world_curr)
    f = frames[0]
    for rgb, depth in (
        (f.rgb, f.depth_m.astype(np.float64)),
        (f.rgb[:, :, :1], f.depth_m),
        (f.rgb.astype(np.float32), f.depth_m),
        (f.rgb, np.asfortranarray(f.depth_m)),
    ):
        with pytest.raises(InputError, match="step_clean"):
            b.step_clean(rgb, depth)


def _assert_failed(res):
    assert not res.ok
    assert res.reference == "none"
    np.testing.assert_array_equal(res.T_prev_curr, np.eye(4))
    assert np.all(np.isfinite(res.T_ref_curr))


def test_bad_frames_fail_softly_and_tracking_recovers(synthetic_frames):
    f0, f1, f2, f3 = synthetic_frames[:4]
    vo = VisualOdometry(f0.intrinsics)
    # no valid depth at start: nothing to track yet
    _assert_failed(vo.step(f0.rgb, np.zeros_like(f0.depth_m)))
    # NaN depth is invalid depth
    _assert_failed(vo.step(f0.rgb, np.full_like(f0.depth_m, np.nan)))
    assert vo.step(f0.rgb, f0.depth_m).ok
    assert vo.step(f1.rgb, f1.depth_m).ok
    pose = vo.T_world_curr.copy()
    # a blank image, then a constant grey one
    _assert_failed(vo.step(np.zeros_like(f2.rgb), f2.depth_m))
    np.testing.assert_array_equal(vo.T_world_curr, pose)
    _assert_failed(vo.step(np.full_like(f2.rgb, 128), f2.depth_m))
    # recovery: the map is rebuilt from the next good frame, then tracking resumes
    vo.step(f2.rgb, f2.depth_m)
    res = vo.step(f3.rgb, f3.depth_m)
    assert res.ok and res.reference == "keyframe"
    true_rel = np.linalg.inv(f2.T_world_camera_gt) @ f3.T_world_camera_gt
    assert np.linalg.norm(res.T_prev_curr[:3, 3] - true_rel[:3, 3]) < 0.005
    assert np.all(np.isfinite(vo.T_world_curr))


def test_huge_motion_is_a_failure_not_a_pose():
    src = SyntheticSource(0, width=320, height=240, frames=300)
    a, b, c = src.frame(0), src.frame(150), src.frame(151)  # opposite sides of the loop
    vo = VisualOdometry(a.intrinsics)
    assert vo.step(a.rgb, a.depth_m).ok
    _assert_failed(vo.step(b.rgb, b.depth_m))
    res = vo.step(c.rgb, c.depth_m)
    assert res.ok
    true_rel = np.linalg.inv(b.T_world_camera_gt) @ c.T_world_camera_gt
    assert np.linalg.norm(res.T_prev_curr[:3, 3] - true_rel[:3, 3]) < 0.005


def test_input_validation(synthetic_frames):
    f = synthetic_frames[0]
    with pytest.raises(InputError, match="intrinsics"):
        VisualOdometry("not intrinsics")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="n_features"):
        VisualOdometry(f.intrinsics, n_features=3)
    with pytest.raises(InputError, match="motion_prior_damping"):
        VisualOdometry(f.intrinsics, motion_prior_damping=2.0)
    with pytest.raises(InputError, match="motion_prior_m"):
        VisualOdometry(f.intrinsics, motion_prior_m=-1.0)
    with pytest.raises(InputError, match="ransac_reprojection_px"):
        VisualOdometry(f.intrinsics, ransac_reprojection_px=float("nan"))
    vo = VisualOdometry(f.intrinsics)
    with pytest.raises(InputError, match="rgb"):
        vo.step(f.rgb[:-1], f.depth_m)
    with pytest.raises(InputError, match="depth_m"):
        vo.step(f.rgb, (f.depth_m * 5000).astype(np.uint16))
    other = Intrinsics(fx=100, fy=100, cx=10, cy=10, width=20, height=20, depth_scale=5000)
    with pytest.raises(InputError):
        VisualOdometry(other).step(f.rgb, f.depth_m)
    with pytest.raises(InputError, match="no frame"):
        run_odometry([])
    with pytest.raises(InputError, match="RGBDFrame"):
        run_odometry([1, 2])


def test_vo_eval_command_prints_the_summary(capsys):
    import json

    from cans.slam.vo_eval import _main

    assert _main(["synthetic:0", "--frames", "3", "--set", "n_features=300"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 3 and out["ok_fraction"] == 1.0
    assert out["ate_rmse_m"] < 0.01
    assert out["step_over_orb"] > 0


def test_depth_lookup_equals_the_array_formula():
    from cans.slam._odometry_kernels import depth_at

    rng = np.random.default_rng(4)
    h, w = 60, 80
    depth = (2.0 + rng.normal(0, 0.01, (h, w))).astype(np.float32)  # a noisy wall
    depth[rng.random((h, w)) < 0.1] = 0.0
    depth[rng.random((h, w)) < 0.05] = np.nan
    depth[:, 40:] += 1.0  # a depth edge down the middle
    uv = np.vstack([rng.uniform(-5, [w + 5, h + 5], (400, 2)), [[0, 0], [w - 1, h - 1]]])
    for check_edges in (False, True):
        got = depth_at(depth, uv, 4.5, check_edges, 0.05)
        # the straightforward array form: nearest pixel, 5 x 5 neighbourhood clamped
        col, row = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        want = np.full(len(uv), np.nan)
        for i, (c, r) in enumerate(zip(col, row, strict=True)):
            if not (0 <= c < w and 0 <= r < h):
                continue
            z = float(depth[r, c])
            if not (np.isfinite(z) and 0 < z <= 4.5):
                continue
            if check_edges:
                rr = np.clip(np.arange(r - 2, r + 3), 0, h - 1)
                cc = np.clip(np.arange(c - 2, c + 3), 0, w - 1)
                p = depth[np.ix_(rr, cc)].astype(float).ravel()
                p = p[np.isfinite(p) & (p > 0)]
                if len(p) < 20 or p.max() - p.min() > 0.05 * z:
                    continue
            want[i] = z
        np.testing.assert_array_equal(got, want)
        assert np.isfinite(got).sum() > (20 if check_edges else 200)


def test_frame_gaps_scale_the_prediction_and_the_prior():
    # frames given at a third of the camera's rate (every third frame of the loop, as a busy
    # realtime consumer gets them): told the gap, the odometry keeps to the ground truth;
    # untold, its constant-velocity prior expects a one-period motion and drifts
    import dataclasses

    frames = list(SyntheticSource(0, width=320, height=240, frames=61))[::3]
    told = run_odometry(frames)  # the indices 0, 3, 6, ... tell the gaps
    untold = run_odometry([dataclasses.replace(f, index=i) for i, f in enumerate(frames)])
    assert told.ok_fraction == 1.0
    # measured: 3.9 cm told (every frame of the same stretch: 3.2 cm; a still camera: 60 cm),
    # 11.9 cm untold
    assert told.evaluation.ate_rmse_m < 0.05
    assert untold.evaluation.ate_rmse_m > 2.5 * told.evaluation.ate_rmse_m
    # one period is the default: frames=1 changes nothing, bit for bit
    a, b = VisualOdometry(frames[0].intrinsics), VisualOdometry(frames[0].intrinsics)
    for f in frames[:4]:
        ra, rb = a.step(f.rgb, f.depth_m), b.step(f.rgb, f.depth_m, frames=1)
        assert np.array_equal(ra.T_prev_curr, rb.T_prev_curr)
    for bad in (0, -1, 1.5, True, "2", 10**6):
        with pytest.raises(InputError, match="frames"):
            a.step(frames[5].rgb, frames[5].depth_m, frames=bad)


def test_frame_gap_between_recording_indices():
    from cans.slam.odometry import MAX_FRAME_GAP, frame_gap

    assert frame_gap(None, 7) == 1  # the first frame
    assert frame_gap(3, 4) == 1 and frame_gap(3, 6) == 3
    assert frame_gap(6, 6) == 1 and frame_gap(6, 2) == 1  # not after the previous one
    assert frame_gap(0, 10**9) == MAX_FRAME_GAP


def test_descriptor_fallback_bridges_a_jump_klt_cannot_follow():
    # pairs of frames 6 apart on the loop (≈ 0.22 m and 8° of motion): with a one-level 7-px
    # Lucas–Kanade window the tracks are lost, and ORB matching against the previous frame
    # must recover the motion (checked against the ground truth); without the fallback the
    # step fails
    src = SyntheticSource(1, width=320, height=240, frames=300)
    # (the 2 px inlier gate of the test's first version: with the 3 px default, the crippled
    # tracker keeps pair 0 with a wrong pose, 27 cm off, and only one pair reaches the fallback)
    weak = {"klt_window_px": 7, "klt_levels": 0, "ransac_reprojection_px": 2.0}
    recovered = 0
    for k in (0, 30, 60, 90):
        a, b = src.frame(k), src.frame(k + 6)
        true_rel = np.linalg.inv(a.T_world_camera_gt) @ b.T_world_camera_gt
        on = VisualOdometry(a.intrinsics, **weak)
        off = VisualOdometry(a.intrinsics, descriptor_fallback=False, **weak)
        for vo in (on, off):
            assert vo.step(a.rgb, a.depth_m).ok
        r_on, r_off = on.step(b.rgb, b.depth_m), off.step(b.rgb, b.depth_m)
        if r_on.reference == "descriptor":
            recovered += 1
            assert not (r_off.ok and r_off.reference != "none")
            err_t = np.linalg.norm(r_on.T_prev_curr[:3, 3] - true_rel[:3, 3])
            dR = r_on.T_prev_curr[:3, :3].T @ true_rel[:3, :3]
            err_r = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            assert err_t < 0.01 and err_r < 0.5, (k, err_t, err_r)
            # tracking continues from the recovered pose
            assert np.allclose(on.T_world_curr, r_on.T_prev_curr)
    assert recovered >= 2  # measured: 2 of the 4 pairs go through the fallback
