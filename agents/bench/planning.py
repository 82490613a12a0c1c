"""ASTRO against a sampling planner (OMPL RRT*) on seeded random ellipsoid fields, and ASTRO on
maps CANS built.

Fields: N ellipsoids (axes 0.08-0.45 m, random orientations, centres uniform) in a 4 m x 4 m x
2 m room; start and goal 3.6 m apart on opposite walls; only fields where a 5 cm occupancy grid
(obstacles inflated by the safety margin) has a path are kept, and that grid's 26-connected
shortest path is the length reference. Both planners get the same fields in the same run.

CANS-built maps (:func:`map_case`): the ``map.json`` and ``trajectory.tum`` of lockstep runs on
synthetic scenes (built here with ``--map-seeds``, reused from ``--map-dir`` when present, or
given as run folders with ``--maps``). The camera was at every pose of its trajectory, so that
space is free: every trajectory position must lie outside every mapped obstacle, and ASTRO,
through the query loop, must plan between seeded pairs of those poses with a collision-free
path (exact clearance > 0 against every map obstacle on 1000 samples, the loop converged).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

ROOM_LO = (0.0, 0.0, 0.0)
ROOM_HI = (4.0, 4.0, 2.0)
DEFAULT_SIZES = (10, 30, 60, 120)


#: cans bench adds the shared --config / --set options.
USES_CONFIG = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cans bench planning``."""
    parser.add_argument(
        "--sizes",
        type=int,
        nargs="*",
        default=list(DEFAULT_SIZES),
        help="ellipsoids per field (none: skip the random fields)",
    )
    parser.add_argument("--fields", type=int, default=50, help="fields per size (default 50)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument(
        "--rrt-time",
        type=float,
        default=0.5,
        help="OMPL RRT* time budget per solve, seconds (default 0.5; 0 skips it)",
    )
    parser.add_argument(
        "--plot", metavar="FILE.png", default="bench_planning.png", help="figure to save"
    )
    parser.add_argument("--no-plot", action="store_true", help="do not draw the figure")
    parser.add_argument(
        "--map-seeds",
        type=int,
        nargs="*",
        default=[0, 1, 2],
        help="synthetic seeds of the CANS-built maps (default 0 1 2; none: skip)",
    )
    parser.add_argument(
        "--maps",
        nargs="*",
        default=[],
        metavar="RUN_DIR",
        help="run folders (map.json and trajectory.tum) to plan on, besides --map-seeds",
    )
    parser.add_argument(
        "--map-dir",
        default="bench_planning_maps",
        help="where the --map-seeds runs are kept and reused (default bench_planning_maps)",
    )
    parser.add_argument(
        "--map-frames", type=int, default=300, help="frames of each map run (default 300)"
    )
    parser.add_argument(
        "--map-pairs", type=int, default=30, help="pose pairs planned per map (default 30)"
    )
    parser.add_argument(
        "--no-query-loop",
        action="store_true",
        help="skip the run of ASTRO through the plan-query-replan loop",
    )


def random_field(rng: Any, n: int, margin_m: float):
    """One field: ``(obstacles, start (3,), goal (3,))``; no inflated obstacle holds an end."""
    import numpy as np

    from cans.planning.obstacles import Obstacle

    lo, hi = np.array(ROOM_LO), np.array(ROOM_HI)
    y, z = rng.uniform(0.6, 3.4), rng.uniform(0.5, 1.5)
    start, goal = np.array([0.2, y, z]), np.array([3.8, y, z])
    obstacles: list[Obstacle] = []
    while len(obstacles) < n:
        q = rng.normal(size=4)
        ob = Obstacle(
            "ellipsoid",
            rng.uniform(lo, hi),
            rng.uniform(0.08, 0.45, size=3),
            q / np.linalg.norm(q),
            id=len(obstacles),
        )
        ok = True
        for p in (start, goal):
            u = (p - ob.center_m) @ ob.rotation / (ob.axes_m + 2 * margin_m)
            if float(u @ u) < 1.0:
                ok = False
        if ok:
            obstacles.append(ob)
    return obstacles, start, goal


