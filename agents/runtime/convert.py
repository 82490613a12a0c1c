"""Conversions between bus messages and the libraries' arrays, shared by the agents.

- :func:`feature_arrays`: a :class:`~cans.agents.runtime.messages.FeaturesMsg` as metric rows
  for the store's columns;
- :func:`pose_of`: ``T_world_camera`` of a :class:`~cans.agents.runtime.messages.SlamStateMsg`;
- :func:`buffer_message`: one frame's observations as a ``kvdb/buffer`` message.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cans.agents.runtime.messages import BufferEntry, BufferEntryMsg, FeaturesMsg, SlamStateMsg
from cans.config.errors import InputError
from cans.config.metrics import AREA_CLASS, GEOMETRY
from cans.kvdb.store import KINDS

__all__ = [
    "FeatureArrays",
    "buffer_message",
    "correction_matrix",
    "correction_of",
    "feature_arrays",
    "map_pose_of",
    "pose_of",
]

#: Column of each geometric metric in the fixed part of a feature record.
_FIXED = {name: j for j, name in enumerate(GEOMETRY)}


@dataclass(frozen=True)
class FeatureArrays:
    """The features of one :class:`FeaturesMsg` as arrays, in the message's frame.

    Attributes
    ----------
    kinds : tuple of str
        ``"ellipsoid"`` or ``"prism"`` per feature.
    values : numpy.ndarray
        (n, m) metric values in the order of the ``metrics`` asked for (what
        :meth:`Feature.metric_values` gives; NaN for a channel the feature lacks), the quaternion
        normalised as :class:`Feature` does.
    sigmas : numpy.ndarray
        (n, m) their uncertainties (``Feature.sigmas``, 0 where missing).
    centroid_m : numpy.ndarray
        (n, 3) the centroids (metres).
    """

    kinds: tuple[str, ...]
    values: np.ndarray
    sigmas: np.ndarray
    centroid_m: np.ndarray

    def __len__(self) -> int:
        return len(self.kinds)


def feature_arrays(msg: FeaturesMsg, metrics) -> FeatureArrays:
    """Metric rows of every feature of ``msg`` (validated records) for the store ``metrics``."""
    if not isinstance(msg, FeaturesMsg):
        raise InputError(f"msg: expected a FeaturesMsg, got {type(msg).__name__}")
    names = list(metrics)
    recs = msg.features
    n, m = len(recs), len(names)
    fixed = np.empty((n, 10))
    if n:
        fixed[:, :3] = [r.centroid_m for r in recs]
        fixed[:, 3:6] = [r.axes_m for r in recs]
        fixed[:, 6:] = [r.quat_xyzw for r in recs]
        fixed[:, 6:] /= np.linalg.norm(fixed[:, 6:], axis=1, keepdims=True)
    other = [name for name in names if name not in _FIXED]
    # dict lookups through map() (in C): the per-frame cost is mostly these lookups
    nan = [np.nan] * len(other)
    means = np.array([list(map(r.means.get, other, nan)) for r in recs]).reshape(n, len(other))
    values = np.empty((n, m))
    j_other = 0
    for j, name in enumerate(names):
        if name in _FIXED:
            values[:, j] = fixed[:, _FIXED[name]]
        else:
            values[:, j] = means[:, j_other]
            j_other += 1
    if AREA_CLASS in names:  # ellipsoids and prisms have no class (-1); areas get theirs later
        kinds = [r.kind for r in recs]
        if any(k != "area" for k in kinds):
            values[np.array([k != "area" for k in kinds]), names.index(AREA_CLASS)] = -1.0
    zero = [0.0] * m
    sigmas = np.array([list(map(r.sigmas.get, names, zero)) for r in recs], dtype=float)
    return FeatureArrays(
        kinds=tuple(r.kind for r in recs),
        values=values,
        sigmas=sigmas.reshape(n, m),
        centroid_m=fixed[:, :3].copy(),
    )


def pose_of(state: SlamStateMsg | None) -> np.ndarray:
    """(4, 4) ``T_world_camera`` of a state message (identity when there is none yet)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    if state is not None:
        T[:3, :3] = Rotation.from_quat(state.quat_xyzw).as_matrix()
        T[:3, 3] = state.position_m
    return T


