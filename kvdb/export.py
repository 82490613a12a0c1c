"""Store rows as records: ``map.json`` (DESIGN.md "cans run writes") and Feature records.

Metric names follow DESIGN.md: ``x y z`` the centroid (world, metres), ``a b c`` the axis
magnitudes (metres), ``qx qy qz qw`` the quaternion (scalar last), any other name a channel
mean (``R G B L u v`` and the GIS metrics).
"""

from __future__ import annotations

import math

import numpy as np

from cans.config.errors import InputError
from cans.config.metrics import AXES, CENTROID, QUAT_XYZW
from cans.imaging.features import Feature
from cans.kvdb.store import Rows, Store

__all__ = ["features_from_map_json", "features_from_rows", "map_json"]

_GEOM = {
    "centroid": CENTROID,
    "axes": AXES,
    "quat_xyzw": QUAT_XYZW,
}
_FIXED = {n for names in _GEOM.values() for n in names}


def map_json(store: Store) -> dict:
    """Every live feature as ``{"features": [...]}`` in ascending id (the ``map.json`` layout).

    Each record holds ``id``, ``kind``, ``n_obs``, ``last_seen_s``, ``centroid``, ``axes`` and
    ``quat_xyzw`` (those whose metrics the store has), ``means`` (the other metrics) and
    ``sigmas`` (the uncertainty of every metric, by name). Plain Python types, JSON ready.
    """
    rows = store.rows()
    metrics = store.metrics
    col = {n: j for j, n in enumerate(metrics)}
    others = [n for n in metrics if n not in _FIXED]
    out = []
    for i in range(len(rows)):
        v = rows.values[i]
        s = rows.sigmas[i]
        rec: dict = {
            "id": int(rows.ids[i]),
            "kind": rows.kinds[i],
            "n_obs": int(rows.n_obs[i]),
            "last_seen_s": float(rows.last_seen[i]),
        }
        for key, names in _GEOM.items():
            if all(n in col for n in names):
                rec[key] = [float(v[col[n]]) for n in names]
        rec["means"] = {n: float(v[col[n]]) for n in others}
        rec["sigmas"] = {n: float(s[col[n]]) for n in metrics}
        out.append(rec)
    return {"features": out}


def features_from_rows(rows: Rows, metrics) -> list[Feature]:
    """:class:`~cans.imaging.features.Feature` records (world frame) of store rows.

    The store must have the centroid metrics ``x y z``; missing axes are 0, a missing
    quaternion the identity. Channel metrics become ``means``, uncertainties ``sigmas``.
    """
    metrics = tuple(metrics)
    col = {n: j for j, n in enumerate(metrics)}
    missing = [n for n in _GEOM["centroid"] if n not in col]
    if missing:
        raise InputError(f"metrics: features need the centroid metrics, missing {missing}")
    others = [n for n in metrics if n not in _FIXED]
    feats = []
    for i in range(len(rows)):
        v = rows.values[i]
        s = rows.sigmas[i]
        axes = [float(v[col[n]]) if n in col else 0.0 for n in _GEOM["axes"]]
        if all(n in col for n in _GEOM["quat_xyzw"]):
            q = np.array([v[col[n]] for n in _GEOM["quat_xyzw"]], dtype=float)
            norm = float(np.linalg.norm(q))
            q = q / norm if norm > 0 and math.isfinite(norm) else np.array([0.0, 0.0, 0.0, 1.0])
        else:
            q = np.array([0.0, 0.0, 0.0, 1.0])
        feats.append(
            Feature(
                kind=rows.kinds[i],
                centroid_m=np.array([v[col[n]] for n in _GEOM["centroid"]], dtype=float),
                axes_m=np.abs(np.array(axes)),
                quat_xyzw=q,
                means={n: float(v[col[n]]) for n in others},
                sigmas={n: float(s[col[n]]) for n in metrics},
            )
        )
    return feats


def features_from_map_json(data: dict) -> tuple[list[int], list[Feature]]:
    """The ids and :class:`~cans.imaging.features.Feature` records (world frame) of a
    ``map.json`` document (the layout :func:`map_json` writes).

    Raises
    ------
    InputError
        Not ``{"features": [...]}``, or a record without ``id``, ``kind`` or ``centroid`` or
        with values :class:`Feature` rejects (naming the record).
    """
    if not isinstance(data, dict) or not isinstance(data.get("features"), list):
        raise InputError('map.json: expected {"features": [...]}')
    ids, feats = [], []
    for k, rec in enumerate(data["features"]):
        try:
            fid = int(rec["id"])
            q = np.asarray(rec.get("quat_xyzw", [0.0, 0.0, 0.0, 1.0]), dtype=float)
            norm = float(np.linalg.norm(q))
            q = q / norm if norm > 0 and math.isfinite(norm) else np.array([0.0, 0.0, 0.0, 1.0])
            feats.append(
                Feature(
                    kind=rec["kind"],
                    centroid_m=np.asarray(rec["centroid"], dtype=float),
                    axes_m=np.abs(np.asarray(rec.get("axes", [0.0, 0.0, 0.0]), dtype=float)),
                    quat_xyzw=q,
                    means={str(n): float(v) for n, v in (rec.get("means") or {}).items()},
                    sigmas={str(n): float(v) for n, v in (rec.get("sigmas") or {}).items()},
                )
            )
        except (KeyError, TypeError, ValueError, InputError) as exc:
            raise InputError(f"map.json: feature record {k}: {exc}") from None
        ids.append(fid)
    return ids, feats
