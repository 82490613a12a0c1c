"""MATLAB ``.mat`` RGB-D frames (``mat:FILE``), the form the thesis's Kinect data came in.

Variables read (``scipy.io.loadmat``; MATLAB v4–v7.2 files, not v7.3/HDF5):

============== ======================================================= ==========
name           content                                                 required
============== ======================================================= ==========
``rgb``        uint8 H×W×3 (one frame) or H×W×3×N                      yes
``depth``      float depth in metres, H×W or H×W×N (0/NaN = invalid)   one of the
``depth_mm``   depth in millimetres (any numeric type), H×W or H×W×N   two
``timestamps`` N seconds (default: frame index / ``fps``)              no
``fps``        scalar frame rate used when there are no timestamps     no (30)
``fx fy cx cy``scalars, pixels (or ``K``, 3×3)                         no (Kinect v1)
``poses``      4×4 or 4×4×N ``T_world_camera`` ground truth            no
``labels``     integer H×W or H×W×N object labels, -1 = background     no
============== ======================================================= ==========

Without intrinsics the Kinect v1 defaults (fx = fy = 525, cx = 319.5, cy = 239.5 at 640×480,
scaled to the image size) are assumed. Depth is taken as registered to the colour image.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cans.config import CansConfig
from cans.config.errors import DataError, InputError
from cans.imaging.frames import Intrinsics, RGBDFrame, Source
from cans.imaging.sources.intrinsics import KINECT_V1_DEFAULT

__all__ = ["MatSource"]


def _frames_last(arr: np.ndarray, name: str, path: Path, ndim_one: int) -> np.ndarray:
    """Return ``arr`` with a trailing frame axis (N = 1 for a single frame)."""
    if arr.ndim == ndim_one:
        return arr[..., None]
    if arr.ndim == ndim_one + 1:
        return arr
    raise DataError(
        f"{path}: variable {name!r} has shape {arr.shape}; expected {ndim_one} dimensions "
        f"(one frame) or {ndim_one + 1} (frames last)"
    )


class MatSource(Source):
    """Frames from a MATLAB ``.mat`` file (variables: see the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.mat`` file.
    config : CansConfig, optional
        ``imaging.sources.skip_bad``: skip frames whose data is unusable (all-invalid depth
        is not unusable; a non-finite pose or timestamp is).

    Attributes
    ----------
    intrinsics : Intrinsics
    registered : bool
        True (depth is taken as registered to colour).
    objects : list of dict
        Always empty (``.mat`` files carry no object list).

    Raises
    ------
    DataError
        Missing or unreadable file, missing variables, wrong dtype or shape (naming the
        variable).
    """

    registered = True

    def __init__(self, path: str | Path, config: CansConfig | None = None) -> None:
        from scipy.io import loadmat

        cfg = (config if config is not None else CansConfig()).imaging.sources
        self.skip_bad = bool(cfg.skip_bad)
        self.skipped = 0
        self.objects: list[dict[str, Any]] = []
        self.path = Path(path).expanduser()
        if not self.path.is_file():
            raise DataError(f"{self.path}: .mat file not found")
        with open(self.path, "rb") as fh:
            header = fh.read(128)
        if header.startswith(b"MATLAB 7.3") or b"\x89HDF" in header:
            raise DataError(
                f"{self.path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7"
            )
        try:
            data = loadmat(str(self.path))
        except Exception as exc:  # scipy raises ValueError, MatReadError, TypeError, OSError
            raise DataError(f"{self.path}: not a readable .mat file: {exc}") from exc
        p = self.path
        if "rgb" not in data:
            raise DataError(f"{p}: variable 'rgb' (uint8 HxWx3[xN]) not found")
        rgb = np.asarray(data["rgb"])
        if rgb.dtype != np.uint8:
            raise DataError(f"{p}: variable 'rgb' has dtype {rgb.dtype}, expected uint8")
        rgb = _frames_last(rgb, "rgb", p, 3)
        if rgb.shape[2] != 3:
            raise DataError(
                f"{p}: variable 'rgb' has shape {data['rgb'].shape}; expected HxWx3[xN]"
            )
        if "depth" in data:
            depth = np.asarray(data["depth"])
            if depth.dtype.kind != "f":
                raise DataError(
                    f"{p}: variable 'depth' has dtype {depth.dtype}; expected floating metres "
                    "(store millimetres as 'depth_mm')"
                )
            depth = depth.astype(np.float32)
        elif "depth_mm" in data:
            depth = np.asarray(data["depth_mm"])
            if depth.dtype.kind not in "uif":
                raise DataError(
                    f"{p}: variable 'depth_mm' has dtype {depth.dtype}; expected numbers"
                )
            depth = (depth.astype(np.float64) / 1000.0).astype(np.float32)
        else:
            raise DataError(f"{p}: variable 'depth' (metres) or 'depth_mm' not found")
        depth = _frames_last(depth, "depth", p, 2)
        h, w, n = rgb.shape[0], rgb.shape[1], rgb.shape[3]
        if depth.shape != (h, w, n):
            raise DataError(
                f"{p}: depth has shape {depth.shape[:2]} x {depth.shape[2]} frames, rgb "
                f"{(h, w)} x {n} frames; expected the same"
            )
        self._rgb, self._depth = rgb, depth
        self._stamps = self._timestamps(data, n)
        self._poses = self._read_poses(data, n)
        self._labels = None
        if "labels" in data:
            lab = np.asarray(data["labels"])
            if lab.dtype.kind not in "ui":
                raise DataError(f"{p}: variable 'labels' has dtype {lab.dtype}; expected integers")
            lab = _frames_last(lab, "labels", p, 2)
            if lab.shape != (h, w, n):
                raise DataError(
                    f"{p}: variable 'labels' has shape {lab.shape}, expected {(h, w, n)}"
                )
            self._labels = lab.astype(np.int32)
        self.intrinsics = self._read_intrinsics(data, w, h)

    def _scalar(self, data: dict[str, Any], name: str) -> float:
        v = np.asarray(data[name], dtype=np.float64).ravel()
        if v.size != 1:
            raise DataError(
                f"{self.path}: variable {name!r} should be a scalar, has {v.size} values"
            )
        return float(v[0])

    def _timestamps(self, data: dict[str, Any], n: int) -> np.ndarray:
        if "timestamps" in data:
            t = np.asarray(data["timestamps"], dtype=np.float64).ravel()
            if t.size != n:
                raise DataError(
                    f"{self.path}: variable 'timestamps' has {t.size} values for {n} frames"
                )
            return t
        fps = self._scalar(data, "fps") if "fps" in data else 30.0
        if not (np.isfinite(fps) and fps > 0):
            raise DataError(f"{self.path}: variable 'fps' = {fps}; expected > 0")
        return np.arange(n, dtype=np.float64) / fps

    def _read_poses(self, data: dict[str, Any], n: int) -> np.ndarray | None:
        if "poses" not in data:
            return None
        P = np.asarray(data["poses"], dtype=np.float64)
        P = _frames_last(P, "poses", self.path, 2)
        if P.shape != (4, 4, n):
            raise DataError(f"{self.path}: variable 'poses' has shape {P.shape}, expected 4x4x{n}")
        return P

    def _read_intrinsics(self, data: dict[str, Any], w: int, h: int) -> Intrinsics:
        try:
            if all(k in data for k in ("fx", "fy", "cx", "cy")):
                fx, fy, cx, cy = (self._scalar(data, k) for k in ("fx", "fy", "cx", "cy"))
            elif "K" in data:
                K = np.asarray(data["K"], dtype=np.float64)
                if K.shape != (3, 3):
                    raise DataError(f"{self.path}: variable 'K' has shape {K.shape}, expected 3x3")
                fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            else:
                k = KINECT_V1_DEFAULT
                sx, sy = w / k["width"], h / k["height"]
                fx, fy = k["fx"] * sx, k["fy"] * sy
                cx, cy = (k["cx"] + 0.5) * sx - 0.5, (k["cy"] + 0.5) * sy - 0.5
            return Intrinsics(float(fx), float(fy), float(cx), float(cy), w, h, 1000.0)
        except InputError as exc:
            raise DataError(f"{self.path}: bad intrinsics: {exc}") from exc

    def __len__(self) -> int:
        return self._rgb.shape[3]

    def __iter__(self) -> Iterator[RGBDFrame]:
        index = 0
        prev_ok = -np.inf
        for i in range(len(self)):
            try:
                stamp = float(self._stamps[i])
                if not np.isfinite(stamp) or stamp <= prev_ok:
                    raise DataError(
                        f"{self.path}: frame {i}: timestamp {stamp} is not finite or not increasing"
                    )
                pose = None if self._poses is None else self._poses[:, :, i]
                try:
                    frame = RGBDFrame(
                        index=index,
                        stamp_s=stamp,
                        rgb=np.ascontiguousarray(self._rgb[:, :, :, i]),
                        depth_m=np.ascontiguousarray(self._depth[:, :, i]),
                        intrinsics=self.intrinsics,
                        T_world_camera_gt=pose,
                        labels_gt=None
                        if self._labels is None
                        else np.ascontiguousarray(self._labels[:, :, i]),
                    )
                except InputError as exc:
                    raise DataError(f"{self.path}: frame {i}: {exc}") from exc
            except DataError:
                if not self.skip_bad:
                    raise
                self.skipped += 1
                continue
            prev_ok = stamp
            index += 1
            yield frame
