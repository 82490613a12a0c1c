"""Opening RGB-D sources by ``SRC`` string, and depth-to-colour registration.

``SRC`` strings (see ``docs/sources.md``):

=====================  ===============================================================
``tum:PATH``           a TUM RGB-D folder (:class:`cans.imaging.tum.TumSource`)
``oni:FILE``           an OpenNI ``.oni`` recording (:class:`cans.imaging.openni_source.OpenNISource`)
``openni[:URI]``       a live OpenNI2 device, the first one or the one at ``URI``
``mat:FILE``           MATLAB ``.mat`` frames (:class:`cans.imaging.matfile.MatSource`)
``synthetic[:SEED]``   the project's scene generator (``cans.imaging.synthetic.SyntheticSource``)
=====================  ===============================================================

Every source yields :class:`~cans.imaging.frames.RGBDFrame` objects whose depth is registered to
the colour image. TUM, OpenNI and the synthetic generator are pre-registered (the driver or the
renderer already maps depth into the colour camera); for a source that is not,
:func:`register_depth_to_color` is the pipeline step that does it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cans.config import CansConfig
from cans.config.errors import DataError, InputError
from cans.config.validation import check_array
from cans.imaging.frames import FrameHandle, Intrinsics, RGBDFrame, Source

__all__ = [
    "SCHEMES",
    "FrameLimit",
    "SourceSpec",
    "intrinsics_from_json",
    "open_source",
    "parse_src",
    "register_depth_to_color",
]

#: The source kinds an ``SRC`` string may name.
SCHEMES = ("tum", "oni", "openni", "mat", "synthetic")

#: Kinect v1 / PrimeSense default pinhole model at 640×480 (OpenNI does not store intrinsics).
KINECT_V1_DEFAULT = {
    "fx": 525.0,
    "fy": 525.0,
    "cx": 319.5,
    "cy": 239.5,
    "width": 640,
    "height": 480,
}


@dataclass(frozen=True)
class SourceSpec:
    """A parsed ``SRC`` string: the kind of source and its argument (path, URI or seed)."""

    scheme: str
    arg: str | None


def parse_src(src: str) -> SourceSpec:
    """Split an ``SRC`` string into scheme and argument.

    Parameters
    ----------
    src : str
        ``tum:PATH``, ``oni:FILE``, ``openni``, ``openni:URI``, ``mat:FILE``, ``synthetic`` or
        ``synthetic:SEED``. Only the first ``:`` separates, so paths and URIs may contain more.

    Returns
    -------
    SourceSpec

    Raises
    ------
    InputError
        Unknown scheme, a missing path, or a seed that is not a non-negative integer.
    """
    if not isinstance(src, str) or not src.strip():
        raise InputError(f"SRC: expected a string like 'tum:PATH' or 'synthetic:5', got {src!r}")
    scheme, sep, arg = src.strip().partition(":")
    scheme = scheme.lower()
    if scheme not in SCHEMES:
        raise InputError(
            f"SRC {src!r}: unknown source kind {scheme!r}; expected one of "
            "tum:PATH, oni:FILE, openni[:URI], mat:FILE, synthetic[:SEED]"
        )
    if scheme in ("tum", "oni", "mat"):
        if not sep or not arg:
            raise InputError(f"SRC {src!r}: {scheme}: needs a path, e.g. '{scheme}:/data/x'")
        return SourceSpec(scheme, arg)
    if scheme == "synthetic":
        if not sep or arg == "":
            return SourceSpec(scheme, "0")
        if not arg.isdigit():
            raise InputError(f"SRC {src!r}: the synthetic seed must be a non-negative integer")
        return SourceSpec(scheme, str(int(arg)))
    return SourceSpec(scheme, arg if sep and arg else None)


class FrameLimit(Source):
    """Yield at most ``frames`` frames of another source (and look like it otherwise)."""

    def __init__(self, inner: Source, frames: int) -> None:
        self._inner = inner
        self.frames = frames

    @property
    def intrinsics(self) -> Intrinsics:  # type: ignore[override]
        return self._inner.intrinsics

    @property
    def skipped(self) -> int:  # type: ignore[override]
        return self._inner.skipped

    @property
    def inner(self) -> Source:
        """The wrapped source."""
        return self._inner

    def __getattr__(self, name: str) -> Any:
        # Only called for attributes not found normally: objects, registered, path...
        if name.startswith("__") or name == "_inner":
            raise AttributeError(name)
        return getattr(self._inner, name)

    def __len__(self) -> int:
        return min(len(self._inner), self.frames)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[RGBDFrame]:
        if self.frames <= 0:
            return
        for n, frame in enumerate(self._inner, start=1):
            yield frame
            if n >= self.frames:
                break

    def handles(self) -> Iterator[FrameHandle]:
        if self.frames <= 0:
            return
        for n, handle in enumerate(self._inner.handles(), start=1):
            yield handle
            if n >= self.frames:
                break

    def close(self) -> None:
        self._inner.close()


def open_source(src: str, config: CansConfig | None = None, *, frames: int | None = None) -> Source:
    """Open the RGB-D source an ``SRC`` string names.

    Parameters
    ----------
    src : str
        See :func:`parse_src`.
    config : CansConfig, optional
        Effective configuration (``imaging.sources`` tunes the readers); defaults if omitted.
    frames : int, optional
        Yield at most this many frames.

    Returns
    -------
    Source
        Iterate it for frames; close it (or use ``with``) when done.

    Raises
    ------
    InputError
        A malformed ``SRC`` or a negative ``frames``.
    DataError
        The file, folder or device cannot be opened.
    """
    spec = parse_src(src)
    if frames is not None and (isinstance(frames, bool) or int(frames) != frames or frames < 0):
        raise InputError(f"frames: expected a non-negative integer, got {frames!r}")
    cfg = config if config is not None else CansConfig()
    if not isinstance(cfg, CansConfig):
        raise InputError(f"config: expected a CansConfig, got {type(cfg).__name__}")
    source: Source
    if spec.scheme == "tum":
        from cans.imaging.tum import TumSource

        source = TumSource(spec.arg, cfg)
    elif spec.scheme == "oni":
        from cans.imaging.openni_source import OpenNISource

        source = OpenNISource(spec.arg, cfg, is_file=True)
    elif spec.scheme == "openni":
        from cans.imaging.openni_source import OpenNISource

        source = OpenNISource(spec.arg, cfg, is_file=False)
    elif spec.scheme == "mat":
        from cans.imaging.matfile import MatSource

        source = MatSource(spec.arg, cfg)
    else:
        try:
            from cans.imaging.synthetic import SyntheticSource
        except ImportError as exc:  # pragma: no cover - only before the generator exists
            raise DataError(f"synthetic source unavailable: {exc}") from exc
        if frames:
            return SyntheticSource(int(spec.arg or 0), cfg, frames=int(frames))
        source = SyntheticSource(int(spec.arg or 0), cfg)
    if frames is not None:
        source = FrameLimit(source, int(frames))
    return source


def intrinsics_from_json(path: Path, *, default_scale: float | None = None) -> Intrinsics:
    """Read a ``camera.json`` (``fx fy cx cy width height depth_scale`` [, ``distortion``]).

    Parameters
    ----------
    path : Path
        The JSON file.
    default_scale : float, optional
        Used when the file has no ``depth_scale`` (otherwise the key is required).

    Raises
    ------
    DataError
        Unreadable JSON, a missing key, or a value :class:`Intrinsics` rejects.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: cannot read camera intrinsics: {exc}") from exc
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object with fx fy cx cy width height")
    if default_scale is not None:
        data.setdefault("depth_scale", default_scale)
    need = ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")
    missing = [k for k in need if k not in data]
    if missing:
        raise DataError(f"{path}: missing keys {missing}; expected {' '.join(need)}")
    unknown = sorted(set(data) - set(need) - {"distortion"})
    if unknown:
        raise DataError(f"{path}: unknown keys {unknown}; expected {' '.join(need)} [distortion]")
    try:
        dist = tuple(float(v) for v in data.get("distortion") or ())
        if dist and not any(dist):
            dist = ()
        return Intrinsics(
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            width=int(data["width"]),
            height=int(data["height"]),
            depth_scale=float(data["depth_scale"]),
            distortion=dist,
        )
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: bad camera intrinsics: {exc}") from exc


