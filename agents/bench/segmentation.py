"""Timing of the graph segmentation against scikit-image's ``felzenszwalb`` on the same frames.

Private helper for ``cans bench imaging`` and docs/segmentation.md. The frames are plain arrays
(an (H, W, 6) X Y Z R G B stack, its valid mask and the uint8 RGB image), so the measurement does
not depend on the channel module; :func:`load_tum_xyzrgb` makes them from a TUM folder the way the
thesis's channels are defined (X, Y, Z in metres by the pinhole model from depth / 5000, R, G, B
0..255 from the colour PNG).
"""

from __future__ import annotations

import time
from pathlib import Path
from statistics import median
from typing import Any

import cv2
import numpy as np

from cans.config.errors import DataError
from cans.config.imaging import SegmentationConfig

__all__ = ["bench_graph_segmentation", "load_tum_xyzrgb"]

#: TUM freiburg1 intrinsics (fx, fy, cx, cy) and depth factor.
FR1 = (517.3, 516.5, 318.6, 255.3)
TUM_DEPTH_SCALE = 5000.0


def _read_list(path: Path) -> list[tuple[float, str]]:
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        stamp, name = line.split()[:2]
        out.append((float(stamp), name))
    return out


def load_tum_xyzrgb(
    folder: str | Path,
    n_frames: int = 10,
    *,
    intrinsics: tuple[float, float, float, float] = FR1,
    depth_scale: float = TUM_DEPTH_SCALE,
    max_dt_s: float = 0.02,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Read up to ``n_frames`` associated frames of a TUM RGB-D folder.

    Returns
    -------
    list of (xyzrgb, valid, rgb)
        ``xyzrgb`` (H, W, 6) float32: X, Y, Z in metres (camera optical frame), R, G, B 0..255;
        ``valid`` (H, W) bool (depth > 0); ``rgb`` (H, W, 3) uint8.
    """
    folder = Path(folder)
    try:
        rgb_list = _read_list(folder / "rgb.txt")
        depth_list = _read_list(folder / "depth.txt")
    except OSError as exc:
        raise DataError(f"{folder}: cannot read rgb.txt/depth.txt ({exc})") from None
    if not depth_list:
        raise DataError(f"{folder}: depth.txt lists no frames")
    dstamps = np.array([s for s, _ in depth_list])
    fx, fy, cx, cy = intrinsics
    frames = []
    for stamp, name in rgb_list:
        if len(frames) >= n_frames:
            break
        j = int(np.argmin(np.abs(dstamps - stamp)))
        if abs(dstamps[j] - stamp) > max_dt_s:
            continue
        bgr = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        raw = cv2.imread(str(folder / depth_list[j][1]), cv2.IMREAD_UNCHANGED)
        if bgr is None or raw is None:
            raise DataError(f"{folder}: cannot read {name} or {depth_list[j][1]}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        z = raw.astype(np.float32) / np.float32(depth_scale)
        h, w = z.shape
        jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        x = (jj - cx) * z / fx
        y = (ii - cy) * z / fy
        stack = np.dstack([x, y, z, rgb.astype(np.float32)]).astype(np.float32)
        frames.append((stack, z > 0, rgb))
    return frames


def bench_graph_segmentation(
    frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    config: SegmentationConfig | None = None,
    *,
    repeats: int = 1,
    skimage_params: tuple[float, float, int] = (100.0, 0.5, 50),
) -> dict[str, Any]:
    """Median time per frame of :func:`segment` (``graph``) and of skimage on the same frames.

    Each frame is segmented by CANS (``config``, default: Table V.1, sigmoid difference on X Y Z R
    G B) and, right after, by ``skimage.segmentation.felzenszwalb(rgb, scale, sigma, min_size)``
    (``skimage_params``, default 100, 0.5, 50), interleaved so that both see the same machine load.
    The first frame is run once untimed (numba compilation, caches).

    Returns
    -------
    dict
        ``frames``, ``shape``, ``cans_ms`` and ``skimage_ms`` (median wall-clock times;
        ``None`` without scikit-image), ``ratio`` (cans / skimage), ``cans_cpu_ms`` and
        ``skimage_cpu_ms`` (median process CPU times, less sensitive to a busy machine),
        ``cans_ms_all``, ``skimage_ms_all``, ``cans_labels`` and ``skimage_labels`` (median
        region counts).
    """
    from cans.imaging.segmentation import segment

    cfg = config if config is not None else SegmentationConfig()
    names = ["X", "Y", "Z", "R", "G", "B"]
    try:
        from skimage.segmentation import felzenszwalb
    except ImportError:  # scikit-image is a development dependency
        felzenszwalb = None
    if not frames:
        raise DataError("bench_graph_segmentation: no frames")
    scale, sigma, min_size = skimage_params
    stack0, valid0, rgb0 = frames[0]
    segment(stack0, valid0, cfg, channel_names=names)
    if felzenszwalb is not None:
        felzenszwalb(rgb0, scale=scale, sigma=sigma, min_size=min_size)
    ours: list[float] = []
    theirs: list[float] = []
    ours_cpu: list[float] = []
    theirs_cpu: list[float] = []
    n_ours: list[int] = []
    n_theirs: list[int] = []
    for _ in range(max(1, repeats)):
        for stack, valid, rgb in frames:
            c0, t0 = time.process_time(), time.perf_counter()
            lab = segment(stack, valid, cfg, channel_names=names)
            ours.append((time.perf_counter() - t0) * 1e3)
            ours_cpu.append((time.process_time() - c0) * 1e3)
            n_ours.append(int(lab.max()) + 1)
            if felzenszwalb is not None:
                c0, t0 = time.process_time(), time.perf_counter()
                ref = felzenszwalb(rgb, scale=scale, sigma=sigma, min_size=min_size)
                theirs.append((time.perf_counter() - t0) * 1e3)
                theirs_cpu.append((time.process_time() - c0) * 1e3)
                n_theirs.append(int(ref.max()) + 1)
    cans_ms = median(ours)
    sk_ms = median(theirs) if theirs else None
    return {
        "frames": len(frames),
        "shape": list(stack0.shape[:2]),
        "cans_ms": cans_ms,
        "skimage_ms": sk_ms,
        "ratio": (cans_ms / sk_ms) if sk_ms else None,
        "cans_cpu_ms": median(ours_cpu),
        "skimage_cpu_ms": median(theirs_cpu) if theirs_cpu else None,
        "cans_ms_all": ours,
        "skimage_ms_all": theirs,
        "cans_labels": int(median(n_ours)),
        "skimage_labels": int(median(n_theirs)) if n_theirs else None,
    }
