"""Closed-loop exploration of seeded synthetic rooms against a fixed lawn-mower sweep.

For each seed, two lockstep runs of the whole system on the active synthetic camera
(:mod:`cans.imaging.sources.synthetic.active`), both for the same simulated time:

1. **mission**: ``explore`` (the room less 0.5 m, frontiers of the free-space record) until
   ``--duration-s`` minus the return allowance, then ``return`` (home = the start);
2. **sweep**: a fixed lawn-mower path over the same box (lanes ``--lane-m`` apart, along x), at
   the mission run's own mean speed (distance / time), with the same motion model, heading
   rule, tracking error and collision check; no goals.

Measured on the scene's truth every ``--sample-s`` of simulated time: objects mapped (an
object counts when the observation-weighted mean centroid of the map ellipsoids inside it,
grown by 3 cm, is within 5 cm of its true centre; the map is moved into the scene by the known
start pose, so SLAM's drift counts against it), and coverage (known share of the room's
10 cm voxels in a record integrated from the true poses, the same for both runs). At the end:
collisions, distance, coverage and objects per metre, tasks reached, the return's distance to
home, plans and their solve time (the replanning latency after a map change: the planner
replans on every cycle with the map as it is), the mission's decision time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

USES_CONFIG = True

#: Targets of issue 16 item 6.
TARGETS = {
    "objects_mapped_fraction_at_120s": 0.9,
    "collisions": 0,
    "return_error_m": 0.10,
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", default="0,1,2", help="comma-separated scene seeds")
    p.add_argument("--duration-s", type=float, default=120.0, help="simulated time per run, s")
    p.add_argument("--return-s", type=float, default=25.0, help="time left for the return, s")
    p.add_argument("--rate-hz", type=int, default=15, help="frame rate of the synthetic camera")
    p.add_argument("--look", choices=("motion", "point"), default="motion", help="heading rule")
    p.add_argument(
        "--sweep-speed",
        type=float,
        help="sweep speed, m/s (default: the mission run's mean speed; needed with --runs sweep)",
    )
    p.add_argument("--speed-limit", type=float, default=0.4, help="speed limit, m/s")
    p.add_argument("--yaw-rate-limit", type=float, default=0.6, help="turn-rate limit, rad/s")
    p.add_argument("--lane-m", type=float, default=1.0, help="sweep lane spacing, m")
    p.add_argument("--sample-s", type=float, default=10.0, help="map sampling interval, s")
    p.add_argument("--out", metavar="DIR", help="keep the run folders here (default: temporary)")
    p.add_argument("--runs", default="mission,sweep", help="which runs: mission,sweep")
    p.add_argument(
        "--plots", action="store_true", help="save mission_topview.png in every run folder"
    )


def default_mission(
    duration_s: float,
    return_s: float,
    look: str = "motion",
    speed_limit_mps: float = 0.4,
    yaw_rate_limit_rps: float = 0.6,
) -> Any:
    """The bench's mission: explore the room less 0.5 m, then return (run world of the
    default start, scene (-2, 0, 1.25) facing +x)."""
    from cans.config.mission import parse_mission

    explore_s = max(duration_s - return_s, 1.0)
    text = f"""
