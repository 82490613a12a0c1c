"""``cans launch``: the supervisor of the realtime runtime (or ``--check`` the manifest)."""

from __future__ import annotations

import argparse
import sys

from cans.agents.cli import add_config_options, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``launch`` command."""
    p = sub.add_parser(
        "launch",
        help="start the agents as processes over Zenoh and supervise them (or --check)",
        description="Start every enabled agent of the launch manifest ([launch] in the "
        "configuration) as its own process, watch them through Zenoh liveliness, restart them "
        "per policy and stop them in order on SIGINT/SIGTERM or at the end of a recorded "
        "source. An existing run folder is refused unless --resume or --force. With "
        "--check, only validate the manifest: exit 0 when valid, 2 otherwise.",
    )
    p.add_argument("--check", action="store_true", help="validate the manifest and exit")
    p.add_argument("--source", metavar="SRC", help="the sensor's source (tum:PATH, synthetic...)")
    p.add_argument("--out", metavar="DIR", help="run folder (default runs/<run id>)")
    p.add_argument(
        "--rate", choices=["1", "max"], default="1", help="replay rate of a recorded source"
    )
    p.add_argument("--run-id", help="run id (letters, digits, '-'; default: time and random)")
    p.add_argument("--frames", type=int, metavar="N", help="the sensor reads at most N frames")
    p.add_argument("--resume", action="store_true", help="continue from the map in DIR")
    p.add_argument("--force", action="store_true", help="replace the outputs in DIR")
    add_config_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``cans launch``."""
    from cans.agents.runtime.manifest import check_manifest

    config = config_from_args(args)
    report = check_manifest(config.launch)
    if args.check:
        for e in report.errors:
            print(f"error: {e}")
        for n in report.notes:
            print(n)
        print("launch manifest: " + ("valid" if report.ok else f"{len(report.errors)} problems"))
        return 0 if report.ok else 2
    if not report.ok:
        for e in report.errors:
            print(f"cans launch: error: {e}", file=sys.stderr)
        return 2
    from pathlib import Path

    from cans.agents.runtime.run_folder import prepare_run_dir
    from cans.agents.runtime.supervisor import check_agent_endpoints, new_run_id, run_realtime

    run_id = args.run_id or new_run_id()
    out = Path(args.out) if args.out else Path("runs") / run_id
    # as cans run: an existing folder is refused unless --resume or --force (its
    # trajectory.tum would otherwise be appended to)
    check_agent_endpoints(config.launch)  # before --force removes anything
    prepare_run_dir(out, resume=args.resume, force=args.force)
    print(f"cans launch: run {run_id} in {out}; Zenoh on {config.launch.zenoh.listen}", flush=True)
    return run_realtime(config, args.source, out, args.rate, run_id=run_id, frames=args.frames)
