"""The imaging pipeline per stage, against scikit-image and OpenCV graph segmentation.

``cans bench imaging`` times, frame by frame on the same frames and in the same run:

- the CANS imaging pipeline (:class:`~cans.imaging.pipeline.ImagingPipeline`, the effective
  configuration: by default X Y Z R G B L u v and the four GIS metrics of Table III.4, graph
  segmentation with the sigmoid difference, predicates, ellipsoids and prisms), per stage
  (``channels``, ``segment``, ``extract``) and in total;
- scikit-image's ``felzenszwalb`` (scale 100, sigma 0.5, min_size 50) on the RGB image;
- OpenCV's graph segmentation (``cv2.ximgproc.segmentation.createGraphSegmentation``, sigma 0.5,
  k 100, min_size 50) on the RGB image. It lives in opencv-contrib, which cannot share an
  environment with opencv-python-headless, so it runs in a child process of this interpreter
  whose ``sys.path`` starts with a folder holding only opencv-contrib (installed there once with
  ``pip install --target`` under ``~/.cache/cans/opencv-contrib``; ``--no-contrib`` skips it).
  The child loads the frames once and segments frame k on request, so the three peers alternate
  frame by frame and see the same machine load.

Frames: the first ``--frames`` frames of ``../shared/data/tum_fr1_rpy`` (skipped with a note when
absent) and of the synthetic sequence ``synthetic:SEED`` (consecutive frames at 30 Hz). On the
synthetic frames the run also reports the ground-truth evaluation of
:mod:`cans.imaging.evaluation`: the whole-feature percentage and the repeat likelihood.

Figures are medians in milliseconds and ratios against the peers; the machine's load average is
printed with them, because the absolute times depend on it.
"""

from __future__ import annotations

import argparse

#: Parameters of the peers: scale / k, sigma, min_size.
PEER_PARAMS = (100.0, 0.5, 50)
#: Targets of issue 4: total median per 640 x 480 frame, and the ratio to skimage.
TARGET_MS = 50.0
TARGET_RATIO = 0.2

_CHILD = r"""
import sys, time
import numpy as np
import cv2
frames = np.load(sys.argv[1])
scale, sigma, min_size = float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
cv2.setNumThreads(int(sys.argv[5]))
gs = cv2.ximgproc.segmentation.createGraphSegmentation(sigma=sigma, k=scale, min_size=min_size)
gs.processImage(frames[0][:, :, ::-1].copy())
print("ready", cv2.__version__, flush=True)
for line in sys.stdin:
    k = int(line)
    bgr = np.ascontiguousarray(frames[k][:, :, ::-1])
    t0, c0 = time.perf_counter(), time.process_time()
    lab = gs.processImage(bgr)
    ms, cpu = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
    print(f"{ms:.4f} {cpu:.4f} {int(lab.max()) + 1}", flush=True)
"""


