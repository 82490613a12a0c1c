"""``cans sources inspect|export``: summarise an RGB-D source (and time its reading against
the imaging pipeline with ``--bench``), or write it as a TUM folder or a ROS bag."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

#: Keys of ``cans sources inspect --json`` (no wall-clock values: identical input, identical output).
INSPECT_KEYS = (
    "frames",
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "t_start",
    "t_end",
    "valid_depth_pct",
    "has_ground_truth",
)

_SRC_HELP = (
    "tum:PATH | oni:FILE | openni[:URI] | mat:FILE | bag:FILE[?rgb=T&depth=T&info=T&imu=T] | "
    "synthetic[:SEED]"
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sources`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("sources", help="inspect RGB-D sources or export them as TUM folders")
    ssub = p.add_subparsers(dest="sources_command", metavar="ACTION", required=True)

    ins = ssub.add_parser("inspect", help="read a source and summarise it")
    ins.add_argument("src", metavar="SRC", help=_SRC_HELP)
    ins.add_argument("--frames", type=int, metavar="N", help="read at most N frames")
    ins.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ins.add_argument(
        "--contact-sheet", metavar="FILE.png", help="write colour and depth of a few frames"
    )
    ins.add_argument("--skip-bad", action="store_true", help="skip and count unreadable frames")
    ins.add_argument(
        "--bench",
        action="store_true",
        help="also time the reading (frames/s, decoding included) against the imaging "
        "pipeline on a few of the same frames",
    )
    add_config_options(ins)
    ins.set_defaults(func=_inspect)

    exp = ssub.add_parser("export", help="write a source as a TUM RGB-D folder or a ROS bag")
    exp.add_argument("src", metavar="SRC", help=_SRC_HELP)
    exp.add_argument("--frames", type=int, metavar="N", help="write at most N frames")
    exp.add_argument(
        "--out",
        required=True,
        metavar="DIR|FILE.bag",
        help="output folder (tum; bag: ROS 2 bag folder) or FILE.bag (bag: ROS 1)",
    )
    exp.add_argument("--format", choices=("tum", "bag"), default="tum", help="default: tum")
    exp.add_argument(
        "--storage",
        choices=("mcap", "sqlite3"),
        default="mcap",
        help="bag: storage of a ROS 2 bag (default mcap)",
    )
    exp.add_argument(
        "--compression",
        choices=("none", "png", "jpeg"),
        default="none",
        help="bag: colour as raw Image (none) or CompressedImage; compressed colour comes "
        "with compressedDepth depth",
    )
    exp.add_argument(
        "--depth-encoding",
        choices=("32FC1", "16UC1"),
        default="32FC1",
        help="bag: depth in metres (32FC1, TUM's bags) or millimetres (16UC1)",
    )
    exp.add_argument("--skip-bad", action="store_true", help="skip and count unreadable frames")
    add_config_options(exp)
    exp.set_defaults(func=_export)


def _config(args: argparse.Namespace):
    from cans.agents.cli import config_from_args

    if getattr(args, "skip_bad", False):
        args.overrides = [*args.overrides, "imaging.sources.skip_bad=true"]
    return config_from_args(args)


def _check_frames(frames: int | None) -> None:
    from cans.config import InputError

    if frames is not None and frames < 1:
        raise InputError(f"--frames: expected a positive number of frames, got {frames}")


def _progress(source: Any, desc: str):
    from tqdm import tqdm

    try:
        total = len(source)
    except TypeError:
        total = None
    return tqdm(
        total=total, desc=desc, unit="frame", file=sys.stderr, disable=not sys.stderr.isatty()
    )


def _thumbnail(frame: Any, width: int = 320) -> tuple[Any, Any]:
    """Downscaled colour (uint8 RGB) and depth (float32 m) of one frame."""
    import cv2

    h, w = frame.depth_m.shape
    size = (width, max(1, round(h * width / w)))
    rgb = cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA)
    depth = cv2.resize(frame.depth_m, size, interpolation=cv2.INTER_NEAREST)
    return rgb, depth


def write_contact_sheet(path: str, thumbs: list[tuple[int, float, Any, Any]]) -> None:
    """Write rows of (colour | depth) thumbnails to an image file.

    Parameters
    ----------
    path : str
        Output image (PNG recommended).
    thumbs : list of (index, stamp_s, rgb, depth_m)
        One row each; depth is colour-mapped (turbo) over the sheet's valid range, invalid
        pixels black.

    Raises
    ------
    DataError
        The file cannot be written.
    """
    import cv2
    import numpy as np

    from cans.config import DataError

    valid = [d[d > 0] for *_, d in thumbs]
    allv = np.concatenate(valid) if valid else np.zeros(0, np.float32)
    lo, hi = (
        (float(np.percentile(allv, 1)), float(np.percentile(allv, 99))) if allv.size else (0, 1)
    )
    hi = max(hi, lo + 1e-3)
    rows = []
    for index, stamp, rgb, depth in thumbs:
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        level = np.clip((depth - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
        cmap = cv2.applyColorMap(level, cv2.COLORMAP_TURBO)
        cmap[depth <= 0] = 0
        row = np.hstack([bgr, cmap])
        cv2.putText(
            row,
            f"#{index}  t={stamp:.3f} s",
            (6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        rows.append(row)
    sheet = np.vstack(rows)
    label = f"depth {lo:.2f}..{hi:.2f} m"
    cv2.putText(
        sheet,
        label,
        (sheet.shape[1] // 2 + 6, sheet.shape[0] - 8),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    try:
        ok = cv2.imwrite(str(path), sheet)
    except cv2.error as exc:
        raise DataError(f"{path}: cannot write the contact sheet: {exc}") from exc
    if not ok:
        raise DataError(f"{path}: cannot write the contact sheet (unknown image extension?)")


def inspect_source(source: Any, *, sheet_frames: int = 0) -> tuple[dict[str, Any], list]:
    """Read every frame of ``source``; return the summary and up to ``sheet_frames`` thumbnails."""
    import numpy as np

    n = 0
    t_start = t_end = None
    valid_sum = 0.0
    has_gt = False
    thumbs: list[tuple[int, float, Any, Any]] = []
    stride = 1
    bar = _progress(source, "reading")
    try:
        for frame in source:
            if t_start is None:
                t_start = frame.stamp_s
            t_end = frame.stamp_s
            valid_sum += frame.valid_depth_fraction
            has_gt = has_gt or frame.T_world_camera_gt is not None
            if sheet_frames and n % stride == 0:
                thumbs.append((frame.index, frame.stamp_s, *_thumbnail(frame)))
                if len(thumbs) > 2 * sheet_frames:  # bounded memory: keep every other, thin out
                    thumbs = thumbs[::2]
                    stride *= 2
            n += 1
            bar.update(1)
    finally:
        bar.close()
    intr = source.intrinsics
    summary = {
        "frames": n,
        "width": intr.width,
        "height": intr.height,
        "fx": intr.fx,
        "fy": intr.fy,
        "cx": intr.cx,
        "cy": intr.cy,
        "t_start": t_start,
        "t_end": t_end,
        "valid_depth_pct": round(100.0 * valid_sum / n, 3) if n else 0.0,
        "has_ground_truth": has_gt,
    }
    if sheet_frames and thumbs:
        pick = np.unique(np.linspace(0, len(thumbs) - 1, min(sheet_frames, len(thumbs))).round())
        thumbs = [thumbs[int(i)] for i in pick]
    return summary, thumbs


def _bag_topics(src: str) -> list[dict[str, Any]] | None:
    """The topics of a ``bag:`` source (None for other kinds), read before the source is opened
    so that they are shown even when the bag's topics need choosing."""
    from cans.imaging.sources import parse_src

    spec = parse_src(src)
    if spec.scheme != "bag":
        return None
    from cans.imaging.sources.bag import bag_topics, parse_bag_arg

    return bag_topics(parse_bag_arg(spec.arg or "")[0])


