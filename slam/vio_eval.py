"""Run the SLAM front end (odometry + filter, no map) over frames and measure it.

The same per-frame path as the SLAM agent's prediction, without the map: for every frame,
``mode="odometry"`` predicts :class:`~cans.slam.ukf.PoseUKF` with the odometry increment (the
gyro, then constant velocity, when the odometry fails); ``"imu"`` and ``"gyro"`` run
:class:`~cans.slam.imu.InertialUKF` (IMU prediction, odometry update through the chi-square
gate, clone) with and without the accelerometer. It exists to measure what the IMU adds (the
accelerometer's effect included) on the same frames and the same odometry. No estimate uses the
ground truth; it is only read for the evaluation.

From the shell::

    .venv/bin/python -m cans.slam.vio_eval synthetic:3 --mode imu --mode gyro --mode odometry
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from cans.config.errors import InputError
from cans.config.slam import SlamConfig
from cans.imaging.frames import RGBDFrame
from cans.slam.evaluation import EvalResult, Trajectory, evaluate_trajectories
from cans.slam.imu import InertialUKF, level_from_accelerometer
from cans.slam.odometry import VisualOdometry, frame_gap
from cans.slam.ukf import PoseUKF
from cans.slam.vo_eval import trajectory_from_poses

__all__ = ["FilterRun", "MODES", "run_filter"]

MODES = ("odometry", "imu", "gyro")


@dataclass(frozen=True)
class FilterRun:
    """The outcome of :func:`run_filter`.

    Attributes
    ----------
    mode : str
    estimate : Trajectory
        Filter pose of every frame (after its update), the run's world.
    ground_truth : Trajectory or None
    status : list of str
        Per frame: ``"odometry"`` (increment used), ``"gated"`` (increment rejected by the
        gate, IMU prediction kept), ``"predicted"`` (odometry failed: IMU or motion model).
    counters : dict
        Counts of the statuses, covariance repairs/resets, IMU rows set aside.
    step_ms : numpy.ndarray
        (n,) wall time of the filter and odometry per frame, ms.
    evaluation : EvalResult or None
    """

    mode: str
    estimate: Trajectory
    ground_truth: Trajectory | None
    status: list[str]
    counters: dict
    step_ms: np.ndarray
    evaluation: EvalResult | None
    extras: dict = field(default_factory=dict)

    def summary(self) -> dict:
        out = {"mode": self.mode, "frames": len(self.status), **self.counters}
        out["median_step_ms"] = float(np.median(self.step_ms)) if len(self.step_ms) else 0.0
        if self.evaluation is not None:
            out.update(
                ate_rmse_m=self.evaluation.ate_rmse_m,
                rotation_rmse_deg=self.evaluation.rotation_rmse_deg,
            )
        out.update(self.extras)
        return out


def run_filter(
    frames: Iterable[RGBDFrame],
    mode: str = "imu",
    config: SlamConfig | None = None,
    odometry: dict | None = None,
) -> FilterRun:
    """Run odometry + filter over ``frames`` (module docstring).

    Parameters
    ----------
    frames : iterable of RGBDFrame
    mode : {"odometry", "imu", "gyro"}
    config : SlamConfig, optional
    odometry : dict, optional
        Keyword arguments of :class:`~cans.slam.odometry.VisualOdometry` (the default
        ``motion_prior_m`` is the config's ``odometry_motion_prior_m``, as in the agent).
    """
    if mode not in MODES:
        raise InputError(f"mode: expected one of {MODES}, got {mode!r}")
    cfg = config or SlamConfig()
    kw = {"motion_prior_m": cfg.odometry_motion_prior_m, **(odometry or {})}
    vo = filt = None
    prev_index = None
    poses, stamps, gt_p, gt_s, status, ms = [], [], [], [], [], []
    for f in frames:
        t0 = time.perf_counter()
        if filt is None:
            vo = VisualOdometry(f.intrinsics, **kw)
            if mode == "odometry":
                filt = PoseUKF(cfg, np.eye(4), f.stamp_s)
            else:
                T0 = level_from_accelerometer(f.imu)
                filt = InertialUKF(cfg, T0, f.stamp_s, use_accelerometer=(mode == "imu"))
            vo.step(f.rgb, f.depth_m)
            st = "first"
        else:
            g = frame_gap(prev_index, f.index)
            if mode != "odometry":
                filt.predict_imu(f.stamp_s, f.imu)
            res = vo.step(f.rgb, f.depth_m, frames=g)
            good = res.ok and res.reference != "none"
            if mode == "odometry":
                if good:
                    filt.predict(f.stamp_s, T_prev_curr=res.T_prev_curr)
                    st = "odometry"
                else:
                    w = f.imu[:, 1:4][np.all(np.isfinite(f.imu[:, 1:4]), axis=1)]
                    filt.predict(f.stamp_s, gyro_rps=w.mean(axis=0) if len(w) else None)
                    st = "predicted"
            elif good:
                st = (
                    "odometry"
                    if filt.update_odometry(res.T_prev_curr, res.information)
                    else "gated"
                )
            else:
                st = "predicted"
            if mode != "odometry":
                filt.clone()
        prev_index = f.index
        ms.append((time.perf_counter() - t0) * 1e3)
        status.append(st)
        s = filt.state
        poses.append(s.T_world_camera)
        stamps.append(f.stamp_s)
        if f.T_world_camera_gt is not None:
            gt_p.append(f.T_world_camera_gt)
            gt_s.append(f.stamp_s)
    est = trajectory_from_poses(np.array(stamps), np.array(poses))
    gt = trajectory_from_poses(np.array(gt_s), np.array(gt_p)) if gt_p else None
    ev = evaluate_trajectories(gt, est, max_dt_s=1e-6) if gt is not None and len(gt) > 2 else None
    counters = dict(Counter(status))
    counters["covariance_repairs"] = filt.guard.repairs if filt else 0
    counters["covariance_resets"] = filt.guard.resets if filt else 0
    extras = {}
    if isinstance(filt, InertialUKF):
        counters["imu_rows_set_aside"] = filt.imu_counts.as_dict()
        extras["gyro_bias_rps"] = filt.gyro_bias_rps.tolist()
        extras["accel_bias_mps2"] = filt.accel_bias_mps2.tolist()
    return FilterRun(mode, est, gt, status, counters, np.array(ms), ev, extras)


def _main(argv: list[str] | None = None) -> int:
    from cans.imaging.sources import open_source

    ap = argparse.ArgumentParser(prog="python -m cans.slam.vio_eval", description=__doc__)
    ap.add_argument("source")
    ap.add_argument("--mode", action="append", choices=MODES)
    ap.add_argument("--frames", type=int)
    ap.add_argument("--set", action="append", default=[], help="SlamConfig field=JSON value")
    a = ap.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    cfg = SlamConfig(**{k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)})
    frames = list(open_source(a.source, frames=a.frames))
    for m in a.mode or ["imu"]:
        print(json.dumps(run_filter(frames, m, cfg).summary()))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