#: cans bench adds the shared --config / --set options.
USES_CONFIG = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cans bench imaging``."""
    parser.add_argument("--frames", type=int, default=10, help="frames per sequence (default 10)")
    parser.add_argument(
        "--tum",
        metavar="DIR",
        default=None,
        help="TUM folder (default ../shared/data/tum_fr1_rpy; 'none' skips it)",
    )
    parser.add_argument("--seed", type=int, default=0, help="synthetic seed (default 0)")
    parser.add_argument(
        "--stride",
        type=int,
        default=1,
        help="synthetic frames 0, S, 2S, ... (default 1: consecutive; 10 with --frames 30 "
        "covers the 300-frame loop)",
    )
    parser.add_argument(
        "--no-contrib", action="store_true", help="skip OpenCV-contrib graph segmentation"
    )
    parser.add_argument(
        "--contrib-dir",
        metavar="DIR",
        default=None,
        help="folder holding opencv-contrib (default ~/.cache/cans/opencv-contrib)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="OpenCV threads in this process and the contrib child (default 1: one core)",
    )


class _ContribPeer:
    """OpenCV-contrib graph segmentation in a child process (see the module docstring)."""

    def __init__(self, frames_rgb, contrib_dir, threads=1):
        import os
        import subprocess
        import sys
        import tempfile

        import numpy as np

        self._tmp = tempfile.TemporaryDirectory(prefix="cans-bench-")
        path = os.path.join(self._tmp.name, "frames.npy")
        np.save(path, np.stack(frames_rgb))
        env = dict(os.environ)
        env["PYTHONPATH"] = str(contrib_dir)
        scale, sigma, min_size = PEER_PARAMS
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                _CHILD,
                path,
                str(scale),
                str(sigma),
                str(min_size),
                str(threads),
            ],  # fmt: skip
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        first = self._proc.stdout.readline().split()
        if not first or first[0] != "ready":
            err = self._proc.stderr.read()[-400:]
            self.close()
            raise RuntimeError(f"opencv-contrib child failed: {err.strip()}")
        self.version = first[1]

    def segment(self, k: int) -> tuple[float, float, int]:
        """Wall and CPU milliseconds and the region count of frame ``k``."""
        self._proc.stdin.write(f"{k}\n")
        self._proc.stdin.flush()
        ms, cpu, n = self._proc.stdout.readline().split()
        return float(ms), float(cpu), int(n)

    def close(self) -> None:
        if self._proc.stdin and not self._proc.stdin.closed:
            self._proc.stdin.close()
        self._proc.wait(timeout=30)
        self._tmp.cleanup()


def _contrib_dir(args) -> tuple[object | None, str]:
    """The opencv-contrib folder (installing it once if cheap), or None and the reason."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    if args.no_contrib:
        return None, "skipped (--no-contrib)"
    d = Path(args.contrib_dir or Path.home() / ".cache" / "cans" / "opencv-contrib")
    if not (d / "cv2").is_dir():
        if args.contrib_dir:
            return None, f"unavailable ({d} holds no cv2)"
        print(f"note: installing opencv-contrib-python-headless into {d} (once)", file=sys.stderr)
        try:
            r = subprocess.run(
                [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target",
                 str(d), "opencv-contrib-python-headless"],
                capture_output=True, text=True, timeout=300,
                env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"},
            )  # fmt: skip
        except (OSError, subprocess.TimeoutExpired) as exc:
            return None, f"unavailable (install failed: {exc})"
        if r.returncode != 0 or not (d / "cv2").is_dir():
            return None, f"unavailable (pip: {r.stderr.strip()[-200:]})"
    return d, "ok"


def _default_tum():
    from pathlib import Path

    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        p = base.parent / "shared" / "data" / "tum_fr1_rpy"
        if p.is_dir():
            return p
    return None


def _median(xs):
    from statistics import median

    return float(median(xs)) if xs else None


