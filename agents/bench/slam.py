"""SLAM evaluation suite: the odometry alone, the whole system and Open3D's RGB-D odometry.

Issue 14 item 6. For every case (synthetic seeds of one lap and of three laps, the real
recordings in ``../shared/data``), on the same frames in the same run:

1. **odometry** — :class:`cans.slam.odometry.VisualOdometry` alone over every frame
   (:func:`cans.slam.vo_eval.run_odometry`): ATE and rotation RMSE (Umeyama SE(3)), the motion
   ratios (summed |Δt| and |Δθ| of the per-frame increments over the truth's,
   :func:`cans.slam.vo_eval.motion_ratios`), the ATE of lap 1 and of laps 2–3 under one
   alignment (:func:`cans.slam.vo_eval.ate_split`), and frames per second of the odometry's
   ``step`` calls;
2. **open3d** — Open3D's dense RGB-D odometry (``compute_rgbd_odometry``, hybrid photometric +
   geometric term, Open3D's default options and depth range 0–4 m) chained over every
   ``--o3d-step``-th frame (2, as in the issue), with the same figures and its frames per
   second (pairs solved per second; Open3D uses its own threads). It is an optional dependency
   (``pip install 'cans[bench]'`` or ``pip install open3d``); without it the rest still runs;
3. **system** — the whole system in lockstep (:func:`cans.agents.runtime.lockstep.run_lockstep`,
   the configuration given with ``--set``): ATE and rotation RMSE of ``trajectory.tum``, lap 1
   against laps 2–3, ellipsoids per mapped object (synthetic: :func:`cans.slam.evaluation.map_evaluation`
   after aligning the trajectory to the truth), loop closures found and false (more than 10 cm
   off the true relative pose); where the run's loop closer is off
   (``slam.loop_closure = false``, the default) they come from the offline loop closer
   (:func:`cans.slam.loop_eval.close_loops`, with the image check on synthetic frames), and the
   corrected trajectory's ATE is reported beside the online one; frames per second of the run.

Ratios printed: odometry frames per second over Open3D's (target ≥ 10), odometry ATE over
Open3D's (target ≤ 2), the motion ratios (target within 0.5 % of 1), lap 2–3 ATE over lap 1.
``--quick`` runs a small subset (seed 0, one lap of 150 frames; the first 60 frames of
tum_fr1_rpy) in a few minutes on two cores.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

USES_CONFIG = True

#: Targets of issue 14 checked here.
TARGETS = {
    "odometry_motion_ratio_within": 0.005,
    "odometry_ate_over_open3d_max": 2.0,
    "odometry_fps_over_open3d_min": 10.0,
    "three_lap_ate_m_max": 0.01,
    "three_lap_rotation_deg_max": 0.5,
    "laps_2_3_over_lap_1_max": 1.2,
    "ellipsoids_per_mapped_object_max": 1.2,
    "tum_fr1_rpy_ate_m_max": 0.015,
    "tum_fr1_rpy_rotation_deg_max": 1.2,
}

#: Real recordings of ../shared/data the suite runs (folder names).
REAL = ("tum_fr1_rpy", "tum_fr1_desk", "tum_fr3_cabinet_keyframes")

OPEN3D_MISSING = (
    "open3d is not installed: the Open3D column is skipped (install it with "
    "`pip install 'cans[bench]'` or `pip install open3d`)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", default="0,1,2", help="synthetic seeds (comma-separated)")
    p.add_argument("--laps", default="1,3", help="synthetic loop lengths in laps (comma-separated)")
    p.add_argument(
        "--lap-frames", type=int, help="frames of one synthetic lap (default: loop period x rate)"
    )
    p.add_argument(
        "--real", default=",".join(REAL), help="recordings under --data to run ('' for none)"
    )
    p.add_argument("--data", default="../shared/data", help="folder of the TUM recordings")
    p.add_argument("--real-frames", type=int, help="at most this many frames of each recording")
    p.add_argument("--o3d-step", type=int, default=2, help="Open3D odometry on every k-th frame")
    p.add_argument("--no-open3d", action="store_true", help="skip Open3D's odometry")
    p.add_argument("--no-system", action="store_true", help="skip the whole-system runs")
    p.add_argument("--quick", action="store_true", help="seed 0, 150 frames; 60 of tum_fr1_rpy")
    p.add_argument("--out", metavar="DIR", help="keep the run folders here (default: temporary)")


# -- cases and frames ---------------------------------------------------------------------------


def _cases(args: argparse.Namespace, lap_frames: int) -> list[dict[str, Any]]:
    """The (name, source, frames, lap) of every case."""
    from cans.config.errors import InputError

    if args.quick:
        return [
            {"name": "synthetic:0 x150", "src": "synthetic:0", "seed": 0, "frames": 150,
             "lap": lap_frames},
            {"name": "tum_fr1_rpy x60", "src": f"tum:{Path(args.data) / 'tum_fr1_rpy'}",
             "frames": 60, "lap": None},
        ]  # fmt: skip
    try:
        seeds = [int(x) for x in str(args.seeds).split(",") if x.strip()]
        laps = [int(x) for x in str(args.laps).split(",") if x.strip()]
    except ValueError as exc:
        raise InputError(f"--seeds/--laps: expected comma-separated integers ({exc})") from None
    if any(s < 0 for s in seeds) or any(n < 1 for n in laps):
        raise InputError(f"--seeds >= 0 and --laps >= 1 expected, got {seeds} and {laps}")
    out = []
    for n in laps:
        for s in seeds:
            out.append({"name": f"synthetic:{s} {n} lap{'s' if n > 1 else ''}",
                        "src": f"synthetic:{s}", "seed": s, "frames": n * lap_frames,
                        "lap": lap_frames})  # fmt: skip
    for name in [x.strip() for x in str(args.real).split(",") if x.strip()]:
        out.append({"name": name, "src": f"tum:{Path(args.data) / name}",
                    "frames": args.real_frames, "lap": None})  # fmt: skip
    return out


def _open(case: dict, cfg: Any) -> Any:
    from cans.imaging.sources import open_source
    from cans.imaging.sources.synthetic import SyntheticSource

    if "seed" in case:
        return SyntheticSource(case["seed"], cfg, frames=case["frames"])
    return open_source(case["src"], cfg, frames=case["frames"])


# -- the peers --------------------------------------------------------------------------------


def _open3d() -> Any:
    try:
        import open3d as o3d
    except ImportError:
        return None
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


class Open3DOdometry:
    """Open3D's dense RGB-D odometry chained frame to frame (module docstring, item 2).

    ``step(frame)`` returns ``T_world_camera`` of the frame in the first frame's camera world;
    a failed pair keeps the previous pose (counted in ``failures``)."""

    def __init__(self, o3d: Any, intrinsics: Any) -> None:
        self.o3d = o3d
        self.pin = o3d.camera.PinholeCameraIntrinsic(
            intrinsics.width, intrinsics.height, intrinsics.fx, intrinsics.fy,
            intrinsics.cx, intrinsics.cy,
        )  # fmt: skip
        self.jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
        self.option = o3d.pipelines.odometry.OdometryOption()
        self.prev = None
        self.T = np.eye(4)
        self.failures = 0
        self.step_s: list[float] = []

    def step(self, frame: Any) -> np.ndarray:
        o3d = self.o3d
        t0 = time.perf_counter()
        img = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frame.rgb)),
            o3d.geometry.Image(np.ascontiguousarray(frame.depth_m, dtype=np.float32)),
            depth_scale=1.0, depth_trunc=float(self.option.depth_max),
            convert_rgb_to_intensity=True,
        )  # fmt: skip
        if self.prev is not None:
            ok, T_curr_prev, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                self.prev, img, self.pin, np.eye(4), self.jac, self.option
            )
            if ok and np.all(np.isfinite(T_curr_prev)):
                self.T = self.T @ np.linalg.inv(T_curr_prev)
            else:
                self.failures += 1
        self.prev = img
        self.step_s.append(time.perf_counter() - t0)
        return self.T.copy()


def _trajectory_figures(P: np.ndarray, G: np.ndarray, lap: int | None) -> dict[str, Any]:
    from cans.slam.evaluation import evaluate_trajectories
    from cans.slam.vo_eval import ate_split, motion_ratios, trajectory_from_poses

    st = np.arange(len(P), dtype=np.float64)
    ev = evaluate_trajectories(
        trajectory_from_poses(st, G), trajectory_from_poses(st, P), max_dt_s=1e-6
    )
    rt, rr = motion_ratios(P, G)
    out: dict[str, Any] = {
        "ate_m": round(ev.ate_rmse_m, 5),
        "rotation_deg": round(ev.rotation_rmse_deg, 4),
        "motion_ratio_t": round(rt, 5),
        "motion_ratio_rot": round(rr, 5),
    }
    if lap is not None and len(P) > lap:
        a, b = ate_split(P, G, lap)
        out.update(ate_lap1_m=round(a, 5), ate_laps_after_m=round(b, 5),
                   laps_after_over_lap1=round(b / a, 3) if a > 0 else None)  # fmt: skip
    return out


def _odometry_and_open3d(case: dict, cfg: Any, o3d: Any, o3d_step: int) -> dict[str, Any]:
    """One pass over the case's frames: the odometry on every frame, Open3D on every k-th."""
    import cv2

    from cans.slam.odometry import VisualOdometry, frame_gap

    cv2.setNumThreads(1)
    src = _open(case, cfg)
    vo = None
    peer = None
    P, G, Po, Go = [], [], [], []
    step_s: list[float] = []
    prev = None
    n_ok = 0
    try:
        for k, f in enumerate(src):
            if f.T_world_camera_gt is None:
                continue
            if vo is None:
                vo = VisualOdometry(f.intrinsics, motion_prior_m=cfg.slam.odometry_motion_prior_m)
                peer = Open3DOdometry(o3d, f.intrinsics) if o3d is not None else None
            t0 = time.perf_counter()
            r = vo.step(f.rgb, f.depth_m, frames=frame_gap(prev, f.index))
            step_s.append(time.perf_counter() - t0)
            prev = f.index
            n_ok += bool(r.ok)
            P.append(vo.T_world_curr.copy())
            G.append(f.T_world_camera_gt)
            if peer is not None and k % o3d_step == 0:
                Po.append(peer.step(f))
                Go.append(f.T_world_camera_gt)
    finally:
        src.close()
    if len(P) < 3:
        return {"error": f"{len(P)} frames with ground truth (3 needed)"}
    P, G = np.array(P), np.array(G)
    odo = _trajectory_figures(P, G, case["lap"])
    odo.update(frames=len(P), ok_fraction=round(n_ok / len(P), 4),
               fps=round(len(step_s) / sum(step_s), 2))  # fmt: skip
    out = {"odometry": odo}
    if peer is not None and len(Po) >= 3:
        lap = case["lap"] // o3d_step if case["lap"] else None
        o = _trajectory_figures(np.array(Po), np.array(Go), lap)
        o.update(frames=len(Po), failures=peer.failures,
                 fps=round(len(peer.step_s) / sum(peer.step_s), 3))  # fmt: skip
        out["open3d"] = o
        out["odometry_fps_over_open3d"] = round(odo["fps"] / o["fps"], 2)
        out["odometry_ate_over_open3d"] = (
            round(odo["ate_m"] / o["ate_m"], 3) if o["ate_m"] > 0 else None
        )
    return out


