"""``cans run``: the whole system over a source, in lockstep (default) or realtime."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``run`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("run", help="run the whole system over a source and write a run folder")
    p.add_argument(
        "--source",
        required=True,
        metavar="SRC",
        help="tum:PATH | oni:FILE | openni[:URI] | mat:FILE | bag:FILE | synthetic[:SEED]",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="run folder")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--frames", type=int, metavar="N", help="process at most N frames")
    p.add_argument("--dump-features", action="store_true", help="also write features.jsonl")
    p.add_argument("--resume", action="store_true", help="continue from the map in DIR")
    p.add_argument("--force", action="store_true", help="replace the outputs in DIR")
    p.add_argument("--rate", choices=("1", "max"), default="1", help="realtime replay rate")
    p.add_argument(
        "--read-ahead",
        type=int,
        default=2,
        metavar="N",
        help="lockstep: frames the imaging thread may run ahead of the agents (0: none; the "
        "outputs do not depend on it)",
    )
    p.add_argument(
        "--mission",
        metavar="FILE",
        help="carry out a mission file (docs/mission.md); with synthetic[:SEED] the camera "
        "follows the plans (lockstep only)",
    )
    p.add_argument(
        "--viz",
        metavar="TARGET",
        help="rerun viewer (extra: viz): spawn, save:FILE.rrd or connect[:HOST:PORT]; realtime: "
        "the viz agent logs the live run at its own rate; lockstep: the finished run is logged",
    )
    add_config_options(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from cans.agents.cli import config_from_args

    if args.viz:
        from cans.agents.nodes.viz import import_rerun, parse_viz_target

        parse_viz_target(args.viz)
        import_rerun()  # says how to install the extra before anything runs
        if args.mode == "realtime":
            args.overrides = [
                *args.overrides,
                "launch.agents.viz.enabled=true",
                f"launch.viz.target={args.viz}",
            ]
    cfg = config_from_args(args)
    mission = None
    if getattr(args, "mission", None):
        from cans.config.mission import load_mission

        mission = load_mission(args.mission)  # before DIR is touched
    if args.mode == "realtime":
        from cans.agents.runtime.run_folder import prepare_run_dir
        from cans.agents.runtime.supervisor import check_agent_endpoints, run_realtime
        from cans.config import DataError
        from cans.imaging.sources import parse_src

        # the sensor agent opens the source in its own process: check SRC before DIR is touched
        spec = parse_src(args.source)
        path = spec.arg
        if spec.scheme == "bag":
            from cans.imaging.sources.bag import parse_bag_arg

            path = str(parse_bag_arg(spec.arg or "")[0])
        if spec.scheme in ("tum", "oni", "mat", "bag") and not Path(path).exists():
            raise DataError(f"--source {args.source!r}: {path!r} does not exist")
        if mission is not None:
            from cans.agents.runtime.supervisor import with_mission_agent

            cfg = with_mission_agent(cfg, mission)
        check_agent_endpoints(cfg.launch)  # before --force removes anything
        out = prepare_run_dir(args.out, resume=args.resume, force=args.force)
        if mission is not None:  # the agents read it from the run folder
            shutil.copyfile(args.mission, Path(out) / "mission.toml")
        code = run_realtime(cfg, args.source, args.out, args.rate, frames=args.frames)
        if mission is not None:
            summary = Path(out) / "summary.json"
            if summary.is_file():
                _print_mission(json.loads(summary.read_text(encoding="utf-8")))
        return code
    from cans.agents.runtime.lockstep import run_lockstep

    s = run_lockstep(
        args.source,
        args.out,
        cfg,
        frames=args.frames,
        dump_features=args.dump_features,
        resume=args.resume,
        force=args.force,
        read_ahead=args.read_ahead,
        mission=mission,
    )
    if mission is not None:
        _print_mission(s)
    else:
        print(json.dumps({k: s[k] for k in BRIEF}, indent=1, sort_keys=True))
    if args.viz:
        from cans.agents.nodes.viz import flush_recording, log_run_folder, open_recording

        rec = open_recording(args.viz)
        log_run_folder(rec, args.out, image_every=10, config=cfg)
        flush_recording(rec, args.viz)
    return 0


#: The summary keys ``cans run`` prints.
BRIEF = ("frames", "wall_s", "fps", "features")


def _print_mission(s: dict) -> None:
    """The brief summary of a mission run, either runtime: the mission's final state and, on
    the synthetic world, the robot's collisions and distance."""
    brief = {k: s.get(k) for k in BRIEF}
    st = s.get("mission", {}).get("status", {})
    brief["mission"] = {"state": st.get("state"), "reason": st.get("reason")}
    if "active" in s:
        brief["active"] = {k: s["active"].get(k) for k in ("collisions", "distance_m")}
    print(json.dumps(brief, indent=1, sort_keys=True))
