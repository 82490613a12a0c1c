"""Data association through the map store (thesis Fig. IV.2: the SLAM & database interface agent).

For the features of one frame:

1. *globalise*: move them from the camera frame into the world with the predicted pose
   ``T_world_camera`` (centroid ``R c + p``, orientation ``R · R_feature``; sizes and channel means
   unchanged);
2. *define search range* with :func:`cans.kvdb.ops.define_search_range` (observed uncertainty,
   database uncertainty and metric weights); the centroid uncertainty is first combined with the
   pose uncertainty projected to the feature (position σ plus attitude σ × range);
3. *search* the store for every box at once, same kind only (areas: also the same class,
   ``area_class``, exactly, and parts of the same surface,
   :func:`cans.kvdb.geometry.planes_overlap`, in place of the innovation gate);
4. *trim*: order the candidates by the trim distance of :mod:`cans.kvdb.ops` and keep the first
   that passes the innovation gate (squared Mahalanobis distance of the centroid under the
   filter's predicted covariance, below the chi-square quantile of ``gate_probability``);
5. one-to-one: when two observations pick the same map feature, the closer keeps it and the
   other tries its next candidate (areas excepted: every part of a surface seen in a frame
   takes its best map area, several parts the same one).

Observations left without a match become new map features.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from cans.config.errors import InputError
from cans.config.kvdb import KvdbConfig
from cans.config.metrics import AREA_CLASS, CENTROID, QUAT_XYZW
from cans.config.validation import check_array
from cans.imaging.features import Feature
from cans.kvdb.geometry import planes_overlap
from cans.kvdb.ops import define_search_range
from cans.slam.ukf import _quat_from_matrix

__all__ = [
    "Association",
    "associate",
    "associate_arrays",
    "centroid_gate",
    "globalise",
    "globalise_values",
    "observation_arrays",
]

#: Store metrics that change with the frame: the centroid and the orientation quaternion.
_XYZ = CENTROID
_QUAT = QUAT_XYZW
_KIND_CODES = {"ellipsoid": 0, "prism": 1, "area": 2}
#: Kinds the innovation gate does not apply to: an area's observed centroid is that of the
#: visible part of its surface, which moves with the view far beyond the pose uncertainty
#: (its search range carries that, :mod:`cans.imaging.areas`); areas never update the pose.
_UNGATED = np.array([False, False, True])
_AREA_COLS = (CENTROID, ("a", "b", "c"), QUAT_XYZW)


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton products ``p ⊗ q`` of a (4,) quaternion with (n, 4) ones (scalar last)."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ],
        axis=1,
    )


def _rotate_quats(R: np.ndarray, q: np.ndarray) -> np.ndarray:
    """World quaternions (n, 4) ``R · q_i``, unit, scalar last and >= 0."""
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    out = _quat_mul(_quat_from_matrix(np.ascontiguousarray(R)), qn)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 3] < 0] *= -1.0
    return out


def globalise(features: Sequence[Feature], T_world_camera: np.ndarray) -> list[Feature]:
    """Features moved from the camera frame into the world frame (new objects; inputs untouched).

    Parameters
    ----------
    features : sequence of Feature
        Camera-frame features.
    T_world_camera : numpy.ndarray
        (4, 4) pose of the camera in the world.
    """
    T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
    feats = list(features)
    for f in feats:
        if not isinstance(f, Feature):
            raise InputError(f"features: expected Feature objects, got {type(f).__name__}")
    if not feats:
        return []
    R, t = T[:3, :3], T[:3, 3]
    c = np.array([f.centroid_m for f in feats]) @ R.T + t
    q = _rotate_quats(R, np.array([f.quat_xyzw for f in feats]))
    return [replace(f, centroid_m=c[i], quat_xyzw=q[i]) for i, f in enumerate(feats)]


def globalise_values(
    values: np.ndarray, metrics: Sequence[str], T_world_camera: np.ndarray
) -> np.ndarray:
    """Camera-frame metric rows (n, m) moved into the world frame (a new array).

    The centroid columns ``x y z`` become ``R c + p`` and the quaternion columns
    ``qx qy qz qw`` the world orientation ``R · q`` (unit, scalar last and >= 0, as
    :func:`globalise` gives them); the other metrics (sizes, channel means) do not depend on
    the frame. The array form of :func:`globalise`, for the agents' per-frame work.

    Parameters
    ----------
    values : numpy.ndarray
        (n, m) float64 metric values in the order of ``metrics``, camera optical frame.
    metrics : sequence of str
        Column names; the centroid needs all of ``x y z`` and the orientation all of
        ``qx qy qz qw`` when any of them is present.
    T_world_camera : numpy.ndarray
        (4, 4) pose of the camera in the world.
    """
    names = list(metrics)
    v = check_array(values, "values", shape=(None, len(names)))
    T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
    out = v.copy()
    R, t = T[:3, :3], T[:3, 3]
    for group in (_XYZ, _QUAT):
        present = [c in names for c in group]
        if any(present) and not all(present):
            raise InputError(f"metrics: expected all of {list(group)} or none, got {names}")
    if len(v) and "x" in names:
        cols = [names.index(c) for c in _XYZ]
        out[:, cols] = v[:, cols] @ R.T + t
    if len(v) and "qx" in names:
        cols = [names.index(c) for c in _QUAT]
        out[:, cols] = _rotate_quats(R, v[:, cols])
    return out


def observation_arrays(
    features: Sequence[Feature],
    metrics: Sequence[str],
    pose_sigma_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Metric values (n, m) and uncertainties (n, m) of world-frame features.

    ``pose_sigma_m`` (n,) is combined (root sum of squares) into the centroid uncertainties.
    """
    n, m = len(features), len(metrics)
    vals = np.array([f.metric_values(metrics) for f in features]).reshape(n, m)
    sig = np.array([[f.sigmas.get(name, 0.0) for name in metrics] for f in features]).reshape(n, m)
    if pose_sigma_m is not None:
        ps = check_array(pose_sigma_m, "pose_sigma_m", shape=(n,), finite=True)
        for j, name in enumerate(metrics):
            if name in CENTROID:
                sig[:, j] = np.hypot(sig[:, j], ps)
    return vals, sig


