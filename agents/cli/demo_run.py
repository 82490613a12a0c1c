"""``cans demo``: the whole system on the embedded synthetic scene, evaluated, with figures.

It runs the lockstep runtime over ``synthetic:SEED`` (300 frames: one loop around the table;
``--laps N``: N loops with the loop closer on),
writes the ground truth beside the run, evaluates the trajectory (ATE, rotation RMSE, RPE) and
the map (features per true object, centroid error of the mapped objects), and saves:

- ``demo_topview.png``: the aligned trajectory against the truth from above, with the map's
  ellipsoids (like thesis Fig. V.1 / V.9);
- ``demo_states.png``: position and attitude time histories, estimate against truth
  (Figs. V.2–V.3), and the error over time (Fig. V.4);
- ``demo_timing.png``: time per step and the median per stage (Figs. V.5–V.7).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cans.agents.runtime.lockstep import run_lockstep
from cans.agents.runtime.run_folder import loop_segments
from cans.config import CansConfig
from cans.slam.evaluation import (
    Trajectory,
    associate,
    evaluate_trajectories,
    map_evaluation,
    read_tum_trajectory,
    umeyama_alignment,
    write_tum_trajectory,
)

__all__ = ["run_demo"]


def _plots(out: Path, gt: Trajectory, est: Trajectory, R, t, map_doc, objects) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    pairs = associate(est.stamps_s, gt.stamps_s, 0.02)
    e_p = est.positions_m[pairs[:, 0]] @ R.T + t
    g_p = gt.positions_m[pairs[:, 1]]
    ts = est.stamps_s[pairs[:, 0]] - est.stamps_s[pairs[0, 0]]
    # top view
    fig, ax = plt.subplots(figsize=(7, 7))
    for f in map_doc["features"]:
        if f["kind"] != "ellipsoid":
            continue
        cxy = (np.array(f["centroid"]) @ R.T + t)[:2]
        Rf = R @ Rotation.from_quat(f["quat_xyzw"]).as_matrix()
        ang = np.degrees(np.arctan2(Rf[1, 0], Rf[0, 0]))
        ax.add_patch(
            Ellipse(
                cxy, 2 * f["axes"][0], 2 * f["axes"][1], angle=ang, alpha=0.35, color="tab:orange"
            )
        )
    for o in objects:
        ax.plot(*o["centre_m"][:2], "k+", ms=8)
    ax.plot(g_p[:, 0], g_p[:, 1], "b-", label="truth")
    ax.plot(e_p[:, 0], e_p[:, 1], "r--", label="CANS estimate")
    online = out / "trajectory_online.tum"
    if online.is_file():  # the loop closer corrected trajectory.tum: show both
        on = read_tum_trajectory(online)
        on_p = on.positions_m @ R.T + t
        ax.plot(on_p[:, 0], on_p[:, 1], ":", color="grey", lw=1, label="online (before closures)")
    loops = loop_segments(out / "loops.jsonl", est)[0]
    for k, (a, b) in enumerate(loops):
        ab = np.array([a, b]) @ R.T + t
        ax.plot(ab[:, 0], ab[:, 1], "-", color="tab:green", lw=1.5,
                label=f"loop closures ({len(loops)})" if k == 0 else None)  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectory and map ellipsoids (top view; + true objects)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "demo_topview.png", dpi=100)
    plt.close(fig)
    # state histories
    e_R = Rotation.from_matrix(R) * est.rotations()[pairs[:, 0]]
    g_R = gt.rotations()[pairs[:, 1]]

    def view_angles(rot: Rotation) -> tuple[np.ndarray, np.ndarray]:
        fwd = rot.apply([0.0, 0.0, 1.0])  # the optical axis in the world
        heading = np.degrees(np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0])))
        return heading, np.degrees(np.arcsin(np.clip(fwd[:, 2], -1, 1)))

    e_h, e_el = view_angles(e_R)
    g_h, g_el = view_angles(g_R)
    att_err = np.degrees((g_R.inv() * e_R).magnitude())
    pos_err = np.linalg.norm(e_p - g_p, axis=1) * 100
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for k, name in enumerate("xyz"):
        axes[k, 0].plot(ts, g_p[:, k], "b-", ts, e_p[:, k], "r--")
        axes[k, 0].set_ylabel(f"{name} (m)")
    axes[0, 1].plot(ts, g_h, "b-", ts, e_h, "r--")
    axes[0, 1].set_ylabel("heading of the optical axis (deg)")
    axes[1, 1].plot(ts, g_el, "b-", ts, e_el, "r--")
    axes[1, 1].set_ylabel("elevation of the optical axis (deg)")
    axes[2, 1].plot(ts, pos_err, "r-", label="position error (cm)")
    axes[2, 1].plot(ts, att_err, "g-", label="attitude error (deg)")
    axes[2, 1].set_ylabel("error")
    axes[2, 1].legend()
    axes[2, 0].set_xlabel("time (s)")
    axes[2, 1].set_xlabel("time (s)")
    fig.suptitle("State time histories: blue truth, red estimate")
    fig.tight_layout()
    fig.savefig(out / "demo_states.png", dpi=100)
    plt.close(fig)


def _timing_plot(out: Path) -> None:
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per: dict[str, list[float]] = {}
    total: list[float] = []
    with open(out / "timing.csv", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            ms = float(row["ms"])
            if row["stage"] == "total":
                total.append(ms)
            else:
                per.setdefault(row["stage"], []).append(ms)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    axes[0].plot(total, "k-")
    axes[0].set_xlabel("frame")
    axes[0].set_ylabel("ms per step")
    axes[0].set_title("Time per step")
    names = sorted(per)
    axes[1].barh(names, [np.median(per[n]) for n in names])
    axes[1].set_xlabel("median ms")
    axes[1].set_title("Time per stage")
    fig.tight_layout()
    fig.savefig(out / "demo_timing.png", dpi=100)
    plt.close(fig)


def run_demo(
    out_dir: str | Path, *, seed: int = 0, frames: int = 300, config: CansConfig | None = None,
    force: bool = True, progress: bool = True, laps: int = 1,
) -> dict[str, Any]:  # fmt: skip
    """Run, evaluate and plot (module docstring); returns the printed summary.

    ``laps`` > 1 runs that many loops (``frames`` × ``laps`` frames) with the loop closer on
    (``slam.loop_closure``), and the top view shows the closures and the online trajectory.
    """
    from cans.config.errors import InputError
    from cans.imaging.sources.synthetic import SyntheticSource

    if isinstance(laps, bool) or not isinstance(laps, int) or laps < 1:
        raise InputError(f"laps: expected an integer >= 1, got {laps!r}")
    cfg = config or CansConfig()
    frames *= laps
    if laps > 1:
        cfg = cfg.model_copy(update={"slam": cfg.slam.model_copy(update={"loop_closure": True})})
    out = Path(out_dir)
    src = SyntheticSource(seed, cfg, frames=frames)
    summary = run_lockstep(src, out, cfg, force=force, progress=progress)
    poses, stamps = src.trajectory()
    gt = Trajectory(stamps, poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]).as_quat())
    write_tum_trajectory(out / "groundtruth.txt", gt)
    est = read_tum_trajectory(out / "trajectory.tum")
    ev = evaluate_trajectories(gt, est)
    pairs = associate(est.stamps_s, gt.stamps_s, 0.02)
    R, t, _ = umeyama_alignment(est.positions_m[pairs[:, 0]], gt.positions_m[pairs[:, 1]])
    map_doc = json.loads((out / "map.json").read_text())
    objects = list(src.objects)
    mev = map_evaluation(map_doc, list(src.scene.objects), R, t)
    _plots(out, gt, est, R, t, map_doc, objects)
    _timing_plot(out)
    result = {
        "frames": summary["frames"],
        "fps": summary["fps"],
        "wall_s": summary["wall_s"],
        "ate_rmse_cm": round(ev.ate_rmse_m * 100, 3),
        "rotation_rmse_deg": round(ev.rotation_rmse_deg, 3),
        "rpe_cm_per_frame": round(ev.rpe_trans_rmse_m * 100, 3),
        "true_objects": len(objects),
        **mev,
        "map_features": summary["features"],
        "figures": ["demo_topview.png", "demo_states.png", "demo_timing.png"],
    }
    if (out / "trajectory_online.tum").is_file():
        on = evaluate_trajectories(gt, read_tum_trajectory(out / "trajectory_online.tum"))
        result["online_ate_rmse_cm"] = round(on.ate_rmse_m * 100, 3)
        result["loop_closures"] = len(loop_segments(out / "loops.jsonl", est)[0])
    (out / "demo.json").write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result