def _sampled(traj, n: int = 1000):
    _, p, v, _ = traj.sample(n)
    return p, v


def _path_length(p) -> float:
    import numpy as np

    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _ompl_available() -> bool:
    try:
        import ompl.base
        import ompl.geometric  # noqa: F401
    except ImportError:
        return False
    return True


def _rrt_star(obstacles, start, goal, margin_m: float, budget_s: float, first: bool = False):
    """OMPL RRT* on the same inflated ellipsoids; ``(success, ms, path (k, 3) or None)``.

    With ``first`` it stops at the first exact solution (or the budget), otherwise it refines
    for the whole budget."""
    import numpy as np
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    centers = np.array([o.center_m for o in obstacles])
    mats = np.array([o.rotation / (o.axes_m + margin_m) for o in obstacles])  # R diag(1/a)
    radius = np.array([float((o.axes_m + margin_m).max()) for o in obstacles])
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, ROOM_LO[i] + margin_m)
        bounds.setHigh(i, ROOM_HI[i] - margin_m)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)

    def valid(state) -> bool:
        x = np.array([state[0], state[1], state[2]])
        d = x - centers
        near = np.einsum("ij,ij->i", d, d) < radius * radius
        if not near.any():
            return True
        u = np.einsum("ki,kij->kj", d[near], mats[near])
        return bool((np.einsum("ij,ij->i", u, u) >= 1.0).all())

    si.setStateValidityChecker(valid)
    si.setStateValidityCheckingResolution(0.01 / space.getMaximumExtent() * 4.0)
    si.setup()
    s, g = space.allocState(), space.allocState()
    for i in range(3):
        s[i] = float(start[i])
        g[i] = float(goal[i])
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(s, g)
    objective = ob.PathLengthOptimizationObjective(si)
    if first:
        objective.setCostThreshold(ob.Cost(math.inf))  # any solution satisfies: stop at the first
    pdef.setOptimizationObjective(objective)
    planner = og.RRTstar(si)
    planner.setProblemDefinition(pdef)
    planner.setup()
    t0 = time.perf_counter()
    status = planner.solve(budget_s)
    ms = (time.perf_counter() - t0) * 1e3
    exact = pdef.hasExactSolution() and str(status) == "Exact solution"
    if not exact:
        return False, ms, None
    path = pdef.getSolutionPath()
    pts = np.array([[path.getState(i)[j] for j in range(3)] for i in range(path.getStateCount())])
    return True, ms, pts


def _densify(pts, n: int = 1000):
    import numpy as np

    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, pts[:, d]) for d in range(3)], axis=1)


