"""Close the loops of a finished run offline and measure the corrected trajectory.

Drives :class:`~cans.slam.loop.LoopCloser` over a run folder: the online poses
(``trajectory.tum``) and every frame's ellipsoids in the camera frame (``features.jsonl``,
``cans run --dump-features``); with ``--verify`` each closure is checked on the two keyframes'
images from the source (:meth:`~cans.slam.odometry.VisualOdometry.match_frames`, covariance
``verify_scale`` × the inverse Gauss–Newton information). The ground truth is read only for the
evaluation: ATE / rotation RMSE online and corrected, the ATE of the first ``--lap`` frames and
of the rest (one alignment over the whole run), and closures whose corrected relative pose is
more than 10 cm from the true one ("false"). ``--write`` saves ``trajectory_loop.tum``.

From the shell::

    cans run --source synthetic:0 --out R --dump-features --set imaging.sources.synthetic.frames=900
    .venv/bin/python -m cans.slam.loop_eval R --source synthetic:0 --frames 900 --verify
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cans.slam.evaluation import evaluate_trajectories, read_tum_trajectory, write_tum_trajectory
from cans.slam.loop import LoopCloser
from cans.slam.posegraph import edge_covariance_from_information
from cans.slam.vo_eval import ate_split, poses_from_trajectory, trajectory_from_poses

__all__ = ["close_loops", "false_closures"]


def close_loops(run_dir, frame_at=None, *, verify_scale: float = 30.0):
    """Run a :class:`LoopCloser` over a run folder; return it and the (n, 4, 4) online and
    corrected poses. ``frame_at(k)`` gives frame ``k`` of the source (an ``RGBDFrame``) for the
    image check; None: no check."""
    run = Path(run_dir)
    online = poses_from_trajectory(read_tum_trajectory(run / "trajectory.tum"))
    lines = (run / "features.jsonl").read_text().splitlines()
    verify = None
    if frame_at is not None:
        from cans.slam.odometry import VisualOdometry

        cache: dict = {}

        def frame(k):
            if k not in cache:
                cache[k] = frame_at(k)
            return cache[k]

        vo = None

        def verify(a, b, guess):
            nonlocal vo
            fa, fb = frame(a), frame(b)
            vo = vo or VisualOdometry(fa.intrinsics)
            r = vo.match_frames(fa.rgb, fa.depth_m, fb.rgb, fb.depth_m)
            if r is None:
                return None
            return r[0], verify_scale * edge_covariance_from_information(r[2])

    lc = LoopCloser(verify=verify)
    for k in range(min(len(lines), len(online))):
        fr = [f for f in json.loads(lines[k])["features"] if f["kind"] == "ellipsoid"]
        c = np.array([f["centroid"] for f in fr]).reshape(-1, 3)
        a = np.array([f["axes"] for f in fr]).reshape(-1, 3)
        col = np.array([[f["metrics"][m] for m in ("L", "u", "v")] for f in fr]).reshape(-1, 3)
        lc.add_frame(k, online[k], c, a, col)
    corrected = np.array([lc.corrected_pose(k, T) for k, T in enumerate(online)])
    return lc, online, corrected


def false_closures(
    lc: LoopCloser, corrected: np.ndarray, truth: np.ndarray, *, tolerance_m: float = 0.1
) -> int:
    """Closures of ``lc`` whose corrected relative pose (anchor to key keyframe) is more than
    ``tolerance_m`` from the true one; ``corrected`` and ``truth`` are (n, 4, 4) poses of the
    run's frames (:func:`close_loops`, the source's ground truth)."""
    n = 0
    for cl in lc.closures:
        e = np.linalg.inv(np.linalg.inv(truth[cl.anchor]) @ truth[cl.key]) @ (
            np.linalg.inv(corrected[cl.anchor]) @ corrected[cl.key]
        )
        n += bool(np.linalg.norm(e[:3, 3]) > tolerance_m)
    return n


def _main(argv: list[str] | None = None) -> int:
    from cans.config import load_config
    from cans.imaging.sources import open_source

    ap = argparse.ArgumentParser(prog="python -m cans.slam.loop_eval", description=__doc__)
    ap.add_argument("run")
    ap.add_argument("--source", required=True, help="the run's source (images, ground truth)")
    ap.add_argument("--frames", type=int, help="frames of a synthetic source")
    ap.add_argument("--verify", action="store_true")
    ap.add_argument("--lap", type=int, default=300, help="frames of the first lap")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args(argv)
    over = [f"imaging.sources.synthetic.frames={a.frames}"] if a.frames else []
    src = open_source(a.source, load_config(overrides=over, env={}))
    frame_at = src.frame if hasattr(src, "frame") else None
    if a.verify and frame_at is None:
        frames = list(src)
        frame_at = frames.__getitem__
    t0 = time.perf_counter()
    lc, online, corrected = close_loops(a.run, frame_at if a.verify else None)
    wall = time.perf_counter() - t0
    traj = read_tum_trajectory(Path(a.run) / "trajectory.tum")
    if hasattr(src, "trajectory"):
        gp, gs = src.trajectory()
    else:
        fr = list(open_source(a.source, load_config(overrides=over, env={})))
        gp = np.array([f.T_world_camera_gt for f in fr])
        gs = np.array([f.stamp_s for f in fr])
    gp, gs = gp[: len(traj)], gs[: len(traj)]
    gt = trajectory_from_poses(gs, gp)
    out = {"frames": len(traj), "keyframes": len(lc.keyframes), "queries": lc.queries,
           "closures": len(lc.closures), "refused_by_image_check": lc.unverified,
           "wall_s": round(wall, 2)}  # fmt: skip
    for name, P in (("online", online), ("corrected", corrected)):
        est = trajectory_from_poses(traj.stamps_s, P)
        r = evaluate_trajectories(gt, est, max_dt_s=1e-3)
        first, rest = ate_split(P, gp, a.lap)
        out[name] = {
            "ate_rmse_m": r.ate_rmse_m,
            "rotation_rmse_deg": r.rotation_rmse_deg,
            "ate_first_lap_m": first,
            "ate_after_first_lap_m": None if np.isnan(rest) else rest,
        }
    out["false_closures"] = false_closures(lc, corrected, gp)
    if a.write:
        write_tum_trajectory(
            Path(a.run) / "trajectory_loop.tum",
            trajectory_from_poses(traj.stamps_s, corrected),
        )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
