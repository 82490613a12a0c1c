"""``cans view RUN_DIR``: a finished run in the rerun viewer (optional extra ``viz``)."""

from __future__ import annotations

import argparse

VIZ_HELP = (
    "spawn[:PORT] (a local viewer), save:FILE.rrd (a recording to open later with 'rerun FILE.rrd') "
    "or connect[:HOST:PORT] (a running viewer, default 127.0.0.1:9876)"
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``view`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("view", help="show a finished run in the rerun viewer (extra: viz)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a cans run folder")
    p.add_argument("--viz", default="spawn", metavar="TARGET", help=VIZ_HELP + "; default spawn")
    p.add_argument(
        "--gt",
        metavar="GT",
        help="ground truth as for cans eval (TUM file or folder, tum:PATH, synthetic[:SEED]); "
        "default: RUN_DIR/groundtruth.txt when present",
    )
    p.add_argument(
        "--images",
        type=int,
        default=10,
        metavar="N",
        help="colour and depth of every N-th frame, re-read from the run's source "
        "(summary.json); 0: none (default 10)",
    )
    p.add_argument("--labels", action="store_true", help="with --images: also the segment labels")
    add_config_options(p)
    p.set_defaults(func=_view)


def _view(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cans.agents.cli import config_from_args
    from cans.agents.nodes.viz import (
        flush_recording,
        import_rerun,
        log_run_folder,
        open_recording,
        parse_viz_target,
    )
    from cans.config import DataError, InputError

    parse_viz_target(args.viz)  # a malformed target before anything is read
    if args.images < 0:
        raise InputError(f"--images: expected N >= 0, got {args.images}")
    import_rerun()
    run = Path(args.run_dir)
    if not (run / "trajectory.tum").is_file():
        raise DataError(f"{run}: no trajectory.tum; expected a cans run folder")
    gt = None
    if args.gt:
        from cans.agents.cli.eval import _ground_truth
        from cans.slam.evaluation import read_tum_trajectory

        gt = _ground_truth(args.gt, read_tum_trajectory(run / "trajectory.tum"), args)
    rec = open_recording(args.viz, recording_id=run.resolve().name)
    got = log_run_folder(
        rec, run, gt, image_every=args.images, labels=args.labels, config=config_from_args(args)
    )
    flush_recording(rec, args.viz)
    print(
        f"{args.viz}: {got['poses']} poses, {got['ellipsoids']} ellipsoids, {got['prisms']} "
        f"prisms, {got['areas']} areas, {got['merges']} merges, {got['loop_closures']} loop "
        f"closures, {got['timing_frames']} frames of timing, "
        f"{got['images']} frames of images"
        + (f", ground truth ({got['ground_truth']} poses)" if got["ground_truth"] else "")
    )
    return 0