def correction_matrix(position_m: Any, quat_xyzw: Any) -> np.ndarray | None:
    """(4, 4) a loop closer's correction ``C`` from its translation (3,) m and rotation
    (quaternion xyzw), or None when it is the identity (callers then keep the online pose,
    bit for bit)."""
    q, t = np.asarray(quat_xyzw, dtype=float), np.asarray(position_m, dtype=float)
    if not t.any() and q[3] == 1.0 and not q[:3].any():
        return None
    from scipy.spatial.transform import Rotation

    C = np.eye(4)
    C[:3, :3] = Rotation.from_quat(np.array(q)).as_matrix()
    C[:3, 3] = t
    return C


def correction_of(state: SlamStateMsg | None) -> np.ndarray | None:
    """:func:`correction_matrix` of the correction a state carries (None: identity or no
    state)."""
    if state is None:
        return None
    return correction_matrix(state.correction_position_m, state.correction_quat_xyzw)


def map_pose_of(state: SlamStateMsg | None) -> tuple[np.ndarray, np.ndarray | None]:
    """``T_world_camera`` in the map's world and the state covariance expressed there.

    The map is built in the loop closer's corrected world: the pose is ``C · T_online``
    (:func:`correction_of`), and the covariance's world-frame blocks (position, velocity and
    the attitude error, a world-frame perturbation) are rotated by ``C``'s rotation (the
    body-frame rate block is not). Without a correction: :func:`pose_of` and the covariance
    as they are. ``(T (4, 4), P (12, 12) or None)``.
    """
    T = pose_of(state)
    if state is None:
        return T, None
    C = correction_of(state)
    P = np.asarray(state.covariance)
    if C is None:
        return T, P
    J = np.eye(12)
    for k in range(3):
        J[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = C[:3, :3]
    return C @ T, J @ P @ J.T


def buffer_message(
    stamp_s: float,
    metrics: list[str],
    feature_ids: np.ndarray,
    kinds: list[str],
    values: np.ndarray,
    sigmas: np.ndarray,
) -> BufferEntryMsg:
    """The ``kvdb/buffer`` message of one frame's observations (one entry per row).

    The rows come from validated features and the store's metric list: ``feature_ids`` int64
    >= -1, ``kinds`` of :data:`cans.kvdb.store.KINDS`, ``values`` and ``sigmas`` finite (n, m)
    float64 with ``sigmas`` >= 0, ``metrics`` distinct names. Those are what the message schema
    checks, so the message is built without validating every entry again (a test checks that it
    equals the validated message); receivers validate it when they decode it.
    """
    ids = np.asarray(feature_ids, dtype=np.int64)
    vals = np.ascontiguousarray(values, dtype=np.float64)
    sigs = np.ascontiguousarray(sigmas, dtype=np.float64)
    n, m = vals.shape
    if (
        ids.shape != (n,)
        or sigs.shape != (n, m)
        or len(kinds) != n
        or len(metrics) != m
        or len(set(metrics)) != m
        or (n and ids.min() < -1)
        or not np.isfinite(vals).all()
        or not (np.isfinite(sigs).all() and (sigs >= 0).all())
        or any(k not in KINDS for k in kinds)
    ):
        raise InputError("buffer_message: inconsistent or non-finite buffer rows")
    vals.flags.writeable = False
    sigs.flags.writeable = False
    names = list(metrics)
    entries = [
        BufferEntry.model_construct(
            feature_id=int(ids[i]),
            kind=kinds[i],
            metric_names=names,
            values=vals[i],
            sigmas=sigs[i],
            n_obs=1,
        )
        for i in range(n)
    ]
    return BufferEntryMsg.model_construct(stamp_s=float(stamp_s), entries=entries)
