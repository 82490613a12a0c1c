"""Association precision and recall with and without the GIS metrics, on synthetic labels.

Runs :func:`cans.slam.association_eval.evaluate_association` for each seed and pose error with
three store metric sets on the same features: without the GIS metrics; with them at the
database uncertainty of the configuration (``kvdb.gis_uncertainty``, Table V.1: 130); with them
at ``--gis-sigma`` (default: the median view-to-view spread of an object's GIS means measured
on synthetic:0, see docs/slam.md).
"""

from __future__ import annotations

import argparse
import json

#: cans bench adds the shared --config / --set options.
USES_CONFIG = True

#: Median view-to-view spread of an object's mean (synthetic:0, every 10th frame) of the four
#: GIS metrics of Table III.4, in their order in ``imaging.gis_metrics``.
WITHIN_OBJECT_SPREAD = (4.07, 1.205, 0.168, 0.461)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cans bench association``."""
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="synthetic seeds")
    parser.add_argument("--frames", type=int, default=300, help="frames of each run")
    parser.add_argument("--step", type=int, default=2, help="use every step-th frame")
    parser.add_argument(
        "--pose-errors",
        type=float,
        nargs="+",
        default=[0.0, 0.03, 0.06],
        help="sigma of the random pose translation error, metres (also the search sigma; "
        "0 uses --pose-sigma)",
    )
    parser.add_argument(
        "--pose-sigma", type=float, default=0.01, help="search sigma with no pose error, metres"
    )
    parser.add_argument(
        "--gis-sigma",
        type=float,
        nargs="+",
        default=None,
        help="database uncertainty of each GIS metric of the third set (default: the "
        "view-to-view spread of docs/slam.md)",
    )


def main(args: argparse.Namespace) -> int:
    """Run ``cans bench association``."""
    from cans.config import load_config
    from cans.config.errors import InputError
    from cans.slam.association_eval import evaluate_association

    cfg = load_config(getattr(args, "config", None), getattr(args, "overrides", []))
    gis = list(cfg.imaging.gis_metrics)
    base = [m for m in cfg.kvdb.metrics if m not in gis]
    sig = args.gis_sigma if args.gis_sigma is not None else list(WITHIN_OBJECT_SPREAD)
    if len(sig) != len(gis):
        raise InputError(f"--gis-sigma: expected {len(gis)} values (one per {gis}), got {sig}")
    unc = {**cfg.kvdb.uncertainty, **dict(zip(gis, sig, strict=True))}
    sets = {"no_gis": base, "gis_config": base + gis, "gis_sigma": base + gis}
    over = {"gis_sigma": {"uncertainty": unc}}
    runs = []
    for seed in args.seeds:
        for err in args.pose_errors:
            r = evaluate_association(
                seed, sets, frames=args.frames, step=args.step, config=cfg,
                kvdb_overrides=over, pose_sigma_m=err if err > 0 else args.pose_sigma,
                pose_error_m=err,
            )  # fmt: skip
            runs.append({"seed": seed, "pose_error_m": err, "results": r})
    out = {"gis_metrics": gis, "gis_sigma": sig, "runs": runs}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"association against synthetic labels; GIS sigma of the third set: {sig}")
    print(f"{'seed':>4} {'pose err':>8} {'set':<11} {'precision':>9} {'recall':>7} {'feat/obj':>8}")
    for run in runs:
        for name, r in run["results"].items():
            print(
                f"{run['seed']:>4} {run['pose_error_m']:>8.3f} {name:<11} {r['precision']:>9.4f} "
                f"{r['recall']:>7.4f} {r['features_per_object']:>8.2f}"
            )
    return 0