def _system(case: dict, cfg: Any, run_dir: Path) -> dict[str, Any]:
    """The whole system in lockstep over the case (module docstring, item 3)."""
    from cans.agents.runtime.lockstep import run_lockstep
    from cans.slam.evaluation import (
        associate,
        map_evaluation,
        read_tum_trajectory,
        umeyama_alignment,
    )
    from cans.slam.loop_eval import close_loops, false_closures
    from cans.slam.vo_eval import poses_from_trajectory

    src = _open(case, cfg)
    try:
        summary = run_lockstep(src, run_dir, cfg, force=True, progress=False, dump_features=True)
    finally:
        src.close()
    est = read_tum_trajectory(run_dir / "trajectory.tum")
    src = _open(case, cfg)  # again, for the truth and the loop closer's image check
    try:
        if hasattr(src, "trajectory"):
            gp, gs = src.trajectory()
            frame_at = src.frame
        else:
            pairs = [
                (f.stamp_s, f.T_world_camera_gt) for f in src if f.T_world_camera_gt is not None
            ]
            gs = np.array([p[0] for p in pairs])
            gp = np.array([p[1] for p in pairs]).reshape(-1, 4, 4)
            frame_at = None
        # the run's poses against the truth at the same frame times
        pairs = associate(est.stamps_s, gs, 1e-3)
        P_all = poses_from_trajectory(est)
        if len(pairs) < 3:
            return {"frames": summary["frames"], "fps": summary["fps"],
                    "error": f"{len(pairs)} poses with ground truth (3 needed)"}  # fmt: skip
        P, G = P_all[pairs[:, 0]], gp[pairs[:, 1]]
        keep = pairs[:, 0]
        out = _trajectory_figures(P, G, case["lap"])
        out.update(frames=summary["frames"], fps=summary["fps"])
        if "seed" in case:
            R, t, _ = umeyama_alignment(P[:, :3, 3], G[:, :3, 3])
            mev = map_evaluation(
                json.loads((run_dir / "map.json").read_text()), list(src.scene.objects), R, t
            )
            out.update(objects=len(src.scene.objects), objects_mapped=mev["objects_mapped"],
                       ellipsoids_per_mapped_object=mev["features_per_object"])  # fmt: skip
        if cfg.slam.loop_closure:
            out["loop_closer"] = "in the run (summary.json; trajectory.tum holds corrected poses)"
        elif len(keep) == len(P_all):
            lc, _, corrected = close_loops(run_dir, frame_at)
            out.update(
                loop_closer="offline (slam.loop_closure is off in the run)"
                + ("" if frame_at else ", no image check"),
                loop_closures=len(lc.closures),
                false_closures=false_closures(lc, corrected, G),
                corrected=_trajectory_figures(corrected, G, case["lap"]),
            )  # fmt: skip
    finally:
        src.close()
    return out