[mission]
bounds_lo_m = [-1.0, -3.0, -1.25]
bounds_hi_m = [5.0, 3.0, 1.75]
[active]
duration_s = {duration_s}
look = "{look}"
speed_limit_mps = {speed_limit_mps}
yaw_rate_limit_rps = {yaw_rate_limit_rps}
[[task]]
type = "explore"
box_lo_m = [-0.5, -2.5, -1.25]
box_hi_m = [4.5, 2.5, 1.75]
coverage = 0.95
time_limit_s = {explore_s}
[[task]]
type = "return"
"""
    return parse_mission(text, "bench mission")


def objects_mapped(rows: Any, metrics: list[str], to_scene, scene, within_m: float = 0.05):
    """Ids of the scene objects mapped within ``within_m`` (module docstring), and of those
    with any map ellipsoid inside them (grown by 3 cm) however far its mean is."""
    names = list(metrics)
    if not len(rows):
        return [], []
    xyz = np.asarray(rows.values)[:, [names.index(n) for n in ("x", "y", "z")]]
    ell = np.array([k == "ellipsoid" for k in rows.kinds])
    ok = ell & np.isfinite(xyz).all(axis=1)
    if not ok.any():
        return [], []
    c = to_scene(xyz[ok])
    w = np.asarray(rows.n_obs, float)[ok]
    out, seen = [], []
    taken = np.zeros(len(c), bool)
    for o in scene.objects:
        inside = o.contains(c, 0.03) & ~taken
        taken |= inside
        if inside.any():
            seen.append(o.id)
            mean = (w[inside, None] * c[inside]).sum(axis=0) / w[inside].sum()
            if np.linalg.norm(mean - o.centre_m) <= within_m:
                out.append(o.id)
    return out, seen


class _Observer:
    """Samples the map and the true-pose free space of a run (module docstring)."""

    def __init__(self, src, sample_s: float) -> None:
        from cans.planning.freespace import FreeSpace

        self.src = src
        sc = src.scene
        self.free = FreeSpace(sc.room_lo_m, sc.room_hi_m, 0.1)
        self.sample_s = sample_s
        self.next_s = 0.0
        self.samples: list[dict] = []

    def __call__(self, k: int, now_s: float, ctx) -> None:
        f = self.src.last_frame
        if f is not None and f.index == k:
            self.free.integrate(f.depth_m, f.intrinsics, f.T_world_camera_gt, stride=8)
        last = k == len(self.src) - 1
        if now_s + 1e-9 >= self.next_s or last:
            self.next_s += self.sample_s
            store = ctx.store
            ids, seen = objects_mapped(store.rows(), list(store.metrics), self.src.path.to_scene,
                                 self.src.scene)  # fmt: skip
            st = self.free.states()
            self.samples.append(
                {"t_s": round(float(now_s), 3), "objects_mapped": len(ids),
                 "objects_seen": len(seen),
                 "coverage": round(float((st != 0).mean()), 4),
                 "distance_m": round(float(self.src.path.distance_m), 3)}
            )  # fmt: skip


def _run(kind, seed, args, cfg, out: Path, mission, speed_mps=None) -> dict[str, Any]:
    from cans.agents.runtime.lockstep import run_lockstep
    from cans.imaging.sources.synthetic.active import ActiveSource, sweep_path

    src = ActiveSource(seed, cfg, active=mission.active, robot_radius_m=mission.robot.radius_m)
    if kind == "sweep":
        src.fixed = True
        lo_run = np.array(mission.task[0].box_lo_m)
        hi_run = np.array(mission.task[0].box_hi_m)
        corners = src.path.to_scene(np.array([lo_run, hi_run]))
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        start = np.array(mission.active.start_m)
        t, p, v = sweep_path(lo, hi, start[2], args.lane_m, speed_mps, start)
        src.path.follow_scene(0.0, t, p, v)
    obs = _Observer(src, args.sample_s)
    s = run_lockstep(src, out, cfg, force=True, progress=False,
                     mission=mission if kind == "mission" else None, observer=obs)  # fmt: skip
    if getattr(args, "plots", False):
        from cans.agents.cli.demo_mission import plot_topview

        plot_topview(out, src, json.loads((out / "map.json").read_text()), s)
    n_obj = len(src.scene.objects)
    rep = src.report()
    dist = max(rep["distance_m"], 1e-9)
    final = obs.samples[-1]
    t90 = next((x["t_s"] for x in obs.samples if x["objects_mapped"] >= 0.9 * n_obj), None)
    at = [x for x in obs.samples if x["t_s"] <= 120.0 + 1e-6]
    est = np.loadtxt(out / "trajectory.tum", ndmin=2)
    true = np.array(src.positions)
    n = min(len(est), len(true))
    err = np.linalg.norm(src.path.to_scene(est[:n, 1:4]) - true[:n], axis=1) if n else np.zeros(1)
    # the truth beside the run (TUM), and the final map once more after aligning the estimated
    # trajectory to the truth (Umeyama, as cans demo does): the map's own error without drift
    from scipy.spatial.transform import Rotation

    from cans.kvdb.store import Store
    from cans.slam.evaluation import Trajectory, umeyama_alignment, write_tum_trajectory

    poses, stamps = src.trajectory()
    write_tum_trajectory(
        out / "groundtruth.txt",
        Trajectory(stamps, poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]).as_quat()),
    )
    aligned = None
    if n >= 3:
        R, tt, _ = umeyama_alignment(est[:n, 1:4], true[:n])
        st = Store.open(out / "map.sqlite", cfg.kvdb.metrics, cfg.kvdb)
        try:
            ids_a, _ = objects_mapped(st.rows(), list(st.metrics), lambda x: x @ R.T + tt,
                                      src.scene)  # fmt: skip
        finally:
            st.close()
        aligned = len(ids_a)
    res = {
        "kind": kind,
        "seed": seed,
        "frames": s["frames"],
        "fps": s["fps"],
        "objects": n_obj,
        "objects_mapped": final["objects_mapped"],
        "objects_mapped_fraction": round(final["objects_mapped"] / max(n_obj, 1), 3),
        "objects_mapped_fraction_at_120s": round(at[-1]["objects_mapped"] / max(n_obj, 1), 3)
        if at
        else None,
        "time_to_90pct_s": t90,
        "objects_seen": final["objects_seen"],
        "objects_mapped_aligned": aligned,
        "slam_error_rms_m": round(float(np.sqrt(np.mean(err**2))), 4),
        "slam_error_final_m": round(float(err[-1]), 4),
        "coverage": final["coverage"],
        "distance_m": rep["distance_m"],
        "coverage_per_m": round(final["coverage"] / dist, 5),
        "objects_per_m": round(final["objects_mapped"] / dist, 4),
        "collisions": rep["collisions"],
        "collision_with": sorted({c["with"] for c in rep["collision_frames"]}),
        "samples": obs.samples,
    }
    if kind == "mission":
        m = s["mission"]
        st = m.get("status", {})
        home = np.array(mission.active.start_m)
        res.update(
            {
                "mission_state": st.get("state"),
                "mission_reason": st.get("reason"),
                "tasks": [
                    {
                        k: t[k]
                        for k in (
                            "type",
                            "state",
                            "reason",
                            "goals",
                            "reached",
                            "unreachable",
                            "coverage",
                        )
                    }
                    for t in st.get("tasks", [])
                ],  # fmt: skip
                "return_error_m": round(float(np.linalg.norm(src.positions[-1] - home)), 4),
                "plans": m.get("plans"),
                "plan_ms_median": m.get("plan_ms_median"),
                "plan_ms_max": m.get("plan_ms_max"),
                "decide_ms_median": m.get("decide_ms_median"),
                "reassessments": st.get("reassessments"),
                "map_changes": st.get("map_changes"),
            }
        )
    return res


def main(args: argparse.Namespace) -> int:
    from cans.agents.cli import config_from_args

    seeds = [int(x) for x in str(args.seeds).split(",") if x.strip()]
    overrides = list(getattr(args, "overrides", None) or [])
    # the bench's own settings first, so that --set can still change them
    overrides[:0] = [
        f"imaging.sources.synthetic.rate_hz={args.rate_hz}",
    ]
    args.overrides = overrides
    cfg = config_from_args(args)
    mission = default_mission(
        args.duration_s, args.return_s, args.look, args.speed_limit, args.yaw_rate_limit
    )
    runs = [r.strip() for r in args.runs.split(",")]
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="cans-bench-mission-"))
    results = []
    for seed in seeds:
        m = None
        if "mission" in runs:
            m = _run("mission", seed, args, cfg, root / f"seed{seed}" / "mission", mission)
            results.append(m)
            if not args.json:
                print(_line(m), flush=True)
        if "sweep" in runs:
            if args.sweep_speed is not None:
                speed = args.sweep_speed
            else:
                speed = (m["distance_m"] / args.duration_s) if m else 0.1
            w = _run("sweep", seed, args, cfg, root / f"seed{seed}" / "sweep", mission,
                     speed_mps=max(speed, 0.05))  # fmt: skip
            results.append(w)
            if not args.json:
                print(_line(w), flush=True)
    summary = _summary(results)
    out = {"runs": results, "summary": summary, "targets": TARGETS, "folder": str(root)}
    (root / "bench_mission.json").write_text(json.dumps(out, indent=1) + "\n")
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(summary, indent=1))
        print(f"run folders and bench_mission.json in {root}")
    return 0


def _line(r: dict) -> str:
    extra = ""
    if r["kind"] == "mission":
        extra = (f" return {r['return_error_m']:.3f} m, state {r['mission_state']}, "
                 f"plans {r['plans']} (median {r['plan_ms_median']} ms)")  # fmt: skip
    return (
        f"seed {r['seed']} {r['kind']:7s}: objects {r['objects_mapped']}/{r['objects']} "
        f"(seen {r['objects_seen']}; SLAM error rms {r['slam_error_rms_m']:.3f} m) "
        f"(at 120 s {r['objects_mapped_fraction_at_120s']}), coverage {r['coverage']:.3f}, "
        f"distance {r['distance_m']:.1f} m, coverage/m {r['coverage_per_m']:.4f}, "
        f"collisions {r['collisions']} {r['collision_with']}{extra}"
    )


def _summary(results: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind in ("mission", "sweep"):
        rs = [r for r in results if r["kind"] == kind]
        if not rs:
            continue
        d: dict[str, Any] = {}
        for key, worst in (
            ("objects_mapped_fraction_at_120s", min),
            ("objects_mapped_fraction", min),
            ("coverage", min),
            ("coverage_per_m", min),
            ("objects_per_m", min),
            ("collisions", max),
            ("distance_m", max),
            ("return_error_m", max),
            ("plan_ms_median", max),
            ("decide_ms_median", max),
            ("fps", min),
        ):
            vals = [r[key] for r in rs if r.get(key) is not None]
            if vals:
                d[key] = {"median": round(float(np.median(vals)), 4), "worst": worst(vals)}
        out[kind] = d
    if "mission" in out and "sweep" in out:
        pairs = [
            (m["coverage_per_m"], w["coverage_per_m"])
            for m in results if m["kind"] == "mission"
            for w in results if w["kind"] == "sweep" and w["seed"] == m["seed"]
        ]  # fmt: skip
        out["coverage_per_m_ratio_mission_over_sweep"] = [
            round(a / b, 3) if b else None for a, b in pairs
        ]
    return out
