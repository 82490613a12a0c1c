"""``cans imaging SRC --out DIR``: run the image-processing module alone on a source.

Writes into DIR:

- ``features.jsonl``: one line per frame (:func:`cans.imaging.io.features_line`), features in
  the camera optical frame, metres; identical input gives identical bytes;
- ``timing.csv``: ``frame,stage,ms`` with the stages ``channels``, ``segment``, ``extract`` and a
  ``total`` row per frame;
- with ``--labels``: ``labels/NNNNNN.png``, 16-bit label maps holding ``label + 1``
  (0 = unlabelled), NNNNNN the frame index.

A DIR that exists and is not empty is refused unless ``--force`` (which overwrites these files).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

_SRC_HELP = "tum:PATH | oni:FILE | openni[:URI] | mat:FILE | synthetic[:SEED]"


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``imaging`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser(
        "imaging", help="run the image-processing module alone: features, timing, label maps"
    )
    p.add_argument("src", metavar="SRC", help=_SRC_HELP)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--frames", type=int, metavar="N", help="process at most N frames")
    p.add_argument("--labels", action="store_true", help="also write label-map PNGs")
    p.add_argument("--force", action="store_true", help="write into a non-empty DIR")
    add_config_options(p)
    p.set_defaults(func=run)


def prepare_out_dir(out: str | Path, force: bool) -> Path:
    """Create ``out`` (refusing a non-empty folder unless ``force``) and return it."""
    from cans.config import InputError

    path = Path(out)
    if path.exists() and not path.is_dir():
        raise InputError(f"--out {path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise InputError(f"--out {path}: folder is not empty (use --force to overwrite)")
    path.mkdir(parents=True, exist_ok=True)
    return path


def run(args: argparse.Namespace) -> int:
    """Process the frames of ``args.src`` and write the files of the module docstring."""
    import numpy as np
    from tqdm import tqdm

    from cans.agents.cli import config_from_args
    from cans.config import InputError
    from cans.imaging.io import TIMING_HEADER, features_line, timing_rows, write_label_png
    from cans.imaging.pipeline import ImagingPipeline
    from cans.imaging.sources import open_source

    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames: expected a positive number of frames, got {args.frames}")
    cfg = config_from_args(args)
    out = prepare_out_dir(args.out, args.force)
    label_dir = out / "labels"
    if args.labels:
        label_dir.mkdir(exist_ok=True)
        for old in label_dir.glob("*.png"):
            old.unlink()
    pipeline = ImagingPipeline(cfg)
    n_frames = n_ell = n_prism = 0
    totals: list[float] = []
    with open_source(args.src, cfg, frames=args.frames) as source:
        try:
            total = len(source)
        except TypeError:
            total = None
        bar = tqdm(
            total=total,
            desc="imaging",
            unit="frame",
            file=sys.stderr,
            disable=not sys.stderr.isatty(),
        )
        with (
            open(out / "features.jsonl", "w", encoding="ascii", newline="\n") as fj,
            open(out / "timing.csv", "w", encoding="ascii", newline="\n") as ft,
            bar,
        ):
            ft.write(TIMING_HEADER + "\n")
            for frame in source:
                res = pipeline.process(frame)
                fj.write(features_line(frame.stamp_s, res.features))
                for row in timing_rows(frame.index, res.timings_ms):
                    ft.write(row + "\n")
                if args.labels:
                    write_label_png(label_dir / f"{frame.index:06d}.png", res.labels)
                n_frames += 1
                n_ell += sum(f.kind == "ellipsoid" for f in res.features)
                n_prism += sum(f.kind == "prism" for f in res.features)
                totals.append(res.timings_ms["total"])
                bar.update(1)
    med = float(np.median(totals)) if totals else float("nan")
    print(
        f"{n_frames} frames, {n_ell} ellipsoids, {n_prism} prisms, median {med:.1f} ms/frame "
        f"-> {out}"
    )
    return 0