def centroid_gate(
    T_world_camera: np.ndarray,
    covariance: np.ndarray,
    obs_camera_m: np.ndarray,
    map_world_m: np.ndarray,
    r_var_m2: float,
) -> np.ndarray:
    """Squared Mahalanobis distance of observed centroids against map centroids, linearised.

    The measurement is ``z = Rᵀ (m − p)``; with the state's position ``p`` and world-frame
    attitude error ``θ`` (``R = exp(θ) R̂``), ``∂z/∂p = −R̂ᵀ`` and ``∂z/∂θ = R̂ᵀ [m − p]×``. The
    innovation covariance is ``S = J P Jᵀ + r I`` with ``P`` the (p, θ) block of the 12×12
    state covariance (order ``p v θ ω``).

    Returns
    -------
    numpy.ndarray
        (k,) squared distances; compare with a chi-square quantile of 3 degrees of freedom.
    """
    T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
    P = check_array(covariance, "covariance", shape=(12, 12), finite=True)
    z = check_array(obs_camera_m, "obs_camera_m", shape=(None, 3), finite=True)
    m = check_array(map_world_m, "map_world_m", shape=(len(z), 3), finite=True)
    R, p = T[:3, :3], T[:3, 3]
    idx = [0, 1, 2, 6, 7, 8]
    Pp = P[np.ix_(idx, idx)]
    k = len(z)
    if k == 0:
        return np.empty(0)
    d = m - p
    # J_i = Rᵀ [−I, [d_i]×], all k at once: (k, 3, 6)
    skew = np.zeros((k, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -d[:, 2], d[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = d[:, 2], -d[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -d[:, 1], d[:, 0]
    J = np.empty((k, 3, 6))
    J[:, :, :3] = -R.T
    J[:, :, 3:] = R.T @ skew
    S = J @ Pp @ J.transpose(0, 2, 1)
    S[:, [0, 1, 2], [0, 1, 2]] += r_var_m2
    r = z - d @ R
    return np.einsum("ki,ki->k", r, np.linalg.solve(S, r[:, :, None])[:, :, 0])


@dataclass(frozen=True)
class Association:
    """The result of :func:`associate`.

    Attributes
    ----------
    pairs : numpy.ndarray
        int64 (k, 2): (observation index, map feature id).
    unmatched : numpy.ndarray
        int64 (u,) observation indices without a match.
    candidates : int
        Candidates returned by the store searches (summed over observations).
    gated_out : int
        Candidates rejected by the innovation gate.
    """

    pairs: np.ndarray
    unmatched: np.ndarray
    candidates: int
    gated_out: int


def associate(
    features_world: Sequence[Feature],
    features_camera: Sequence[Feature],
    store,
    config: KvdbConfig,
    *,
    gate: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    gate_threshold: float = np.inf,
    pose_sigma_m: np.ndarray | None = None,
    max_candidates: int = 8,
) -> Association:
    """Match world-frame observations to map features (module docstring).

    Parameters
    ----------
    features_world, features_camera : sequence of Feature
        The same observations, globalised and in the camera frame (for the gate).
    store : cans.kvdb.Store
        The map (read only here).
    config : KvdbConfig
        Database uncertainties.
    gate : callable, optional
        ``gate(obs_camera (k, 3), map_world (k, 3)) -> d² (k,)`` (e.g. :meth:`PoseUKF.innovations`).
    gate_threshold : float
        Largest accepted squared Mahalanobis distance.
    pose_sigma_m : numpy.ndarray, optional
        (n,) pose uncertainty at each observation, added to the centroid search half-widths.
    max_candidates : int
        Candidates kept per observation for the one-to-one assignment.
    """
    n = len(features_world)
    if len(features_camera) != n:
        raise InputError(
            f"features_camera: expected {n} features like features_world, got {len(features_camera)}"
        )
    if n == 0 or len(store) == 0:
        return Association(np.zeros((0, 2), np.int64), np.arange(n, dtype=np.int64), 0, 0)
    metrics = list(store.metrics)
    vals, sig = observation_arrays(features_world, metrics, pose_sigma_m)
    obs = np.array([f.centroid_m for f in features_camera]).reshape(n, 3)
    return associate_arrays(
        vals,
        sig,
        [f.kind for f in features_world],
        obs,
        store,
        config,
        gate=gate,
        gate_threshold=gate_threshold,
        max_candidates=max_candidates,
    )


def associate_arrays(
    values: np.ndarray,
    sigmas: np.ndarray,
    kinds: Sequence[str],
    obs_camera_m: np.ndarray,
    store,
    config: KvdbConfig,
    *,
    gate: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    gate_threshold: float = np.inf,
    max_candidates: int = 8,
) -> Association:
    """:func:`associate` on arrays: the agents' per-frame form (no :class:`Feature` objects).

    Parameters
    ----------
    values, sigmas : numpy.ndarray
        (n, m) world-frame metric values (NaN: the feature lacks the metric) and their
        uncertainties (>= 0, the pose uncertainty already combined into ``x y z``), columns in
        the order of ``store.metrics`` (:func:`observation_arrays`, :func:`globalise_values`).
    kinds : sequence of str
        ``"ellipsoid"`` or ``"prism"`` per observation.
    obs_camera_m : numpy.ndarray
        (n, 3) the observed centroids in the camera frame (what the gate compares).
    store, config, gate, gate_threshold, max_candidates
        As in :func:`associate`.

    Notes
    -----
    Every candidate of every observation is ranked at once: the candidates of the same kind
    that pass the gate are sorted by (observation, trim distance, id) and the first
    ``max_candidates`` of each observation kept; then the greedy one-to-one assignment.
    """
    metrics = list(store.metrics)
    m = len(metrics)
    vals = check_array(values, "values", shape=(None, m))
    n = vals.shape[0]
    sig = check_array(sigmas, "sigmas", shape=(n, m), finite=True)
    obs_cam = check_array(obs_camera_m, "obs_camera_m", shape=(n, 3), finite=True)
    kl = list(kinds)
    if len(kl) != n or any(k not in _KIND_CODES for k in kl):
        raise InputError(f"kinds: expected {n} of {tuple(_KIND_CODES)}, got {kl!r}")
    if int(max_candidates) < 1:
        raise InputError(f"max_candidates: expected >= 1, got {max_candidates!r}")
    if n == 0 or len(store) == 0:
        return Association(np.zeros((0, 2), np.int64), np.arange(n, dtype=np.int64), 0, 0)
    lo, hi = define_search_range(vals, sig, metrics, config)
    flat, off = store.search_many_flat(lo, hi)
    w = np.array([config.weights.get(name, 1.0) for name in metrics])
    db = np.array([config.uncertainty.get(name, config.gis_uncertainty) for name in metrics])
    scale = np.sqrt(sig**2 + db**2)
    weights = w / np.where(scale > 0, scale, 1.0)
    xyz = [metrics.index(c) for c in _XYZ]
    obs_kind = np.array([_KIND_CODES[k] for k in kl], dtype=np.int8)
    owner = np.repeat(np.arange(n), np.diff(off))
    n_cand = 0
    gated = 0
    first = np.zeros(
        n + 1, np.int64
    )  # ranked candidates of observation i: cand[first[i]:first[i + 1]]
    cand_d2 = np.empty(0)
    cand_id = np.empty(0, np.int64)
    if len(flat):
        # one read of every candidate row, then all observations' candidates ranked at once
        uniq, inv = np.unique(flat, return_inverse=True)
        rows = store.get(uniq)
        kinds_u = np.array([_KIND_CODES[k] for k in rows.kinds], dtype=np.int8)
        same = kinds_u[inv] == obs_kind[owner]
        vals_c = rows.values[inv]
        if AREA_CLASS in metrics:  # areas of different classes never match (NaN: no class)
            jc = metrics.index(AREA_CLASS)
            same &= vals_c[:, jc] == vals[owner, jc]
        diff = (vals_c - vals[owner]) * weights[owner]
        diff = np.where(np.isnan(diff), 0.0, diff)
        d2_all = np.einsum("ij,ij->i", diff, diff)
        keep = same.copy()
        area = keep & (obs_kind[owner] == _KIND_CODES["area"])
        if area.any():
            # areas: parts of one surface only (their search range is wide, see the notes)
            sel = np.flatnonzero(area)
            c, h, q = _AREA_COLS
            col = [[metrics.index(n) for n in names] for names in (c, h, q)]
            o, mp = vals[owner[sel]], vals_c[sel]
            ok = planes_overlap(
                o[:, col[0]], o[:, col[1]], o[:, col[2]], mp[:, col[0]], mp[:, col[1]],
                mp[:, col[2]], config.area_max_angle_deg, config.area_max_offset_m,
            )  # fmt: skip
            keep[sel[~ok]] = False
        if gate is not None and keep.any():
            sel = np.flatnonzero(keep & ~_UNGATED[obs_kind[owner]])
            if len(sel):
                m2 = np.asarray(gate(obs_cam[owner[sel]], vals_c[sel][:, xyz]), dtype=float)
                ok = m2 <= gate_threshold
                gated = int((~ok).sum())
                keep[sel[~ok]] = False
        n_cand = int(same.sum())
        sel = np.flatnonzero(keep)
        order = sel[np.lexsort((flat[sel], d2_all[sel], owner[sel]))]
        own = owner[order]
        start = np.searchsorted(own, np.arange(n + 1))
        rank = np.arange(len(order)) - start[own]
        order = order[rank < max_candidates]
        area_obs = obs_kind[owner[order]] == _KIND_CODES["area"]
        if area_obs.any():
            # several parts of one surface in a frame (split by what stands in front of it)
            # all belong to its map area: each area takes its best candidate, not one to one
            a_order = order[area_obs]
            a_own = owner[a_order]
            best = np.r_[True, a_own[1:] != a_own[:-1]]
            area_pairs = list(zip(a_own[best].tolist(), flat[a_order][best].tolist(), strict=True))
            order = order[~area_obs]
        else:
            area_pairs = []
        first = np.searchsorted(owner[order], np.arange(n + 1))
        cand_d2 = d2_all[order]
        cand_id = flat[order]
    else:
        area_pairs = []
    pairs = _assign_one_to_one(n, first.tolist(), cand_d2.tolist(), cand_id.tolist())
    pairs = sorted(pairs + area_pairs)
    matched = np.zeros(n, bool)
    pair_arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    matched[pair_arr[:, 0]] = True
    unmatched = np.flatnonzero(~matched).astype(np.int64)
    return Association(pair_arr, unmatched, n_cand, gated)


def _assign_one_to_one(
    n: int, first: list[int], d2: list[float], ids: list[int]
) -> list[tuple[int, int]]:
    """Greedy one-to-one assignment: each observation takes its best candidate that no closer
    observation holds (ties: the smaller observation index); a displaced observation tries its
    next candidate. Returns (observation, id) pairs sorted by observation."""
    taken: dict[int, tuple[float, int]] = {}
    pointer = list(first[:n])
    pending = list(range(n))
    while pending:
        i = pending.pop()
        end = first[i + 1]
        while pointer[i] < end:
            dist, fid = d2[pointer[i]], ids[pointer[i]]
            holder = taken.get(fid)
            if holder is None or dist < holder[0] or (dist == holder[0] and i < holder[1]):
                taken[fid] = (dist, i)
                if holder is not None:
                    pointer[holder[1]] += 1
                    pending.append(holder[1])
                break
            pointer[i] += 1
    return sorted((i, fid) for fid, (_, i) in taken.items())
