"""Run the visual odometry over a sequence of frames and measure it against ground truth.

A small harness shared by the tests, the documentation's measurements and benchmarks: it feeds
frames to a :class:`~cans.slam.odometry.VisualOdometry`, records the estimated camera poses
(in the odometry's own world, the first frame) and the wall time of every ``step``, and, when
the frames carry ground truth, evaluates the estimate with
:func:`~cans.slam.evaluation.evaluate_trajectories` (ATE after Umeyama SE(3) alignment, rotation
RMSE, RPE; Sturm et al., IROS 2012).

For a timing baseline measured in the same run (the machine may be shared, so absolute times
drift), :func:`orb_baseline_ms` times OpenCV's ORB detection and description alone on the same
images.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cans.config.errors import InputError
from cans.imaging.frames import RGBDFrame
from cans.slam.evaluation import EvalResult, Trajectory, evaluate_trajectories
from cans.slam.odometry import OdometryResult, VisualOdometry, frame_gap

__all__ = ["OdometryRun", "orb_baseline_ms", "run_odometry", "trajectory_from_poses"]


def trajectory_from_poses(stamps_s: np.ndarray, poses: np.ndarray) -> Trajectory:
    """A :class:`Trajectory` from (n,) times and (n, 4, 4) ``T_world_camera`` poses."""
    stamps = np.asarray(stamps_s, dtype=np.float64)
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) != len(stamps):
        raise InputError(
            f"poses: expected ({len(stamps)}, 4, 4) matching stamps_s, got shape {P.shape}"
        )
    if len(P) == 0:
        return Trajectory(stamps, np.zeros((0, 3)), np.zeros((0, 4)))
    quat = Rotation.from_matrix(P[:, :3, :3]).as_quat()
    return Trajectory(stamps, P[:, :3, 3].copy(), quat)


@dataclass(frozen=True)
class OdometryRun:
    """The outcome of :func:`run_odometry`.

    Attributes
    ----------
    estimate : Trajectory
        Estimated ``T_world_camera`` of every frame, odometry world (= first frame's camera).
    ground_truth : Trajectory or None
        The frames' ground-truth poses (frames without one are left out), None if none has one.
    step_ms : numpy.ndarray
        float64 (n,) wall time of each ``VisualOdometry.step``, milliseconds.
    results : list of OdometryResult
        The per-frame results.
    evaluation : EvalResult or None
        ATE / rotation RMSE / RPE (one frame apart) against the ground truth, if there is one.
    """

    estimate: Trajectory
    ground_truth: Trajectory | None
    step_ms: np.ndarray
    results: list[OdometryResult]
    evaluation: EvalResult | None

    @property
    def ok_fraction(self) -> float:
        """Fraction of frames whose step reported ``ok``."""
        return float(np.mean([r.ok for r in self.results])) if self.results else 0.0

    def summary(self) -> dict[str, float | int]:
        """Plain numbers for printing or JSON: frames, timing and, if available, the errors."""
        out: dict[str, float | int] = {
            "frames": len(self.results),
            "ok_fraction": self.ok_fraction,
            "median_step_ms": float(np.median(self.step_ms)) if len(self.step_ms) else 0.0,
            "p90_step_ms": float(np.percentile(self.step_ms, 90)) if len(self.step_ms) else 0.0,
        }
        if self.evaluation is not None:
            e = self.evaluation
            out.update(
                ate_rmse_m=e.ate_rmse_m,
                rotation_rmse_deg=e.rotation_rmse_deg,
                rpe_trans_rmse_m=e.rpe_trans_rmse_m,
                rpe_rot_rmse_deg=e.rpe_rot_rmse_deg,
            )
        return out


def run_odometry(
    frames: Iterable[RGBDFrame],
    odometry: VisualOdometry | Callable[[RGBDFrame], VisualOdometry] | None = None,
    *,
    max_frames: int | None = None,
) -> OdometryRun:
    """Track a sequence of frames with visual odometry; time each step; evaluate if possible.

    Parameters
    ----------
    frames : iterable of RGBDFrame
        For example an opened source (``open_source("tum:PATH")``) or a list of frames.
    odometry : VisualOdometry or callable, optional
        The odometry to drive, or a factory called with the first frame (default:
        ``VisualOdometry(first_frame.intrinsics)``).
    max_frames : int, optional
        Stop after this many frames.

    Notes
    -----
    Each step is told the frame periods since the previous frame, from the frames' ``index``
    (as the SLAM agent does): a list such as ``frames[::3]`` is tracked as a camera seen every
    third frame.

    Returns
    -------
    OdometryRun
        Estimated trajectory, ground truth, per-step times and the evaluation.

    Raises
    ------
    InputError
        If ``frames`` yields something other than RGBDFrame, or no frame at all.
    """
    if max_frames is not None and (isinstance(max_frames, bool) or int(max_frames) < 1):
        raise InputError(f"max_frames: expected a positive integer, got {max_frames!r}")
    vo = odometry if isinstance(odometry, VisualOdometry) else None
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    gt_stamps: list[float] = []
    gt_poses: list[np.ndarray] = []
    times: list[float] = []
    results: list[OdometryResult] = []
    prev_index: int | None = None
    for frame in frames:
        if not isinstance(frame, RGBDFrame):
            raise InputError(f"frames: expected RGBDFrame items, got {type(frame).__name__}")
        if vo is None:
            vo = odometry(frame) if callable(odometry) else VisualOdometry(frame.intrinsics)
        gap = frame_gap(prev_index, frame.index)
        prev_index = frame.index
        t0 = time.perf_counter()
        res = vo.step(frame.rgb, frame.depth_m, frames=gap)
        times.append((time.perf_counter() - t0) * 1e3)
        results.append(res)
        stamps.append(frame.stamp_s)
        poses.append(vo.T_world_curr.copy())
        if frame.T_world_camera_gt is not None:
            gt_stamps.append(frame.stamp_s)
            gt_poses.append(frame.T_world_camera_gt)
        if max_frames is not None and len(results) >= max_frames:
            break
    if not results:
        raise InputError("frames: the sequence yielded no frame")
    est = trajectory_from_poses(np.array(stamps), np.array(poses))
    gt = trajectory_from_poses(np.array(gt_stamps), np.array(gt_poses)) if gt_poses else None
    evaluation = None
    if gt is not None and len(gt) >= 3:
        evaluation = evaluate_trajectories(gt, est, max_dt_s=1e-6)
    return OdometryRun(est, gt, np.array(times), results, evaluation)


def orb_baseline_ms(frames: Iterable[RGBDFrame], n_features: int = 1000) -> np.ndarray:
    """Wall time (ms) of OpenCV ORB detection and description alone on each frame's grey image.

    A peer measured in the same run as :func:`run_odometry`, so that step times can be reported
    as ratios on a shared, noisy machine.
    """
    import cv2

    orb = cv2.ORB_create(nfeatures=int(n_features))
    out = []
    for frame in frames:
        t0 = time.perf_counter()
        grey = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        orb.detectAndCompute(grey, None)
        out.append((time.perf_counter() - t0) * 1e3)
    return np.array(out)


def _main(argv: list[str] | None = None) -> int:
    """``python -m cans.slam.vo_eval SRC [--frames N] [--set name=value ...]``: print JSON."""
    import argparse
    import json

    import cv2

    from cans.imaging.sources import open_source

    p = argparse.ArgumentParser(prog="python -m cans.slam.vo_eval", description=_main.__doc__)
    p.add_argument("source", help="SRC string, e.g. tum:../shared/data/tum_fr1_rpy or synthetic:0")
    p.add_argument("--frames", type=int, default=None, help="at most this many frames")
    p.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="VisualOdometry option"
    )
    p.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    args = p.parse_args(argv)
    cv2.setNumThreads(args.threads)
    options = {}
    for item in args.set:
        name, _, value = item.partition("=")
        options[name] = json.loads(value)
    with open_source(args.source, frames=args.frames) as src:
        frames = list(src)
    run = run_odometry(frames, VisualOdometry(frames[0].intrinsics, **options))
    orb = orb_baseline_ms(frames[: min(len(frames), 30)])
    out = run.summary()
    out["orb_median_ms"] = float(np.median(orb))
    out["step_over_orb"] = out["median_step_ms"] / out["orb_median_ms"]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
