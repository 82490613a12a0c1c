"""Association precision and recall against the synthetic scene's ground-truth labels.

The question (issue 16 item 1; thesis III.A.4: the GIS metrics "make features unique"): do
the GIS metrics in the store make data association more precise? :func:`evaluate_association`
runs the SLAM & database interface of Fig. IV.2 over the frames of a synthetic run for several
store metric sets at once, on the same features, and scores every association:

1. imaging (:class:`cans.imaging.pipeline.ImagingPipeline`) gives each frame's features; an
   ellipsoid's true object is the ground-truth label of most of its segment's valid pixels
   (``labels_gt``; -1 background, or a purity below ``min_purity``: not scored);
2. the features are globalised with the frame's *true* pose (the association is measured
   apart from the SLAM error), optionally offset by a random ``pose_error_m`` (a localisation
   error of known size), their centroid σ combined with ``pose_sigma_m``;
3. for each metric set: :func:`cans.slam.association.associate_arrays` (search ranges,
   batched search, trim; no innovation gate, as without a filter) against that set's store,
   then the matched and new features go through the buffer into the store
   (:func:`cans.kvdb.ops.dbutil_cycle`, one cycle per frame; no merges and no pruning);
4. a map feature's object is the most frequent true object of the observations it took.

Scores over the scored ellipsoid observations: *precision* = matches to a map feature of the
same object / all matches; *recall* = those correct matches / the observations whose object
already had a map feature when they were made (a new feature for a mapped object is a miss);
``features_per_object`` = map ellipsoids with an object / distinct objects mapped.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cans.config.errors import InputError

__all__ = ["evaluate_association"]


def _truth_of(labels: np.ndarray, valid: np.ndarray, gt: np.ndarray, label: int, purity: float):
    m = (labels == label) & valid
    vals, counts = np.unique(gt[m], return_counts=True)
    if counts.size == 0:
        return -1
    k = int(np.argmax(counts))
    if vals[k] < 0 or counts[k] < purity * counts.sum():
        return -1
    return int(vals[k])


def evaluate_association(
    seed: int,
    metric_sets: Mapping[str, Sequence[str]],
    *,
    frames: int = 150,
    step: int = 1,
    config: Any = None,
    kvdb_overrides: Mapping[str, Mapping[str, Any]] | None = None,
    pose_sigma_m: float = 0.01,
    pose_error_m: float = 0.0,
    min_purity: float = 0.5,
) -> dict[str, dict[str, float]]:
    """Score the association of each metric set on ``synthetic:seed`` (module docstring).

    Parameters
    ----------
    seed : int
        Synthetic scene and trajectory seed.
    metric_sets : mapping of str to sequence of str
        Name -> store metrics (each must contain ``x y z a b c qx qy qz qw``).
    frames, step : int
        Frames ``0, step, ...`` below ``frames``.
    config : CansConfig, optional
        Imaging and kvdb settings (defaults when omitted).
    kvdb_overrides : mapping, optional
        Name -> fields of :class:`~cans.config.kvdb.KvdbConfig` replaced for that set (for
        example ``{"uncertainty": {...}}``).
    pose_sigma_m : float
        Pose uncertainty combined into the centroid σ, metres.
    pose_error_m : float
        Standard deviation of a random translation (seeded, drawn per frame and axis) added to
        the true pose before globalising: a localisation error, which makes the association
        ambiguous where the true pose does not.
    min_purity : float
        Share of a segment's pixels its true object needs.

    Returns
    -------
    dict
        Name -> ``precision``, ``recall``, ``matches``, ``scored``, ``wrong``, ``missed``,
        ``features_per_object``, ``map_ellipsoids``.
    """
    from cans.config import CansConfig
    from cans.imaging.pipeline import ImagingPipeline
    from cans.imaging.sources.synthetic import SyntheticSource
    from cans.kvdb.ops import Buffer, dbutil_cycle
    from cans.kvdb.store import Store
    from cans.slam.association import associate_arrays, globalise_values

    cfg = config or CansConfig()
    fixed = ("x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw")
    for name, ms in metric_sets.items():
        if not all(f in ms for f in fixed):
            raise InputError(f"metric_sets[{name!r}]: expected all of {list(fixed)}, got {ms}")
    src = SyntheticSource(int(seed), cfg, frames=int(frames))
    rng = np.random.default_rng([int(seed), 1616])
    pipe = ImagingPipeline(cfg)
    state = {}
    for name, ms in metric_sets.items():
        kv = cfg.kvdb.model_copy(
            update={"metrics": list(ms), **dict((kvdb_overrides or {}).get(name, {}))}
        )
        kv = type(kv).model_validate(kv.model_dump())  # validated like a config file
        state[name] = {
            "metrics": list(ms),
            "kv": kv,
            "store": Store(list(ms), kv),
            "buffer": Buffer(list(ms)),
            "truth": {},  # map id -> Counter of true objects
            "matches": 0,
            "correct": 0,
            "wrong": 0,
            "missed": 0,
            "scored": 0,
            "mappable": 0,
        }
    for k in range(0, int(frames), int(step)):
        frame = src.frame(k)
        res = pipe.process(frame)
        feats = [f for f in res.features if f.kind == "ellipsoid"]
        if not feats:
            continue
        valid = frame.depth_m > 0
        truth = np.array(
            [_truth_of(res.labels, valid, frame.labels_gt, f.label, min_purity) for f in feats]
        )
        T = frame.T_world_camera_gt.copy()
        if pose_error_m > 0:
            T[:3, 3] += rng.normal(0.0, pose_error_m, 3)
        cam = np.array([f.centroid_m for f in feats])
        for st in state.values():
            ms = st["metrics"]
            v = np.array([f.metric_values(ms) for f in feats], dtype=float)
            s = np.array([[f.sigmas.get(n, 0.0) for n in ms] for f in feats], dtype=float)
            for j, n in enumerate(ms):
                if n in ("x", "y", "z"):
                    s[:, j] = np.hypot(s[:, j], pose_sigma_m)
            vw = globalise_values(v, ms, T)
            store = st["store"]
            mapped = {o for c in st["truth"].values() for o in c}
            assoc = associate_arrays(vw, s, ["ellipsoid"] * len(feats), cam, store, st["kv"])
            ids = np.full(len(feats), -1, np.int64)
            if len(assoc.pairs):
                ids[assoc.pairs[:, 0]] = assoc.pairs[:, 1]
            for i, t in enumerate(truth):
                if t < 0:
                    continue
                st["scored"] += 1
                known = t in mapped
                st["mappable"] += known
                if ids[i] >= 0:
                    st["matches"] += 1
                    c = st["truth"].get(int(ids[i]))
                    if c and c.most_common(1)[0][0] == t:
                        st["correct"] += 1
                    else:
                        st["wrong"] += 1
                elif known:
                    st["missed"] += 1
            buf = st["buffer"]
            buf.add(vw, s, ["ellipsoid"] * len(feats), ids, stamp_s=float(frame.stamp_s))
            cycle = dbutil_cycle(store, buf)
            # the ids the observations ended in: a matched one keeps its id; a new one is in
            # the new feature nearest to it (the collapse may have grouped several)
            new_ids = cycle["new_ids"]
            if len(new_ids):
                xyz = [ms.index(c) for c in ("x", "y", "z")]
                new_xyz = store.get(new_ids).values[:, xyz]
            for i, t in enumerate(truth):
                fid = int(ids[i])
                if fid < 0 and len(new_ids):
                    d = np.linalg.norm(new_xyz - vw[i, xyz], axis=1)
                    fid = int(new_ids[int(np.argmin(d))])
                if fid >= 0 and t >= 0:
                    st["truth"].setdefault(fid, Counter())[int(t)] += 1
    out: dict[str, dict[str, float]] = {}
    for name, st in state.items():
        objs = [c.most_common(1)[0][0] for c in st["truth"].values() if c]
        out[name] = {
            "precision": st["correct"] / st["matches"] if st["matches"] else float("nan"),
            "recall": st["correct"] / st["mappable"] if st["mappable"] else float("nan"),
            "matches": st["matches"],
            "scored": st["scored"],
            "wrong": st["wrong"],
            "missed": st["missed"],
            "features_per_object": len(objs) / len(set(objs)) if objs else float("nan"),
            "map_ellipsoids": len(st["store"]),
        }
    return out
