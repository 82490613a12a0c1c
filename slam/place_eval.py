"""Relocalise every k-th frame of a finished run against the map that run saved.

A measurement harness for :mod:`cans.slam.place` on real pipeline output: the map's ellipsoids
(``map.json``) form the :class:`~cans.slam.place.PlaceIndex`; each queried frame's ellipsoids in
the camera frame (``features.jsonl``, written by ``cans run --dump-features``) are placed with
:func:`~cans.slam.place.recognise_place`, and the placed camera pose is compared with a
reference pose in the map's frame: the ground truth moved into the map's world by the Umeyama
alignment of the run's trajectory (when ground truth is given), else the run's own trajectory.
A run folder and a query run folder may differ (frames of another scene must not be placed).
Colour is compared in the features' CIE L u v means. No estimate uses the ground truth.

From the shell::

    cans run --source synthetic:0 --out R0 --dump-features
    .venv/bin/python -m cans.slam.place_eval R0 --gt synthetic:0
    .venv/bin/python -m cans.slam.place_eval R0 --query R1     # another scene: nothing placed
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cans.slam.evaluation import read_tum_trajectory, umeyama_alignment
from cans.slam.place import PlaceIndex, PlaceParams, recognise_place

__all__ = ["map_index", "relocalise_frames"]


def _colour(m: dict) -> list[float]:
    return [m["L"], m["u"], m["v"]]


def map_index(run_dir: str | Path, params: PlaceParams | None = None) -> PlaceIndex:
    """:class:`PlaceIndex` of the ellipsoids in ``run_dir/map.json``."""
    feats = json.loads((Path(run_dir) / "map.json").read_text())["features"]
    ell = [f for f in feats if f["kind"] == "ellipsoid"]
    return PlaceIndex(
        np.array([f["centroid"] for f in ell]).reshape(-1, 3),
        np.array([f["axes"] for f in ell]).reshape(-1, 3),
        np.array([_colour(f["means"]) for f in ell]).reshape(-1, 3),
        params,
    )


def relocalise_frames(
    index: PlaceIndex,
    query_dir: str | Path,
    *,
    step: int = 5,
    reference: np.ndarray | None = None,
) -> dict:
    """Place every ``step``-th frame of ``query_dir/features.jsonl``; summary figures.

    Parameters
    ----------
    index : PlaceIndex
    query_dir : path
        A run folder with ``features.jsonl``.
    step : int
    reference : numpy.ndarray, optional
        (n, 4, 4) reference ``T_map_camera`` of every frame of the query run; errors are
        reported when given.
    """
    lines = (Path(query_dir) / "features.jsonl").read_text().splitlines()
    out = {"queried": 0, "placed": 0, "within_5cm_2deg": 0, "beyond_20cm": 0}
    dp, dr, ms, inl = [], [], [], []
    for k in range(0, len(lines), step):
        fr = [f for f in json.loads(lines[k])["features"] if f["kind"] == "ellipsoid"]
        if len(fr) < 3:
            continue
        out["queried"] += 1
        t0 = time.perf_counter()
        m = recognise_place(
            index,
            np.array([f["centroid"] for f in fr]),
            np.array([f["axes"] for f in fr]),
            np.array([_colour(f["metrics"]) for f in fr]),
        )
        ms.append((time.perf_counter() - t0) * 1e3)
        if m is None:
            continue
        out["placed"] += 1
        inl.append(m.inliers)
        if reference is not None:
            ref = reference[k]
            e_p = float(np.linalg.norm(m.T_map_query[:3, 3] - ref[:3, 3]))
            e_r = float(
                np.degrees(Rotation.from_matrix(m.T_map_query[:3, :3].T @ ref[:3, :3]).magnitude())
            )
            dp.append(e_p)
            dr.append(e_r)
            out["within_5cm_2deg"] += e_p < 0.05 and e_r < 2.0
            out["beyond_20cm"] += e_p > 0.2
    if dp:
        out.update(
            position_error_median_m=float(np.median(dp)),
            position_error_p90_m=float(np.percentile(dp, 90)),
            position_error_max_m=float(np.max(dp)),
            rotation_error_median_deg=float(np.median(dr)),
            rotation_error_max_deg=float(np.max(dr)),
        )
    if inl:
        out["inliers_median"] = float(np.median(inl))
    if ms:
        out["query_median_ms"] = float(np.median(ms))
    return out


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cans.slam.place_eval", description=__doc__)
    ap.add_argument("run", help="run folder whose map.json is the map")
    ap.add_argument("--query", help="run folder whose features.jsonl is queried (default: run)")
    ap.add_argument("--gt", help="ground truth of the query run (a source, e.g. synthetic:0)")
    ap.add_argument("--step", type=int, default=5)
    a = ap.parse_args(argv)
    query = Path(a.query or a.run)
    ref = None
    traj = read_tum_trajectory(query / "trajectory.tum")
    poses = np.tile(np.eye(4), (len(traj), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(traj.quat_xyzw).as_matrix()
    poses[:, :3, 3] = traj.positions_m
    if a.gt:
        from cans.imaging.sources import open_source

        with open_source(a.gt, frames=len(traj)) as src:
            gt = np.array([f.T_world_camera_gt for f in src])
        R, t, _ = umeyama_alignment(gt[:, :3, 3], traj.positions_m)  # truth -> the map's world
        ref = gt.copy()
        ref[:, :3, :3] = R @ gt[:, :3, :3]
        ref[:, :3, 3] = gt[:, :3, 3] @ R.T + t
    elif a.query is None:
        ref = poses
    print(json.dumps(relocalise_frames(map_index(a.run), query, step=a.step, reference=ref)))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
