"""``cans plan``: plan an ASTRO trajectory through a saved map (thesis section V.B, Fig. V.9)."""

from __future__ import annotations

import argparse

from cans.agents.cli import add_config_options, config_from_args
from cans.config.errors import InputError

#: Exit code when the planner ran but found no collision-free trajectory (files still written).
EXIT_NO_PATH = 3


def _point(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z numbers, got {text!r}") from None
    if len(values) not in (3, 6):
        raise argparse.ArgumentTypeError(
            f"expected x,y,z (or x,y,z,vx,vy,vz), got {len(values)} values in {text!r}"
        )
    return values


def _open_store(path: str):
    """The kvdb store of a ``map.sqlite`` written by CANS, or None (JSON, foreign SQLite)."""
    from cans.config.errors import CansError
    from cans.kvdb import Store
    from cans.kvdb.persist import is_store_file

    if not is_store_file(path):
        return None
    try:
        store = Store.open(path)
    except CansError:
        return None  # not a store this version reads: load_map's rows are used instead
    from cans.planning.query import StoreSource

    if not all(n in store.metrics for n in StoreSource.NAMES):
        store.close()
        return None
    return store


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``plan`` command."""
    p = sub.add_parser(
        "plan",
        help="plan a trajectory through a map (map.json or map.sqlite)",
        description="Plan a minimum-energy ASTRO trajectory from START to GOAL through the "
        "ellipsoids and prisms of a map, fetching obstacles in a prism around the path and "
        "replanning until the set stops changing. Exit code 0 on success, 3 when no "
        "collision-free trajectory was found (traj.json still written), 2 on bad input.",
    )
    p.add_argument("--map", required=True, metavar="FILE", help="map.json or map.sqlite")
    p.add_argument(
        "--start",
        required=True,
        type=_point,
        metavar="X,Y,Z",
        help="start, metres (write --start=-1,2,3 when it begins with a minus sign)",
    )
    p.add_argument("--goal", required=True, type=_point, metavar="X,Y,Z", help="goal, metres")
    p.add_argument(
        "--samples",
        type=int,
        default=None,
        metavar="N",
        help="samples in traj.json (default: planning.samples, 200)",
    )
    p.add_argument("--out", metavar="FILE", help="write the trajectory as JSON here")
    p.add_argument("--plot", metavar="FILE.png", help="save a 3-D and a top view")
    p.add_argument(
        "--all-obstacles",
        action="store_true",
        help="plan with every obstacle of the map at once instead of the query loop",
    )
    add_config_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``cans plan``; print a one-line summary (and write the requested files)."""
    import json
    from pathlib import Path

    from cans.planning import StoreSource, brute_force_source, load_map, plan, plan_with_queries

    cfg = config_from_args(args).planning
    if args.samples is None:
        args.samples = cfg.samples
    if args.samples < 2:
        raise InputError(f"--samples: expected at least 2, got {args.samples}")
    obstacles = load_map(args.map)
    store = None if args.all_obstacles else _open_store(args.map)
    try:
        if args.all_obstacles:
            traj = plan(args.start, args.goal, obstacles, cfg)
            used, rounds, queries, solve_ms = obstacles, 1, 0, traj.solve_ms
            source_name = "all obstacles"
        else:
            if store is not None:
                source, source_name = StoreSource(store), "kvdb store search"
            else:
                source, source_name = brute_force_source(obstacles), "in-memory scan"
            res = plan_with_queries(args.start, args.goal, source, cfg)
            traj, used, rounds, queries = res.trajectory, res.obstacles, res.rounds, res.queries
            solve_ms = res.solve_ms
    finally:
        if store is not None:
            store.close()
    doc = traj.to_dict(args.samples)
    doc["solve_ms"] = solve_ms
    doc.update({"rounds": rounds, "queries": queries, "obstacles_used": len(used)})
    doc["obstacles_in_map"] = len(obstacles)
    doc["source"] = source_name
    if args.out:
        Path(args.out).write_text(json.dumps(doc) + "\n", encoding="utf-8")
    if args.plot:
        from cans.planning.plot import plot_trajectory

        _, pos, _, _ = traj.sample(max(args.samples, 200))
        plot_trajectory(
            args.plot,
            pos,
            obstacles,
            highlight=used,
            title=f"ASTRO: {'success' if traj.success else 'FAILED'}, "
            f"{len(used)}/{len(obstacles)} obstacles fetched",
        )
    clear = "n/a" if doc["clearance"] is None else f"{doc['clearance']:.3f} m"
    print(
        f"{'success' if traj.success else 'failure'}: {traj.reason}; cost {traj.cost:.4f} m^2/s, "
        f"clearance {clear}, {traj.iterations} iterations, {rounds} rounds, {queries} queries, "
        f"{len(used)}/{len(obstacles)} obstacles ({source_name}), {solve_ms:.1f} ms"
    )
    return 0 if traj.success else EXIT_NO_PATH
