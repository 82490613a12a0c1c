"""The map as a triangle mesh in PLY (for MeshLab, Open3D, Blender, CloudCompare).

Each ellipsoid becomes a latitude-longitude sphere scaled by its semi-axes, each prism a box of
its half extents, both rotated by the feature's ``quat_xyzw`` and moved to its centroid (world
frame, metres, z up). Vertices carry the feature's mean colour (``R G B`` metrics, 0..255;
grey where the map has none); faces carry the feature's ``id``. Triangles wind
counter-clockwise seen from outside, so normals point outwards.

The file is ASCII PLY 1.0 (``vertex``: ``x y z`` float, ``red green blue`` uchar; ``face``:
``vertex_indices`` list of 3, ``feature_id`` int), small enough for the maps CANS builds
(about 100 vertices per ellipsoid) and readable by any PLY reader.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cans.config.errors import DataError, InputError
from cans.imaging.features import Feature

__all__ = ["BOX_FACES", "box_mesh", "ellipsoid_mesh", "load_map_features", "map_mesh", "write_ply"]

#: The 12 outward triangles of the unit box whose corner k has coordinates
#: ``((k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1) * 2 - 1``.
BOX_FACES = np.array(
    [
        [0, 2, 3], [0, 3, 1],  # z = -1
        [4, 5, 7], [4, 7, 6],  # z = +1
        [0, 1, 5], [0, 5, 4],  # y = -1
        [2, 6, 7], [2, 7, 3],  # y = +1
        [0, 4, 6], [0, 6, 2],  # x = -1
        [1, 3, 7], [1, 7, 5],  # x = +1
    ],
    dtype=np.int64,
)  # fmt: skip

_GREY = (160, 160, 160)


def _rotation(quat_xyzw: Any) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-12:
        raise InputError(f"quat_xyzw: expected a non-zero finite quaternion, got {q.tolist()}")
    return Rotation.from_quat(q / n).as_matrix()


def _place(unit: np.ndarray, centroid_m: Any, axes_m: Any, quat_xyzw: Any) -> np.ndarray:
    c = np.asarray(centroid_m, dtype=np.float64).reshape(3)
    a = np.asarray(axes_m, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a)) and np.all(a >= 0)):
        raise InputError(
            f"centroid_m, axes_m: expected finite values and axes >= 0, got {c.tolist()}, "
            f"{a.tolist()}"
        )
    return c + (unit * a) @ _rotation(quat_xyzw).T


def ellipsoid_mesh(
    centroid_m: Any, axes_m: Any, quat_xyzw: Any, *, rings: int = 8, segments: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices on the ellipsoid's surface and the triangles between them.

    Parameters
    ----------
    centroid_m : array_like
        (3,) centre, metres.
    axes_m : array_like
        (3,) semi-axes along the rotation's columns, metres.
    quat_xyzw : array_like
        (4,) orientation, scalar last.
    rings, segments : int
        Latitude bands (≥ 2) and longitude segments (≥ 3).

    Returns
    -------
    vertices : numpy.ndarray
        float64 (2 + (rings - 1) * segments, 3): the two poles, then ring by ring.
    faces : numpy.ndarray
        int64 (2 * segments * (rings - 1), 3) vertex indices, outward winding.
    """
    if rings < 2 or segments < 3:
        raise InputError(f"rings, segments: expected >= 2 and >= 3, got {rings}, {segments}")
    theta = np.pi * np.arange(1, rings) / rings  # polar angle of the inner rings
    phi = 2 * np.pi * np.arange(segments) / segments
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack(
        [
            st * np.cos(phi)[None],
            st * np.sin(phi)[None],
            np.broadcast_to(ct, (rings - 1, segments)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    unit = np.vstack([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], ring])
    faces = []
    s = segments
    for j in range(s):  # caps
        faces.append([0, 2 + j, 2 + (j + 1) % s])
        last = 2 + (rings - 2) * s
        faces.append([1, last + (j + 1) % s, last + j])
    for i in range(rings - 2):  # bands between ring i and ring i + 1
        a0, b0 = 2 + i * s, 2 + (i + 1) * s
        for j in range(s):
            j1 = (j + 1) % s
            faces.append([a0 + j, b0 + j, b0 + j1])
            faces.append([a0 + j, b0 + j1, a0 + j1])
    return _place(unit, centroid_m, axes_m, quat_xyzw), np.array(faces, dtype=np.int64)


def box_mesh(centroid_m: Any, half_extents_m: Any, quat_xyzw: Any) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners and 12 outward triangles of an oriented box (a prism feature).

    Returns
    -------
    vertices : numpy.ndarray
        float64 (8, 3); corner k is ``centroid + R @ (s * half_extents)`` with
        ``s = ((k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1) * 2 - 1``.
    faces : numpy.ndarray
        int64 (12, 3), :data:`BOX_FACES`.
    """
    k = np.arange(8)
    unit = np.stack([(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1], axis=1) * 2.0 - 1.0
    return _place(unit, centroid_m, half_extents_m, quat_xyzw), BOX_FACES.copy()


def _colour(means: dict[str, float]) -> tuple[int, int, int]:
    if all(k in means and np.isfinite(means[k]) for k in "RGB"):
        return tuple(int(np.clip(round(means[k]), 0, 255)) for k in "RGB")  # type: ignore[return-value]
    return _GREY


def map_mesh(
    features: Iterable[Feature],
    ids: Sequence[int] | None = None,
    *,
    rings: int = 8,
    segments: int = 16,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One mesh of every feature: ellipsoids meshed, prisms as boxes.

    Parameters
    ----------
    features : iterable of Feature
        World-frame features (e.g. :func:`cans.kvdb.export.features_from_rows`).
    ids : sequence of int, optional
        Feature ids (default 0, 1, ...), written per face.

    Returns
    -------
    vertices : numpy.ndarray
        float64 (V, 3), metres.
    colours : numpy.ndarray
        uint8 (V, 3) R G B.
    faces : numpy.ndarray
        int64 (F, 3) vertex indices.
    face_ids : numpy.ndarray
        int64 (F,) the id of the feature each face belongs to.
    """
    feats = list(features)
    ids = list(range(len(feats))) if ids is None else [int(i) for i in ids]
    if len(ids) != len(feats):
        raise InputError(f"ids: expected {len(feats)} ids, got {len(ids)}")
    vs, cs, fs, fids = [], [], [], []
    n = 0
    for f, fid in zip(feats, ids, strict=True):
        if f.kind == "ellipsoid":
            v, tri = ellipsoid_mesh(
                f.centroid_m, f.axes_m, f.quat_xyzw, rings=rings, segments=segments
            )
        else:
            v, tri = box_mesh(f.centroid_m, f.axes_m, f.quat_xyzw)
        vs.append(v)
        cs.append(np.tile(np.array(_colour(f.means), dtype=np.uint8), (len(v), 1)))
        fs.append(tri + n)
        fids.append(np.full(len(tri), fid, dtype=np.int64))
        n += len(v)
    if not feats:
        return (
            np.zeros((0, 3)),
            np.zeros((0, 3), np.uint8),
            np.zeros((0, 3), np.int64),
            np.zeros(0, np.int64),
        )
    return np.vstack(vs), np.vstack(cs), np.vstack(fs), np.concatenate(fids)


def write_ply(
    path: str | Path, features: Iterable[Feature], ids: Sequence[int] | None = None, **mesh: Any
) -> tuple[int, int]:
    """Write :func:`map_mesh` of ``features`` as an ASCII PLY file.

    Returns
    -------
    (int, int)
        Vertices and faces written.

    Raises
    ------
    DataError
        The file cannot be written.
    """
    v, c, f, fid = map_mesh(features, ids, **mesh)
    lines = [
        "ply",
        "format ascii 1.0",
        "comment CANS map: ellipsoids meshed, prisms as boxes; world frame, metres, z up",
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        f"element face {len(f)}",
        "property list uchar int vertex_indices",
        "property int feature_id",
        "end_header",
    ]
    body = [
        f"{x:.6f} {y:.6f} {z:.6f} {r} {g} {b}"
        for (x, y, z), (r, g, b) in zip(v.tolist(), c.tolist(), strict=True)
    ]
    body += [f"3 {a} {b} {c_} {i}" for (a, b, c_), i in zip(f.tolist(), fid.tolist(), strict=True)]
    try:
        Path(path).write_text("\n".join(lines + body) + "\n", encoding="ascii")
    except OSError as exc:
        raise DataError(f"{path}: cannot write the PLY file: {exc}") from exc
    return len(v), len(f)


def load_map_features(path: str | Path) -> tuple[list[int], list[Feature]]:
    """The ids and world-frame features of a saved map.

    Parameters
    ----------
    path : str or Path
        A run folder (its ``map.sqlite``, else its ``map.json``), a ``map.sqlite`` or a
        ``map.json``.

    Raises
    ------
    DataError
        Nothing readable at ``path``.
    """
    import json

    from cans.kvdb.export import features_from_map_json, features_from_rows
    from cans.kvdb.persist import load_sqlite_store

    p = Path(path)
    if p.is_dir():
        for name in ("map.sqlite", "map.json"):
            if (p / name).is_file():
                p = p / name
                break
        else:
            raise DataError(f"{path}: no map.sqlite or map.json in this folder")
    if not p.is_file():
        raise DataError(f"{p}: no such map file")
    if p.suffix == ".json":
        try:
            data = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataError(f"{p}: cannot read the map: {exc}") from exc
        try:
            return features_from_map_json(data)
        except InputError as exc:
            raise DataError(f"{p}: {exc}") from None
    try:
        store = load_sqlite_store(p)
    except Exception as exc:  # StoreError and kin: one line naming the file
        raise DataError(f"{p}: cannot read the map: {exc}") from exc
    rows = store.rows()
    return [int(i) for i in rows.ids], features_from_rows(rows, store.metrics)