# -- main ---------------------------------------------------------------------------------------


def main(args: argparse.Namespace) -> int:
    from cans.agents.cli import config_from_args
    from cans.config.errors import CansError, InputError

    if args.o3d_step < 1:
        raise InputError(f"--o3d-step: expected a positive integer, got {args.o3d_step}")
    cfg = config_from_args(args)
    syn = cfg.imaging.sources.synthetic
    lap_frames = args.lap_frames or int(round(syn.loop_period_s * syn.rate_hz))
    if lap_frames < 3:
        raise InputError(f"--lap-frames: expected an integer >= 3, got {lap_frames}")
    cases = _cases(args, lap_frames)
    o3d = None if args.no_open3d else _open3d()
    notes = []
    if o3d is None and not args.no_open3d:
        notes.append(OPEN3D_MISSING)
        if not args.json:
            print(OPEN3D_MISSING, flush=True)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="cans-bench-slam-"))
    results = []
    for i, case in enumerate(cases):
        res: dict[str, Any] = {"case": case["name"], "source": case["src"]}
        t0 = time.perf_counter()
        try:  # a recording that is absent or unreadable is reported, the others still run
            res.update(_odometry_and_open3d(case, cfg, o3d, args.o3d_step))
            if not args.no_system and "error" not in res:
                res["system"] = _system(case, cfg, root / f"case{i}")
        except CansError as exc:
            res["error"] = str(exc)
        res["wall_s"] = round(time.perf_counter() - t0, 1)
        results.append(res)
        if not args.json:
            print(_line(res), flush=True)
    out = {"cases": results, "summary": _summary(results), "targets": TARGETS, "notes": notes,
           "folder": str(root)}  # fmt: skip
    (root / "bench_slam.json").write_text(json.dumps(out, indent=1) + "\n")
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(out["summary"], indent=1))
        print(f"bench_slam.json in {root}")
    return 0


