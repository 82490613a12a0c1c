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

__all__ = [
    "OdometryRun",
    "ate_split",
    "motion_ratios",
    "orb_baseline_ms",
    "poses_from_trajectory",
    "run_odometry",
    "trajectory_from_poses",
]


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


def poses_from_trajectory(traj: Trajectory) -> np.ndarray:
    """(n, 4, 4) ``T_world_camera`` of a :class:`Trajectory` (the inverse of
    :func:`trajectory_from_poses`)."""
    if not isinstance(traj, Trajectory):
        raise InputError(f"traj: expected a Trajectory, got {type(traj).__name__}")
    T = np.tile(np.eye(4), (len(traj), 1, 1))
    if len(traj):
        T[:, :3, :3] = Rotation.from_quat(traj.quat_xyzw).as_matrix()
        T[:, :3, 3] = traj.positions_m
    return T


def _check_pose_stack(P: object, name: str) -> np.ndarray:
    A = np.asarray(P, dtype=np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4):
        raise InputError(f"{name}: expected (n, 4, 4) poses, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise InputError(f"{name}: poses must be finite (NaN or inf found)")
    return A


def motion_ratios(est_poses: np.ndarray, gt_poses: np.ndarray) -> tuple[float, float]:
    """Summed per-frame motion of an estimate over that of the truth.

    Parameters
    ----------
    est_poses, gt_poses : numpy.ndarray
        (n, 4, 4) ``T_world_camera`` of the same n frames, n ≥ 2 (each in its own world: only
        the increments between consecutive frames are compared, no alignment).

    Returns
    -------
    (float, float)
        ``Σ|Δt_est| / Σ|Δt_true|`` (translation of each increment, metres) and
        ``Σ|Δθ_est| / Σ|Δθ_true|`` (its rotation angle): 1 for an unbiased estimate, below 1
        when the estimate under-estimates every frame's motion (issue 14's odometry target:
        within 0.5 % of 1). NaN where the truth does not move.
    """
    E = _check_pose_stack(est_poses, "est_poses")
    G = _check_pose_stack(gt_poses, "gt_poses")
    if len(E) != len(G) or len(E) < 2:
        raise InputError(
            f"est_poses, gt_poses: expected the same number (>= 2) of poses, got {len(E)} and {len(G)}"
        )

    def steps(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R0, R1 = P[:-1, :3, :3], P[1:, :3, :3]
        dt = np.einsum("nji,nj->ni", R0, P[1:, :3, 3] - P[:-1, :3, 3])
        cos = (np.einsum("nji,nji->n", R0, R1) - 1.0) / 2.0
        return np.linalg.norm(dt, axis=1), np.arccos(np.clip(cos, -1.0, 1.0))

    et, er = steps(E)
    gt, gr = steps(G)
    st, sr = gt.sum(), gr.sum()
    return (
        float(et.sum() / st) if st > 0 else float("nan"),
        float(er.sum() / sr) if sr > 0 else float("nan"),
    )


def ate_split(est_poses: np.ndarray, gt_poses: np.ndarray, first: int) -> tuple[float, float]:
    """ATE RMSE (metres) of the first ``first`` frames and of the rest, after one Umeyama SE(3)
    alignment of the whole run (so a drift that grows after the first lap shows as a larger
    second figure; NaN for an empty part).

    Parameters
    ----------
    est_poses, gt_poses : numpy.ndarray
        (n, 4, 4) ``T_world_camera`` of the same n ≥ 3 frames (only positions are used).
    first : int
        Frames in the first part, ≥ 1 (e.g. one lap of the synthetic loop, 300).
    """
    from cans.slam.evaluation import umeyama_alignment

    E = _check_pose_stack(est_poses, "est_poses")
    G = _check_pose_stack(gt_poses, "gt_poses")
    if len(E) != len(G) or len(E) < 3:
        raise InputError(
            f"est_poses, gt_poses: expected the same number (>= 3) of poses, got {len(E)} and {len(G)}"
        )
    if isinstance(first, bool) or not isinstance(first, int | np.integer) or first < 1:
        raise InputError(f"first: expected a positive integer, got {first!r}")
    R, t, _ = umeyama_alignment(E[:, :3, 3], G[:, :3, 3])
    err = np.linalg.norm(E[:, :3, 3] @ R.T + t - G[:, :3, 3], axis=1)
    a, b = err[:first], err[first:]
    return (
        float(np.sqrt(np.mean(a**2))) if len(a) else float("nan"),
        float(np.sqrt(np.mean(b**2))) if len(b) else float("nan"),
    )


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