def _run_sequence(name, frames, pipeline, contrib, evaluate_with=None):
    """Time the pipeline and the peers frame by frame; return the figures of one sequence."""
    import time

    from skimage.segmentation import felzenszwalb

    from cans.imaging.evaluation import evaluate_result, summarize
    from cans.imaging.evaluation.study import downscale_frame

    scale, sigma, min_size = PEER_PARAMS
    pipeline.process(downscale_frame(frames[0], 4))  # numba compilation, not timed
    felzenszwalb(frames[0].rgb, scale=scale, sigma=sigma, min_size=min_size, channel_axis=-1)
    stages: dict[str, list[float]] = {}
    sk_ms, sk_n, cv_ms, cv_n, n_seg, n_ell, evals = [], [], [], [], [], [], []
    cpu_total, cpu_sk, cpu_cv = [], [], []
    for k, f in enumerate(frames):
        c0 = time.process_time()
        res = pipeline.process(f)
        cpu_total.append((time.process_time() - c0) * 1e3)
        for s, ms in res.timings_ms.items():
            stages.setdefault(s, []).append(ms)
        n_seg.append(int(res.labels.max()) + 1)
        n_ell.append(sum(x.kind == "ellipsoid" for x in res.features))
        t0, c0 = time.perf_counter(), time.process_time()
        lab = felzenszwalb(f.rgb, scale=scale, sigma=sigma, min_size=min_size, channel_axis=-1)
        sk_ms.append((time.perf_counter() - t0) * 1e3)
        cpu_sk.append((time.process_time() - c0) * 1e3)
        sk_n.append(int(lab.max()) + 1)
        if contrib is not None:
            ms, cpu, n = contrib.segment(k)
            cv_ms.append(ms)
            cpu_cv.append(cpu)
            cv_n.append(n)
        if evaluate_with is not None:
            evals.append(
                evaluate_result(
                    f, res.labels, res.features, objects=evaluate_with, config=pipeline.config
                )
            )
    h, w = frames[0].depth_m.shape
    med = {s: _median(v) for s, v in stages.items()}
    sk = _median(sk_ms)
    cv = _median(cv_ms)
    out = {
        "sequence": name,
        "frames": len(frames),
        "size": [w, h],
        "pipeline_ms": med,
        "pipeline_ms_all": {s: [round(x, 3) for x in v] for s, v in stages.items()},
        "skimage_ms": sk,
        "opencv_ms": cv,
        "cpu_ms": {
            "pipeline_total": _median(cpu_total),
            "skimage": _median(cpu_sk),
            "opencv": _median(cpu_cv),
        },
        "cpu_ratio_total_skimage": (
            _median(cpu_total) / _median(cpu_sk) if cpu_sk and _median(cpu_sk) else None
        ),
        "ratio_total_skimage": med["total"] / sk if sk else None,
        "ratio_segment_skimage": med["segment"] / sk if sk else None,
        "ratio_total_opencv": med["total"] / cv if cv else None,
        "ratio_segment_opencv": med["segment"] / cv if cv else None,
        "segments": _median(n_seg),
        "skimage_segments": _median(sk_n),
        "opencv_segments": _median(cv_n),
        "ellipsoids": _median(n_ell),
    }
    if evals:
        s = summarize(evals)
        out["evaluation"] = s.as_dict()
    return out


def _print_report(report) -> None:
    def f(x, fmt="{:8.1f}"):
        return "       -" if x is None else fmt.format(x)

    la = report["loadavg_start"]
    print(
        f"cans bench imaging  (load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} at start, "
        f"{report['loadavg_end'][0]:.2f} at end; {report['cpus']} CPUs; OpenCV threads "
        f"{report['opencv_threads']})"
    )
    print(f"OpenCV-contrib graph segmentation: {report['opencv_contrib']}")
    for seq in report["sequences"]:
        w, h = seq["size"]
        m = seq["pipeline_ms"]
        print(f"\n{seq['sequence']}: {seq['frames']} frames, {w}x{h}; medians in ms")
        print(
            f"  pipeline  channels {f(m['channels'])}  segment {f(m['segment'])}  "
            f"extract {f(m['extract'])}  total {f(m['total'])}"
        )
        print(
            f"  peers     skimage felzenszwalb {f(seq['skimage_ms'])}   "
            f"opencv graph {f(seq['opencv_ms'])}"
        )
        print(
            f"  ratios    total/skimage {f(seq['ratio_total_skimage'], '{:6.3f}')} (target <= "
            f"{TARGET_RATIO})  segment/skimage {f(seq['ratio_segment_skimage'], '{:6.3f}')}  "
            f"total/opencv {f(seq['ratio_total_opencv'], '{:6.3f}')}  "
            f"segment/opencv {f(seq['ratio_segment_opencv'], '{:6.3f}')}"
        )
        print(
            f"  segments  cans {f(seq['segments'], '{:.0f}')}  skimage "
            f"{f(seq['skimage_segments'], '{:.0f}')}  opencv {f(seq['opencv_segments'], '{:.0f}')}"
            f"  ellipsoids/frame {f(seq['ellipsoids'], '{:.0f}')}"
        )
        c = seq["cpu_ms"]
        print(
            f"  CPU time  pipeline total {f(c['pipeline_total'])}  skimage {f(c['skimage'])}  "
            f"opencv {f(c['opencv'])}  total/skimage "
            f"{f(seq['cpu_ratio_total_skimage'], '{:6.3f}')}  (process CPU time: less "
            "sensitive to other processes' load)"
        )
        ok = m["total"] <= TARGET_MS and (seq["ratio_total_skimage"] or 1e9) <= TARGET_RATIO
        print(f"  target    total <= {TARGET_MS:.0f} ms and <= {TARGET_RATIO} x skimage: "
              f"{'met' if ok else 'NOT met'}")  # fmt: skip
        ev = seq.get("evaluation")
        if ev:
            print(
                f"  ground truth: {ev['views']} qualifying object views; whole "
                f"{ev['whole_pct']:.1f} %, partial {ev['partial_pct']:.1f} %, none "
                f"{ev['none_pct']:.1f} % (target whole >= 90 %); repeat {ev['repeat_pct']:.1f} % "
                f"(target >= 90 %; thesis best 56.6 %), repeat as whole "
                f"{ev['repeat_whole_pct']:.1f} %"
            )
    for note in report["notes"]:
        print(f"note: {note}")


