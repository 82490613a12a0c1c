"""Read a map (``map.json`` or ``map.sqlite``, as ``cans run`` writes them) as obstacles.

``map.json``: ``{"features": [{"id", "kind", "centroid", "axes", "quat_xyzw", ...}]}``; other
keys are ignored. ``map.sqlite``: the kvdb store's table ``features`` with an integer primary
key ``id``, a ``kind`` column (text ``ellipsoid``/``prism``, or the thesis's object type id,
0 = ellipsoid, 1 = prism) and the metric columns ``x y z a b c qx qy qz qw``; its rows are read
by :func:`cans.kvdb.persist.read_feature_rows` (read-only), so the planner does not need the
store's index.

Quaternions are normalised (the store averages their elements, so a map's are rarely unit); one
too short to give an orientation makes the obstacle its enclosing sphere
(:meth:`~cans.planning.obstacles.Obstacle.from_metrics`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cans.config.errors import CansError, DataError
from cans.config.metrics import GEOMETRY
from cans.kvdb.persist import read_feature_rows
from cans.planning.obstacles import Obstacle

__all__ = ["load_map"]

_KIND_IDS = {0: "ellipsoid", 1: "prism"}
_AREA = ("area", 2)  # areas of interest (a surface, not an obstacle): skipped


def _kind(value: Any, where: str) -> str:
    if isinstance(value, str) and value in ("ellipsoid", "prism"):
        return value
    if isinstance(value, int | float) and int(value) in _KIND_IDS and int(value) == value:
        return _KIND_IDS[int(value)]
    raise DataError(f"{where}: kind must be 'ellipsoid' or 'prism' (or 0/1), got {value!r}")


def _obstacle(kind: Any, centroid: Any, axes: Any, quat: Any, fid: Any, where: str) -> Obstacle:
    try:
        return Obstacle.from_metrics(_kind(kind, where), centroid, axes, quat, id=int(fid))
    except DataError:
        raise
    except (CansError, TypeError, ValueError) as exc:
        raise DataError(f"{where}: {exc}") from None


def _load_json(path: Path) -> list[Obstacle]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a UTF-8 JSON file ({exc})") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON ({exc})") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("features"), list):
        raise DataError(f'{path}: expected an object with a "features" list')
    out = []
    for i, f in enumerate(doc["features"]):
        where = f"{path}: features[{i}]"
        if not isinstance(f, dict):
            raise DataError(f"{where}: expected an object, got {type(f).__name__}")
        missing = [k for k in ("kind", "centroid", "axes") if k not in f]
        if missing:
            raise DataError(f"{where}: missing keys {missing}")
        if f["kind"] in _AREA:
            continue
        quat = f.get("quat_xyzw", [0.0, 0.0, 0.0, 1.0])
        out.append(_obstacle(f["kind"], f["centroid"], f["axes"], quat, f.get("id", i), where))
    return out


def _load_sqlite(path: Path) -> list[Obstacle]:
    out = []
    for r in read_feature_rows(path, GEOMETRY):
        where = f"{path}: feature id={r[0]}"
        if r[1] in _AREA:
            continue
        if any(v is None for v in r[2:]):
            raise DataError(f"{where}: NULL metric")
        out.append(_obstacle(r[1], r[2:5], r[5:8], r[8:12], r[0], where))
    return out


def load_map(path: str | Path) -> list[Obstacle]:
    """Read the obstacles of a ``.json`` or ``.sqlite`` map (world frame): its ellipsoids and
    prisms (areas of interest are surfaces, not obstacles, and are left out).

    Raises
    ------
    DataError
        Missing or unreadable file, unknown suffix, missing keys or columns, or a feature with
        bad geometry (NaN, negative axes, a non-unit quaternion), naming the feature.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: map file not found")
    suffix = p.suffix.lower()
    if suffix == ".json":
        return _load_json(p)
    if suffix in (".sqlite", ".sqlite3", ".db"):
        return _load_sqlite(p)
    with p.open("rb") as fh:
        head = fh.read(16)
    if head.startswith(b"SQLite format 3"):
        return _load_sqlite(p)
    return _load_json(p)
