"""Areas of interest after one lap of the synthetic orbit, against the scene's known surfaces.

For each seed, one lockstep run of the whole system (``slam.initial_attitude = "gravity"``:
"horizontal" is the true horizontal only in a levelled world; the orbit's first camera looks
18° down) over ``--frames`` frames of ``synthetic:SEED`` (300 = one lap). The map's areas are
moved into the scene by the known first pose (SLAM's drift counts) and scored with
:func:`cans.imaging.evaluation.areas.score_areas` against the floor, the table top and the
walls, whose seen parts come from the ground-truth depth of every ``--coverage-stride``-th
frame: areas per true surface, the class precision and recall over the areas on them, the
centroid and extent errors of each surface's largest area against its seen part, and the
classes of the areas on no surface (objects, table legs). The per-frame cost of the areas
is the run's median ``imaging.areas`` stage against the median ``imaging.compute`` (the whole
imaging pipeline of a frame, areas included) of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

USES_CONFIG = True


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", default="0", help="comma-separated scene seeds (default 0)")
    p.add_argument("--frames", type=int, default=300, help="frames per run (300 = one lap)")
    p.add_argument(
        "--coverage-stride", type=int, default=5, help="every n-th frame's true depth (5)"
    )
    p.add_argument("--out", metavar="DIR", help="keep the run folders here (default: temporary)")


def _score_seed(seed: int, args, cfg, out: Path) -> dict[str, Any]:
    from scipy.spatial.transform import Rotation

    from cans.agents.runtime.lockstep import run_lockstep
    from cans.config.metrics import AREA_CLASS
    from cans.imaging.evaluation.areas import SurfaceCoverage, scene_surfaces, score_areas
    from cans.imaging.sources.synthetic import SyntheticSource
    from cans.kvdb.persist import load_sqlite_store

    src = SyntheticSource(seed, cfg, frames=args.frames)
    summary = run_lockstep(src, out, cfg, force=True, progress=False)
    store = load_sqlite_store(out / "map.sqlite", cfg.kvdb)
    rows = store.rows()
    metrics = list(store.metrics)
    col = {n: j for j, n in enumerate(metrics)}
    areas = np.flatnonzero(np.array(rows.kinds) == "area")
    v = rows.values[areas]
    # the run's world into the scene's: the known first pose against the estimated one
    est = np.loadtxt(out / "trajectory.tum", ndmin=2)[0]
    T_run0 = np.eye(4)
    T_run0[:3, :3] = Rotation.from_quat(est[4:8]).as_matrix()
    T_run0[:3, 3] = est[1:4]
    poses, _ = src.trajectory()
    C = poses[0] @ np.linalg.inv(T_run0)
    cen = v[:, [col["x"], col["y"], col["z"]]] @ C[:3, :3].T + C[:3, 3]
    q = v[:, [col["qx"], col["qy"], col["qz"], col["qw"]]]
    quat = (Rotation.from_matrix(C[:3, :3]) * Rotation.from_quat(q)).as_quat() if len(v) else q
    half = v[:, [col["a"], col["b"], col["c"]]]
    names = cfg.imaging.areas.classes
    classes = [names[int(c)] for c in v[:, col[AREA_CLASS]]]
    surfaces = scene_surfaces(src.scene)
    cov = SurfaceCoverage(surfaces)
    for k in range(0, len(src), max(1, args.coverage_stride)):
        f = src.frame(k)
        cov.add(f.depth_m, f.intrinsics, f.T_world_camera_gt)
    score = score_areas(cen, half, quat, classes, surfaces, cov)
    med = summary["stage_median_ms"]
    return {
        "seed": seed,
        "frames": summary["frames"],
        "areas": int(len(areas)),
        "map_features": int(len(rows)),
        "score": score,
        "areas_ms": med.get("imaging.areas"),
        "imaging_ms": med.get("imaging.compute"),
        "areas_over_imaging": (
            round(med["imaging.areas"] / med["imaging.compute"], 4)
            if med.get("imaging.compute")
            else None
        ),
    }


def main(args: argparse.Namespace) -> int:
    from cans.agents.cli import config_from_args
    from cans.config.errors import InputError

    try:
        seeds = [int(s) for s in str(args.seeds).split(",") if s.strip()]
    except ValueError:
        raise InputError(
            f"--seeds: expected comma-separated integers, got {args.seeds!r}"
        ) from None
    if not seeds or min(seeds) < 0:
        raise InputError(f"--seeds: expected integers >= 0, got {args.seeds!r}")
    if args.frames < 2:
        raise InputError(f"--frames: expected >= 2, got {args.frames}")
    base = config_from_args(args)
    slam = base.slam.model_copy(update={"initial_attitude": "gravity"})
    cfg = base.model_copy(update={"slam": slam})
    results = []
    with tempfile.TemporaryDirectory(prefix="cans-bench-areas-") as tmp:
        root = Path(args.out) if args.out else Path(tmp)
        for seed in seeds:
            results.append(_score_seed(seed, args, cfg, root / f"seed{seed}"))
    load = os.getloadavg()[0]
    if args.json:
        print(json.dumps({"load_average_1min": round(load, 2), "seeds": results}))
        return 0
    print(f"areas of interest, one run per seed, {args.frames} frames; load average {load:.1f}")
    for r in results:
        s = r["score"]
        print(f"\nseed {r['seed']}: {r['areas']} areas in a map of {r['map_features']} features")
        print(f"  {'surface':<10} {'class':<6} {'areas':>5}  {'classes':<24} "
              f"{'centroid err':>12} {'extent err':>10}  seen half / area half (m)")  # fmt: skip
        for name, e in s["surfaces"].items():
            ce = f"{e['centroid_error_m']:.3f} m" if "centroid_error_m" in e else "-"
            ee = f"{e['extent_error_m']:.3f} m" if "extent_error_m" in e else "-"
            halves = (
                f"{e['seen_half_m'][0]:.2f} x {e['seen_half_m'][1]:.2f} / "
                f"{e['area_half_m'][0]:.2f} x {e['area_half_m'][1]:.2f}"
                if "seen_half_m" in e
                else ""
            )
            cl = ",".join(e["classes"]) or "-"
            print(f"  {name:<10} {e['class']:<6} {e['areas']:>5}  {cl:<24} {ce:>12} {ee:>10}  "
                  f"{halves}")  # fmt: skip
        pr = ", ".join(
            f"{k} precision {_fmt(s['precision'][k])} recall {_fmt(s['recall'][k])}"
            for k in s["precision"]
        )
        print(f"  classes on the true surfaces: {pr}")
        print(f"  areas on no true surface (objects, legs): {s['off_surface']}")
        if r["areas_over_imaging"] is not None:
            print(f"  per frame: areas {r['areas_ms']:.2f} ms median, the imaging pipeline "
                  f"{r['imaging_ms']:.2f} ms: ratio {r['areas_over_imaging']:.3f}")  # fmt: skip
    return 0


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"