def _print_topics(topics: list[dict[str, Any]]) -> None:
    width = max([len(r["topic"]) for r in topics] + [5])
    tw = max([len(r["type"]) for r in topics] + [4])
    print(f"{'topic':<{width}}  {'type':<{tw}}  count")
    for r in topics:
        print(f"{r['topic']:<{width}}  {r['type']:<{tw}}  {r['count']}")


def bench_source(source: Any, config: Any, *, imaging_frames: int = 5) -> dict[str, Any]:
    """Time reading ``source`` (every frame decoded) and the imaging pipeline on a few of its
    frames, in the same run.

    The imaging pipeline is the slowest stage of a frame's path (``docs/architecture.md``), so
    ``ratio`` (read frames/s over imaging frames/s) bounds from below how many times faster than
    the whole pipeline the source delivers frames.

    Returns
    -------
    dict
        ``frames``, ``read_s``, ``read_fps``, ``imaging_frames``, ``imaging_ms_median``,
        ``imaging_fps``, ``ratio``.
    """
    import time

    import numpy as np

    from cans.imaging.pipeline import ImagingPipeline

    kept = []
    n = 0
    t0 = time.perf_counter()
    for frame in source:
        n += 1
        if len(kept) < imaging_frames + 1:
            kept.append(frame)
    read_s = time.perf_counter() - t0
    out: dict[str, Any] = {
        "frames": n,
        "read_s": round(read_s, 4),
        "read_fps": round(n / read_s, 2) if read_s > 0 else None,
    }
    ms = []
    if kept:
        pipe = ImagingPipeline(config)
        pipe.process(kept[0])  # numba compilation and caches, not timed
        for frame in kept[1:] or kept:
            t = time.perf_counter()
            pipe.process(frame)
            ms.append((time.perf_counter() - t) * 1e3)
    med = float(np.median(ms)) if ms else None
    out["imaging_frames"] = len(ms)
    out["imaging_ms_median"] = round(med, 2) if med else None
    out["imaging_fps"] = round(1e3 / med, 2) if med else None
    out["ratio"] = (
        round(out["read_fps"] / out["imaging_fps"], 2)
        if out["read_fps"] and out["imaging_fps"]
        else None
    )
    return out


