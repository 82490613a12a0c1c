"""Camera intrinsics files of the sources: the Kinect v1 default and ``intrinsics.json`` files."""

from __future__ import annotations

import json
from pathlib import Path

from cans.config.errors import DataError
from cans.imaging.frames import Intrinsics

__all__ = ["KINECT_V1_DEFAULT", "intrinsics_from_json"]

#: Kinect v1 / PrimeSense default pinhole model at 640×480 (OpenNI does not store intrinsics).
KINECT_V1_DEFAULT = {
    "fx": 525.0,
    "fy": 525.0,
    "cx": 319.5,
    "cy": 239.5,
    "width": 640,
    "height": 480,
}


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
