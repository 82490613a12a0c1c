"""``cans mission --check FILE [--map MAP]``: validate a mission file, against a map if given."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``mission`` command."""
    p = sub.add_parser("mission", help="check a mission file (docs/mission.md)")
    p.add_argument("--check", required=True, metavar="FILE", help="the mission file (TOML)")
    p.add_argument(
        "--map",
        metavar="MAP",
        help="also check against a map (map.json or map.sqlite of a run): goals inside "
        "obstacles, kinds the map lacks",
    )
    p.set_defaults(func=_check)


def _check(args: argparse.Namespace) -> int:
    from cans.config.mission import load_mission
    from cans.planning.mission import MapSnapshot, check_mission

    mf = load_mission(args.check)  # a ConfigError is one line and exit code 2
    snap = None
    if args.map:
        from cans.planning.mapfile import load_map

        obstacles = load_map(args.map)
        snap = MapSnapshot(tuple(obstacles))
    problems = check_mission(mf, snap)
    out = {
        "file": args.check,
        "tasks": [t.type for t in mf.task],
        "order": mf.mission.order,
        "problems": problems,
        "ok": not problems,
    }
    print(json.dumps(out, indent=1))
    return 0 if not problems else 1