def main(args: argparse.Namespace) -> int:
    """Run the benchmark; print a report (or one JSON object with ``--json``)."""
    import json
    import math
    import os
    from pathlib import Path

    from cans.config import InputError, load_config
    from cans.imaging.pipeline import ImagingPipeline
    from cans.imaging.sources import open_source

    if args.frames < 1:
        raise InputError(f"--frames: expected a positive number of frames, got {args.frames}")
    cfg = load_config(getattr(args, "config", None), getattr(args, "overrides", []))
    if args.threads < 1:
        raise InputError(f"--threads: expected a positive integer, got {args.threads}")
    import cv2

    cv2.setNumThreads(args.threads)
    report: dict = {
        "loadavg_start": list(os.getloadavg()),
        "cpus": os.cpu_count(),
        "opencv_threads": args.threads,
        "config": {
            "method": cfg.imaging.segmentation.method,
            "channels": list(cfg.imaging.segmentation.channels),
            "gis_metrics": list(cfg.imaging.gis_metrics),
        },
        "sequences": [],
        "notes": [],
    }
    pipeline = ImagingPipeline(cfg)
    seqs = []
    tum = None if args.tum == "none" else (Path(args.tum) if args.tum else _default_tum())
    if tum is not None and tum.is_dir():
        with open_source(f"tum:{tum}", cfg, frames=args.frames) as src:
            seqs.append((f"tum_fr1_rpy ({tum})", list(src), None))
    else:
        where = (
            "--tum none"
            if args.tum == "none"
            else f"{tum or '../shared/data/tum_fr1_rpy'} is absent"
        )
        report["notes"].append(f"TUM sequence skipped: {where}")
    if args.stride < 1:
        raise InputError(f"--stride: expected a positive integer, got {args.stride}")
    with open_source(f"synthetic:{args.seed}", cfg) as src:
        if (args.frames - 1) * args.stride >= len(src):
            raise InputError(
                f"--frames {args.frames} x --stride {args.stride}: beyond the {len(src)} frames "
                "of the synthetic sequence"
            )
        frames = [src.frame(k * args.stride) for k in range(args.frames)]
        objects = src.scene.objects
    name = f"synthetic:{args.seed}" + (f" (every {args.stride}th frame)" if args.stride > 1 else "")
    seqs.append((name, frames, objects))
    contrib_dir, status = _contrib_dir(args)
    report["opencv_contrib"] = status
    for name, frames, objects in seqs:
        contrib = None
        if contrib_dir is not None:
            try:
                contrib = _ContribPeer([f.rgb for f in frames], contrib_dir, args.threads)
                report["opencv_contrib"] = f"opencv {contrib.version} (contrib, child process)"
            except (RuntimeError, OSError) as exc:
                report["opencv_contrib"] = f"unavailable ({exc})"
                contrib_dir = None
        try:
            report["sequences"].append(_run_sequence(name, frames, pipeline, contrib, objects))
        finally:
            if contrib is not None:
                contrib.close()
    report["loadavg_end"] = list(os.getloadavg())
    if args.json:

        def clean(x):
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list):
                return [clean(v) for v in x]
            return x

        print(json.dumps(clean(report), indent=1))
    else:
        _print_report(report)
    return 0