def _inspect(args: argparse.Namespace) -> int:
    from cans.imaging.sources import open_source

    _check_frames(args.frames)
    cfg = _config(args)
    topics = _bag_topics(args.src)
    if topics is not None and not args.json:
        _print_topics(topics)
        print()
    if args.bench:
        with open_source(args.src, cfg, frames=args.frames) as source:
            try:
                len(source)
            except TypeError:
                from cans.config import InputError

                raise InputError(f"{args.src}: --bench on a live source needs --frames N") from None
            bench = bench_source(source, cfg)
        if args.json:
            print(json.dumps(bench))
            return 0
        print(f"source            {args.src}")
        print(
            f"read              {bench['frames']} frames in {bench['read_s']:.3f} s: "
            f"{bench['read_fps']} frames/s (decoded)"
        )
        print(
            f"imaging           {bench['imaging_ms_median']} ms per frame (median of "
            f"{bench['imaging_frames']}): {bench['imaging_fps']} frames/s"
        )
        print(f"read / imaging    {bench['ratio']}x")
        return 0
    with open_source(args.src, cfg, frames=args.frames) as source:
        summary, thumbs = inspect_source(source, sheet_frames=4 if args.contact_sheet else 0)
        skipped = source.skipped
        damage = getattr(source, "damage", None)
    if args.contact_sheet:
        if not thumbs:
            from cans.config import DataError

            raise DataError(f"{args.src}: no frames to put on a contact sheet")
        write_contact_sheet(args.contact_sheet, thumbs)
    if args.json:
        if topics is not None:  # bag sources only: what the bag holds
            summary = {**summary, "topics": topics, "damage": damage}
        print(json.dumps(summary, sort_keys=False))
        return 0
    print(f"source            {args.src}")
    print(f"frames            {summary['frames']} (skipped {skipped})")
    print(f"size              {summary['width']} x {summary['height']}")
    print(
        f"intrinsics        fx {summary['fx']:.2f}  fy {summary['fy']:.2f}  "
        f"cx {summary['cx']:.2f}  cy {summary['cy']:.2f}"
    )
    if summary["frames"]:
        span = summary["t_end"] - summary["t_start"]
        print(
            f"time              {summary['t_start']:.6f} .. {summary['t_end']:.6f} ({span:.3f} s)"
        )
    print(f"valid depth       {summary['valid_depth_pct']:.1f} %")
    print(f"ground truth      {'yes' if summary['has_ground_truth'] else 'no'}")
    if damage:
        print(f"stopped early     {damage}")
    if args.contact_sheet:
        print(f"contact sheet     {args.contact_sheet}")
    return 0


def _export(args: argparse.Namespace) -> int:
    import functools

    from cans.imaging.sources import open_source
    from cans.imaging.sources.tum import write_tum_folder

    if args.format == "bag":
        from cans.imaging.sources.bag import write_bag

        comp = None if args.compression == "none" else args.compression
        writer = functools.partial(
            write_bag, storage=args.storage, compression=comp, depth_encoding=args.depth_encoding
        )
    else:
        writer = None

    _check_frames(args.frames)
    cfg = _config(args)
    with open_source(args.src, cfg, frames=args.frames) as source:
        if args.frames is None:
            try:
                len(source)
            except TypeError:
                from cans.config import InputError

                raise InputError(f"{args.src}: a live source needs --frames N") from None
        bar = _progress(source, "exporting")

        def frames():
            for f in source:
                bar.update(1)
                yield f

        try:
            if writer is not None:
                n = writer(frames(), args.out)
            else:
                n = write_tum_folder(
                    frames(), args.out, objects=getattr(source, "objects", None) or None
                )
        finally:
            bar.close()
        skipped = source.skipped
    print(f"wrote {n} frames to {args.out} (skipped {skipped})")
    return 0
