"""``cans demo``: the embedded default — synthetic scene, whole system, evaluation, figures."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("demo", help="run the whole system on the synthetic scene, with figures")
    p.add_argument("--out", default="cans-demo", metavar="DIR", help="output folder (replaced)")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    p.add_argument("--frames", type=int, default=300, help="frames per lap (300 = one loop)")
    p.add_argument(
        "--laps",
        type=int,
        default=1,
        help="loops around the room (>1: with loop closure, its closures in the top view)",
    )
    p.add_argument(
        "--mission",
        nargs="?",
        const="",
        metavar="FILE",
        help="the closed loop instead: the camera carries out a mission (default: explore the "
        "room, then return) and mission_topview.png shows it (docs/mission.md)",
    )
    add_config_options(p)
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from cans.agents.cli import config_from_args
    from cans.config import InputError

    if args.frames < 3:
        raise InputError(
            f"--frames: expected at least 3 (the evaluation aligns 3 poses or more), got {args.frames}"
        )
    if args.mission is not None:
        from cans.agents.cli.demo_mission import run_mission_demo
        from cans.config.mission import load_mission

        mf = load_mission(args.mission) if args.mission else None
        res = run_mission_demo(args.out, seed=args.seed, mission=mf, config=config_from_args(args))
        print(json.dumps(res, indent=1, sort_keys=True))
        print(f"figure and run files in {args.out}/")
        return 0
    from cans.agents.cli.demo_run import run_demo

    res = run_demo(args.out, seed=args.seed, frames=args.frames, laps=args.laps,
                   config=config_from_args(args))  # fmt: skip
    print(json.dumps(res, indent=1, sort_keys=True))
    print(f"figures and run files in {args.out}/")
    return 0
