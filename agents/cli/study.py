"""``cans study segmentation SRC``: the thesis's segmentation trade study (section III.C).

Runs :func:`cans.imaging.evaluation.study.run_study` on the first ``--frames`` frames of a source with
ground-truth labels (the synthetic source has them) and prints Tables III.3–III.5 as one table;
writes ``study.csv`` (one row per method and GIS variant) and ``study.png`` (bar charts after
Figures III.12, III.13 and III.15) into ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

_SRC_HELP = "a source with ground-truth labels, e.g. synthetic[:SEED]"

#: Columns of study.csv, in order.
CSV_COLUMNS = (
    "method",
    "gis",
    "frames",
    "segment_ms_mean",
    "segment_ms_std",
    "total_ms_mean",
    "total_ms_std",
    "segments_mean",
    "ellipsoids_mean",
    "views",
    "repeat_pct",
    "repeat_whole_pct",
    "whole_pct",
    "partial_pct",
    "none_pct",
    "objects_found",
    "objects_qualifying",
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``study`` command (one study so far: ``segmentation``)."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("study", help="trade studies of the thesis on ground-truth sources")
    ssub = p.add_subparsers(dest="study", metavar="NAME", required=True)
    s = ssub.add_parser(
        "segmentation",
        help="segmentation methods with and without GIS: time, repeatability, whole segments",
    )
    s.add_argument("src", metavar="SRC", help=_SRC_HELP)
    s.add_argument("--frames", type=int, default=8, metavar="N", help="frames (default 8)")
    s.add_argument(
        "--out", default="study_segmentation", metavar="DIR", help="folder for study.csv/png"
    )
    s.add_argument(
        "--methods",
        default="graph,kmeans,watershed,olt",
        metavar="LIST",
        help="comma-separated methods (default all four)",
    )
    s.add_argument(
        "--downscale",
        type=int,
        default=1,
        metavar="N",
        help="keep every N-th row and column (pixel-count predicates are NOT rescaled)",
    )
    add_config_options(s)
    s.set_defaults(func=run)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The printed table: one line per variant."""

    def pct(x: float) -> str:
        return "    -" if not math.isfinite(x) else f"{x:5.1f}"

    head = (
        f"{'method':<10} {'GIS':<6} {'seg ms':>9} {'± std':>8} {'total ms':>9} {'± std':>8} "
        f"{'segs':>6} {'views':>5} {'repeat%':>7} {'whole%':>6} {'part%':>6} {'none%':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['method']:<10} {r['gis']:<6} {r['segment_ms_mean']:9.1f} "
            f"{r['segment_ms_std']:8.1f} {r['total_ms_mean']:9.1f} {r['total_ms_std']:8.1f} "
            f"{r['segments_mean']:6.0f} {r['views']:5d} {pct(r['repeat_pct']):>7} "
            f"{pct(r['whole_pct']):>6} {pct(r['partial_pct']):>6} {pct(r['none_pct']):>6}"
        )
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """study.csv: :data:`CSV_COLUMNS`, numbers with 4 decimals, empty for undefined values."""
    import csv

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "" if not math.isfinite(v) else f"{v:.4f}"
        return str(v)

    with open(path, "w", newline="", encoding="ascii") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([cell(r[c]) for c in CSV_COLUMNS])


def plot(path: Path, rows: list[dict[str, Any]], title: str) -> None:
    """study.png: time (log scale, ±1 std), repeat likelihood, whole/partial/none."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = list(dict.fromkeys(r["method"] for r in rows))
    x = np.arange(len(methods))
    width = 0.38

    def get(gis: str, key: str) -> np.ndarray:
        by = {r["method"]: r for r in rows if r["gis"] == gis}
        return np.array([by[m][key] if m in by else np.nan for m in methods], dtype=float)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    for off, gis, colour in ((-width / 2, "GIS", "tab:blue"), (width / 2, "NO GIS", "tab:red")):
        ax.bar(x + off, get(gis, "segment_ms_mean"), width, yerr=get(gis, "segment_ms_std"),
               color=colour, label=gis, capsize=3)  # fmt: skip
    ax.set_yscale("log")
    ax.set_ylabel("segmentation time per frame, ms")
    ax.set_title("Speed (cf. Fig. III.12)")
    ax = axes[1]
    for off, gis, colour in ((-width / 2, "GIS", "tab:blue"), (width / 2, "NO GIS", "tab:red")):
        ax.bar(x + off, np.nan_to_num(get(gis, "repeat_pct")), width, color=colour, label=gis)
    ax.set_ylim(0, 100)
    ax.set_ylabel("likelihood of repeated object, %")
    ax.set_title("Repeatability (cf. Fig. III.13)")
    ax = axes[2]
    labels = [f"{m}\n{g}" for m in methods for g in ("GIS", "NO GIS")]
    xx = np.arange(len(labels))
    bottom = np.zeros(len(labels))
    for key, colour in (("whole_pct", "tab:green"), ("partial_pct", "tab:orange"),
                        ("none_pct", "tab:gray")):  # fmt: skip
        vals = np.nan_to_num(
            np.array([v for m in methods for v in (get("GIS", key)[methods.index(m)],
                                                   get("NO GIS", key)[methods.index(m)])])
        )  # fmt: skip
        ax.bar(xx, vals, 0.7, bottom=bottom, color=colour, label=key.replace("_pct", ""))
        bottom += vals
    ax.set_xticks(xx, labels, fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_ylabel("qualifying object views, %")
    ax.set_title("Whole segmentation (cf. Fig. III.15)")
    ax.legend(fontsize=8, loc="lower right")
    for a in axes[:2]:
        a.set_xticks(x, methods)
        a.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Read the frames, run the study, print and save the results."""
    from tqdm import tqdm

    from cans.agents.cli import config_from_args
    from cans.config import InputError
    from cans.imaging.evaluation.study import downscale_frame, run_study, study_variants
    from cans.imaging.sources import open_source

    if args.frames < 1:
        raise InputError(f"--frames: expected a positive number of frames, got {args.frames}")
    if args.downscale < 1:
        raise InputError(f"--downscale: expected a positive integer, got {args.downscale}")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    cfg = config_from_args(args)
    study_variants(cfg, methods)  # validate before reading frames
    frames = []
    with open_source(args.src, cfg, frames=args.frames) as source:
        scene = getattr(source, "scene", None)
        objects = getattr(scene, "objects", None)
        for frame in source:
            if frame.labels_gt is None:
                raise InputError(
                    f"SRC {args.src}: frame {frame.index} has no ground-truth labels; the "
                    "segmentation study needs a labelled source such as synthetic[:SEED]"
                )
            frames.append(downscale_frame(frame, args.downscale))
    if not frames:
        raise InputError(f"SRC {args.src}: no frames")
    n_var = 2 * len(methods)
    bar = tqdm(
        total=n_var * len(frames),
        desc="study",
        unit="frame",
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
    )
    with bar:
        rows = run_study(
            frames,
            objects=objects,
            config=cfg,
            methods=methods,
            progress=lambda m, g, k: bar.update(1),
        )
    records = [r.as_dict() for r in rows]
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "study.csv", records)
    h, w = frames[0].depth_m.shape
    plot(out / "study.png", records, f"{args.src}: {len(frames)} frames, {w}x{h}")
    print(format_table(records))
    print(f"-> {out / 'study.csv'}, {out / 'study.png'}")
    return 0