def register_depth_to_color(
    depth_m: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    T_color_depth: np.ndarray,
    color_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """Re-project a depth image into the colour camera (depth-to-colour registration).

    Each valid depth pixel ``(u, v)`` with depth ``z`` is back-projected,
    ``p_d = z K_depth⁻¹ [u, v, 1]ᵀ``, moved into the colour camera, ``p_c = T_color_depth p_d``,
    and projected, ``[u', v'] = π(K_color p_c)``, rounded to the nearest colour pixel; where
    several points land on one pixel the nearest (smallest ``z_c``) wins (a z-buffer), as in
    the OpenNI/PrimeSense registration [1]_. Colour pixels nothing lands on are 0 (invalid).
    When the cameras coincide (equal ``K``, identity transform, same size) the depth is
    returned unchanged: the fast path for pre-registered sources (TUM, OpenNI, synthetic).

    Parameters
    ----------
    depth_m : numpy.ndarray
        float (H, W), metres along the depth camera's optical axis, 0 or NaN = invalid.
    K_depth, K_color : numpy.ndarray
        (3, 3) pinhole camera matrices of the depth and colour cameras.
    T_color_depth : numpy.ndarray
        (4, 4) rigid transform mapping depth-camera coordinates to colour-camera coordinates.
    color_shape : tuple of int, optional
        (rows, cols) of the colour image; the depth image's shape by default.

    Returns
    -------
    numpy.ndarray
        float32 ``color_shape``, metres along the colour camera's optical axis, 0 = invalid.

    References
    ----------
    .. [1] K. Khoshelham, S. O. Elberink, "Accuracy and resolution of Kinect depth data for
       indoor mapping applications", Sensors 12(2), 2012 (the Kinect's depth/colour geometry).
    """
    from cans.imaging.frames import check_depth_image, check_pose

    depth = check_depth_image(depth_m)
    Kd = check_array(K_depth, "K_depth", shape=(3, 3), finite=True)
    Kc = check_array(K_color, "K_color", shape=(3, 3), finite=True)
    T = check_pose(T_color_depth, "T_color_depth")
    for name, K in (("K_depth", Kd), ("K_color", Kc)):
        if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"{name}: expected a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    shape = depth.shape if color_shape is None else tuple(int(s) for s in color_shape)
    if len(shape) != 2 or min(shape) <= 0:
        raise InputError(f"color_shape: expected (rows, cols) > 0, got {color_shape!r}")
    if shape == depth.shape and np.array_equal(Kd, Kc) and np.array_equal(T, np.eye(4)):
        return depth
    rows, cols = np.nonzero(depth)
    z = depth[rows, cols].astype(np.float64)
    yn = (rows - Kd[1, 2]) / Kd[1, 1]
    xn = (cols - Kd[0, 2] - Kd[0, 1] * yn) / Kd[0, 0]
    x, y = xn * z, yn * z
    pc = T[:3, :3] @ np.vstack([x, y, z]) + T[:3, 3:4]
    zc = pc[2]
    ahead = zc > 1e-9
    pc, zc = pc[:, ahead], zc[ahead]
    u = np.rint(Kc[0, 0] * pc[0] / zc + Kc[0, 1] * pc[1] / zc + Kc[0, 2]).astype(np.int64)
    v = np.rint(Kc[1, 1] * pc[1] / zc + Kc[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    u, v, zc = u[inside], v[inside], zc[inside]
    out = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(out, v * shape[1] + u, zc)
    out[~np.isfinite(out)] = 0.0
    return out.reshape(shape).astype(np.float32)