def _line(r: dict) -> str:
    if "error" in r:
        return f"{r['case']}: {r['error']}"
    o = r["odometry"]
    s = (f"{r['case']}: odometry ATE {100 * o['ate_m']:.2f} cm {o['rotation_deg']:.2f} deg, "
         f"motion {o['motion_ratio_t']:.4f}/{o['motion_ratio_rot']:.4f}, {o['fps']:.0f} fps")  # fmt: skip
    if "open3d" in r:
        p = r["open3d"]
        s += (f" | open3d {100 * p['ate_m']:.2f} cm {p['rotation_deg']:.2f} deg, "
              f"{p['fps']:.2f} fps (odometry/open3d: ATE x{r['odometry_ate_over_open3d']}, "
              f"fps x{r['odometry_fps_over_open3d']})")  # fmt: skip
    if "system" in r:
        y = r["system"]
        s += f" | system {100 * y['ate_m']:.2f} cm {y['rotation_deg']:.2f} deg, {y['fps']:.1f} fps"
        if "ellipsoids_per_mapped_object" in y:
            s += f", {y['ellipsoids_per_mapped_object']} ellipsoids/object"
        if "loop_closures" in y:
            s += f", closures {y['loop_closures']} (false {y.get('false_closures')})"
    return s


def _summary(results: list[dict]) -> dict[str, Any]:
    """Median and worst over the synthetic cases of each length, and the checks."""
    out: dict[str, Any] = {}
    syn = [r for r in results if r["source"].startswith("synthetic") and "odometry" in r]
    if syn:
        dev_t = [abs(r["odometry"]["motion_ratio_t"] - 1) for r in syn]
        dev_r = [abs(r["odometry"]["motion_ratio_rot"] - 1) for r in syn]
        out["odometry_motion_ratio_t"] = {
            "median": round(float(np.median([r["odometry"]["motion_ratio_t"] for r in syn])), 5),
            "worst_deviation": round(max(dev_t), 5),
        }
        out["odometry_motion_ratio_rot"] = {
            "median": round(float(np.median([r["odometry"]["motion_ratio_rot"] for r in syn])), 5),
            "worst_deviation": round(max(dev_r), 5),
        }
        out["odometry_motion_unbiased"] = bool(
            max(dev_t + dev_r) <= TARGETS["odometry_motion_ratio_within"]
        )
        both = [r for r in syn if "open3d" in r]
        if both:
            a = [r["odometry_ate_over_open3d"] for r in both if r["odometry_ate_over_open3d"]]
            f = [r["odometry_fps_over_open3d"] for r in both]
            out["odometry_ate_over_open3d"] = {"median": float(np.median(a)), "worst": max(a)}
            out["odometry_fps_over_open3d"] = {"median": float(np.median(f)), "worst": min(f)}
            out["odometry_ate_within_2x_open3d"] = bool(
                max(a) <= TARGETS["odometry_ate_over_open3d_max"]
            )
            out["odometry_fps_10x_open3d"] = bool(min(f) >= TARGETS["odometry_fps_over_open3d_min"])
    for r in results:
        y = r.get("system")
        if y and "laps_after_over_lap1" in y:
            out.setdefault("system_laps_after_over_lap1", {})[r["case"]] = y["laps_after_over_lap1"]
        if y and "ellipsoids_per_mapped_object" in y:
            out.setdefault("system_ellipsoids_per_mapped_object", {})[r["case"]] = y[
                "ellipsoids_per_mapped_object"
            ]
        if y and "false_closures" in y:
            out["false_closures"] = out.get("false_closures", 0) + y["false_closures"]
    return out