def _stats(values) -> dict:
    import numpy as np

    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"median": None, "p90": None, "min": None, "max": None}
    return {
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def run(
    sizes,
    fields: int,
    seed: int,
    rrt_time: float,
    config: Any = None,
    progress: bool = False,
    query_loop: bool = True,
) -> dict:
    """Run the benchmark; return the results as a JSON-ready dict."""
    import numpy as np

    from cans.planning.astro import path_clearance, plan, planning_config
    from cans.planning.grid import grid_shortest_path, occupancy_grid
    from cans.planning.obstacles import pack_obstacles
    from cans.planning.query import brute_force_source, plan_with_queries

    cfg = planning_config(config)
    margin = cfg.safety_margin_m
    use_rrt = rrt_time > 0 and _ompl_available()
    lo, hi = np.array(ROOM_LO), np.array(ROOM_HI)
    out: dict = {
        "room_m": [list(ROOM_LO), list(ROOM_HI)],
        "fields_per_size": fields,
        "seed": seed,
        "safety_margin_m": margin,
        "sampling_planner": (
            f"OMPL RRT* (full {rrt_time} s budget, and stopped at the first solution)"
            if use_rrt
            else None
        ),
        "sizes": {},
    }
    plan(np.zeros(3), np.ones(3), [], cfg)  # compile the kernels before timing
    if use_rrt:
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(int(seed) + 1)  # reproducible samples (the full-budget runs still vary)
    for n in sizes:
        rng = np.random.default_rng([seed, n])
        rows = []
        rejected = 0
        while len(rows) < fields:
            obstacles, start, goal = random_field(rng, n, margin)
            grid = occupancy_grid(obstacles, lo, hi, 0.05, margin)
            grid_len = grid_shortest_path(grid, start, goal)
            if not math.isfinite(grid_len):
                rejected += 1
                if rejected > 20 * fields:
                    break
                continue
            straight = float(np.linalg.norm(goal - start))
            traj = plan(start, goal, obstacles, cfg, bounds=(lo, hi))
            p, v = _sampled(traj, 1000)
            bc = float(max(np.linalg.norm(p[0] - start), np.linalg.norm(p[-1] - goal)))
            vend = float(max(np.linalg.norm(v[0]), np.linalg.norm(v[-1])))
            length = _path_length(p)
            ok = bool(traj.success and bc <= 1e-3 and vend <= 1e-6)
            row = {
                "astro_success": ok,
                "astro_ms": traj.solve_ms,
                "astro_len_straight": length / straight,
                "astro_len_grid": length / grid_len,
                "astro_clearance_m": traj.clearance_m,
                "astro_bc_err_m": bc,
                "astro_iterations": traj.iterations,
                "astro_guesses": traj.meta.get("guesses", 1),
                "grid_len_straight": grid_len / straight,
            }
            if query_loop:
                res = plan_with_queries(
                    start, goal, brute_force_source(obstacles), cfg, bounds=(lo, hi)
                )
                pq, vq = _sampled(res.trajectory, 1000)
                bcq = float(max(np.linalg.norm(pq[0] - start), np.linalg.norm(pq[-1] - goal)))
                cl_all = path_clearance(pq, pack_obstacles(obstacles, margin))
                row["query_success"] = bool(
                    res.trajectory.success and cl_all > 0 and bcq <= 1e-3 and res.converged
                )
                row["query_ms"] = res.solve_ms
                row["query_rounds"] = res.rounds
                row["query_fetched"] = len(res.obstacles) / len(obstacles)
                row["query_len_grid"] = _path_length(pq) / grid_len
            if use_rrt:
                for key, first in (("rrt", False), ("rrt1", True)):
                    ok_r, ms_r, pts = _rrt_star(obstacles, start, goal, margin, rrt_time, first)
                    row[f"{key}_ms"] = ms_r
                    row[f"{key}_success"] = False
                    if ok_r:
                        cl = path_clearance(_densify(pts), pack_obstacles(obstacles, margin))
                        row[f"{key}_success"] = bool(cl > 0)
                        row[f"{key}_clearance_m"] = cl
                        row[f"{key}_len_straight"] = _path_length(pts) / straight
                        row[f"{key}_len_grid"] = _path_length(pts) / grid_len
            rows.append(row)
            if progress:
                print(
                    f"  n={n} field {len(rows)}/{fields}: astro {ok} {traj.solve_ms:.1f} ms",
                    flush=True,
                )
        m = len(rows)
        summary: dict = {"fields": m, "rejected_no_grid_path": rejected}
        if m:
            summary["astro"] = {
                "success_rate": sum(r["astro_success"] for r in rows) / m,
                "solve_ms": _stats(r["astro_ms"] for r in rows),
                "length_vs_straight": _stats(
                    r["astro_len_straight"] for r in rows if r["astro_success"]
                ),
                "length_vs_grid": _stats(r["astro_len_grid"] for r in rows if r["astro_success"]),
                "within_1.2x_grid": sum(
                    r["astro_success"] and r["astro_len_grid"] <= 1.2 for r in rows
                )
                / m,
                "clearance_m": _stats(r["astro_clearance_m"] for r in rows if r["astro_success"]),
                "max_bc_error_m": max(r["astro_bc_err_m"] for r in rows),
                "iterations": _stats(r["astro_iterations"] for r in rows),
            }
            summary["grid_length_vs_straight"] = _stats(r["grid_len_straight"] for r in rows)
            if query_loop:
                summary["astro_query_loop"] = {
                    "success_rate": sum(r["query_success"] for r in rows) / m,
                    "solve_ms": _stats(r["query_ms"] for r in rows),
                    "rounds": _stats(r["query_rounds"] for r in rows),
                    "fetched_fraction": _stats(r["query_fetched"] for r in rows),
                    "length_vs_grid": _stats(
                        r["query_len_grid"] for r in rows if r["query_success"]
                    ),
                }
            if use_rrt:
                for key, name in (("rrt", "rrt_star"), ("rrt1", "rrt_star_first")):
                    summary[name] = {
                        "success_rate": sum(r[f"{key}_success"] for r in rows) / m,
                        "solve_ms": _stats(r[f"{key}_ms"] for r in rows),
                        "length_vs_straight": _stats(r.get(f"{key}_len_straight") for r in rows),
                        "length_vs_grid": _stats(r.get(f"{key}_len_grid") for r in rows),
                        "within_1.2x_grid": sum(
                            r[f"{key}_success"] and r[f"{key}_len_grid"] <= 1.2 for r in rows
                        )
                        / m,
                        "clearance_m": _stats(r.get(f"{key}_clearance_m") for r in rows),
                    }
        summary["rows"] = rows
        out["sizes"][str(n)] = summary
    return out


def build_maps(seeds, map_dir, frames: int, config: Any = None) -> list:
    """Run CANS in lockstep on ``synthetic:SEED`` for each seed into ``map_dir/seed_SEED``
    (kept: a folder that already has ``map.json`` and ``trajectory.tum`` is reused); returns
    the run folders."""
    from pathlib import Path

    out = []
    for seed in seeds:
        run = Path(map_dir) / f"seed_{int(seed)}"
        if not ((run / "map.json").is_file() and (run / "trajectory.tum").is_file()):
            from cans.agents.runtime.lockstep import run_lockstep
            from cans.config import CansConfig
            from cans.imaging.sources.synthetic import SyntheticSource

            cfg = config if config is not None and hasattr(config, "imaging") else CansConfig()
            src = SyntheticSource(int(seed), cfg, frames=int(frames))
            run_lockstep(src, run, cfg, force=True, progress=False)
        out.append(run)
    return out


def map_case(run_dir, pairs: int, seed: int, config: Any = None, min_separation_m: float = 0.5):
    """Plan between seeded pairs of a run's own camera positions on the run's map.

    Parameters
    ----------
    run_dir : path
        A run folder with ``map.json`` and ``trajectory.tum``.
    pairs : int
        Pose pairs to plan (start and goal at least ``min_separation_m`` apart).
    seed : int
        Seed of the pair choice.

    Returns
    -------
    dict
        ``obstacles``, ``poses``, ``poses_inside`` (trajectory positions with clearance <= 0
        against the map: space the camera was in, mapped as occupied), ``pose_clearance_m``
        (the least), and per pair ``rows`` plus a summary: ``success_rate`` (collision-free,
        clearance > 0 against every map obstacle, converged), ``solve_ms`` and
        ``clearance_m`` statistics.
    """
    from pathlib import Path

    import numpy as np

    from cans.planning.astro import path_clearance, planning_config
    from cans.planning.mapfile import load_map
    from cans.planning.obstacles import clearance, pack_obstacles
    from cans.planning.query import brute_force_source, plan_with_queries
    from cans.slam.evaluation import read_tum_trajectory

    cfg = planning_config(config)
    run = Path(run_dir)
    obstacles = load_map(run / "map.json")
    pos = read_tum_trajectory(run / "trajectory.tum").positions_m
    packed = pack_obstacles(obstacles, cfg.safety_margin_m)
    cl_pose = clearance(pos, packed) if obstacles else np.full(len(pos), np.inf)
    rng = np.random.default_rng([seed, 16])
    rows = []
    tries = 0
    while len(rows) < pairs and tries < 100 * pairs:
        tries += 1
        i, j = rng.integers(0, len(pos), 2)
        start, goal = pos[i], pos[j]
        if np.linalg.norm(goal - start) < min_separation_m:
            continue
        res = plan_with_queries(start, goal, brute_force_source(obstacles), cfg)
        p, _ = _sampled(res.trajectory, 1000)
        cl = path_clearance(p, packed) if obstacles else math.inf
        ok = bool(res.trajectory.success and cl > 0 and res.converged)
        rows.append(
            {
                "start_index": int(i),
                "goal_index": int(j),
                "distance_m": float(np.linalg.norm(goal - start)),
                "success": ok,
                "reason": res.trajectory.reason,
                "ms": res.solve_ms,
                "clearance_m": float(cl),
                "rounds": res.rounds,
                "fetched": len(res.obstacles),
                "length_vs_straight": _path_length(p) / float(np.linalg.norm(goal - start)),
            }
        )
    m = len(rows)
    return {
        "run": str(run),
        "obstacles": len(obstacles),
        "prisms": sum(o.kind == "prism" for o in obstacles),
        "poses": int(len(pos)),
        "poses_inside": int((cl_pose <= 0).sum()),
        "pose_clearance_m": float(cl_pose.min()) if len(pos) else None,
        "pairs": m,
        "success_rate": sum(r["success"] for r in rows) / m if m else None,
        "solve_ms": _stats(r["ms"] for r in rows),
        "clearance_m": _stats(r["clearance_m"] for r in rows),
        "length_vs_straight": _stats(r["length_vs_straight"] for r in rows if r["success"]),
        "rows": rows,
    }


def plot(results: dict, path: str) -> None:
    """Save success rate, solve time and length ratio per field size for both planners."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    sizes = list(results["sizes"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for key, label, off in (
        ("astro", "ASTRO", -0.25),
        ("rrt1", "RRT* first solution", 0.0),
        ("rrt", "RRT* full budget", 0.25),
    ):
        rows_by = [results["sizes"][s]["rows"] for s in sizes]
        if not any(f"{key}_ms" in r for rows in rows_by for r in rows):
            continue
        x = np.arange(len(sizes)) + off
        rate = [np.mean([r[f"{key}_success"] for r in rows]) if rows else 0 for rows in rows_by]
        axes[0].bar(x, rate, width=0.22, label=label)
        times = [[r[f"{key}_ms"] for r in rows] for rows in rows_by]
        axes[1].boxplot(times, positions=x, widths=0.2, showfliers=False)
        lens = [
            [r[f"{key}_len_grid"] for r in rows if r[f"{key}_success"]] or [np.nan]
            for rows in rows_by
        ]
        axes[2].boxplot(lens, positions=x, widths=0.2, showfliers=False)
        axes[2].plot(x, [np.nanmedian(v) for v in lens], "o", label=label)
    for ax in axes:
        ax.set_xticks(range(len(sizes)), sizes)
        ax.set_xlabel("ellipsoids per field")
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(0.0, 1.25)
    axes[0].legend(loc="upper center", ncol=2, fontsize="small")
    axes[1].set_ylabel("solve time (ms)")
    axes[1].set_yscale("log")
    axes[2].set_ylabel("path length / 5 cm grid shortest path")
    axes[2].axhline(1.2, color="gray", ls="--")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main(args: argparse.Namespace) -> int:
    """Run ``cans bench planning``."""
    from cans.config import load_config

    config = load_config(getattr(args, "config", None), getattr(args, "overrides", []))
    if args.fields < 1:
        from cans.config.errors import InputError

        raise InputError(f"--fields: expected >= 1, got {args.fields}")
    results = run(
        args.sizes,
        args.fields,
        args.seed,
        args.rrt_time,
        config,
        progress=False,
        query_loop=not args.no_query_loop,
    )
    runs = [*args.maps]
    if args.map_seeds:
        runs += build_maps(args.map_seeds, args.map_dir, args.map_frames, config)
    if runs:
        results["cans_maps"] = {
            str(r): map_case(r, args.map_pairs, args.seed, config) for r in runs
        }
    if not args.no_plot:
        plot(results, args.plot)
        results["plot"] = args.plot
    if args.json:
        slim = {
            **results,
            "sizes": {
                k: {kk: vv for kk, vv in v.items() if kk != "rows"}
                for k, v in results["sizes"].items()
            },
        }
        if "cans_maps" in results:
            slim["cans_maps"] = {
                k: {kk: vv for kk, vv in v.items() if kk != "rows"}
                for k, v in results["cans_maps"].items()
            }
        print(json.dumps(slim, indent=1))
        return 0
    print(f"planning bench: {args.fields} fields per size, seed {args.seed}, room 4 x 4 x 2 m")
    peer = results["sampling_planner"]
    if peer is None:
        peer = "skipped (--rrt-time 0)" if args.rrt_time <= 0 else "none (OMPL not importable)"
    print(f"sampling peer: {peer}")
    hdr = f"{'N':>4} {'planner':<8} {'success':>8} {'med ms':>8} {'p90 ms':>8} {'len/line':>9} {'len/grid':>9} {'<=1.2g':>7} {'min clr':>8}"
    if results["sizes"]:
        print(hdr)
    for n, s in results["sizes"].items():
        for key, name in (("astro", "ASTRO"), ("rrt_star", "RRT*"), ("rrt_star_first", "RRT*1st")):
            if key not in s:
                continue
            r = s[key]
            within = _fmt(r.get("within_1.2x_grid"), ".2f")
            print(
                f"{n:>4} {name:<8} {r['success_rate']:>8.2f} {_fmt(r['solve_ms']['median'], '.1f'):>8} "
                f"{_fmt(r['solve_ms']['p90'], '.1f'):>8} {_fmt(r['length_vs_straight']['median'], '.3f'):>9} "
                f"{_fmt(r['length_vs_grid']['median'], '.3f'):>9} {within:>7} "
                f"{_fmt(r['clearance_m']['min'], '.3f'):>8}"
            )
        if "astro_query_loop" in s:
            q = s["astro_query_loop"]
            print(
                f"{'':>4} ASTRO with the query loop: success {q['success_rate']:.2f}, median "
                f"{q['solve_ms']['median']:.1f} ms, p90 {q['solve_ms']['p90']:.1f} ms, "
                f"{q['rounds']['median']:.0f} rounds, fetched {q['fetched_fraction']['median']:.0%}"
                f" of the field, median len/grid {_fmt(q['length_vs_grid']['median'], '.3f')}"
            )
        if "astro" in s and "rrt_star_first" in s and s["rrt_star_first"]["solve_ms"]["median"]:
            ratio = s["astro"]["solve_ms"]["median"] / s["rrt_star_first"]["solve_ms"]["median"]
            print(f"{'':>4} median solve time ASTRO / RRT* first solution: {ratio:.3f}")
    for run_dir, r in results.get("cans_maps", {}).items():
        print(
            f"CANS map {run_dir}: {r['obstacles']} obstacles ({r['prisms']} prisms), "
            f"{r['poses_inside']} of {r['poses']} camera poses inside an obstacle "
            f"(least clearance {_fmt(r['pose_clearance_m'], '.3f')} m); {r['pairs']} pose "
            f"pairs: success {_fmt(r['success_rate'], '.2f')}, median "
            f"{_fmt(r['solve_ms']['median'], '.1f')} ms, p90 {_fmt(r['solve_ms']['p90'], '.1f')} "
            f"ms, max {_fmt(r['solve_ms']['max'], '.1f')} ms, min clearance "
            f"{_fmt(r['clearance_m']['min'], '.3f')} m"
        )
    if not args.no_plot:
        print(f"plot: {args.plot}")
    return 0
