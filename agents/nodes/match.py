"""The match agent (thesis Fig. IV.2, the SLAM & database interface): features → ``match/matches``.

For each frame's camera-frame features it takes the newest SLAM state (in lockstep: the state
predicted to this frame), globalises the features, defines search ranges, searches the store,
trims and gates (:func:`cans.slam.association.associate` with the linearised innovation gate
:func:`cans.slam.association.centroid_gate`), and publishes the pairs and the unmatched indices.
It only reads the store.

The per-frame work runs on arrays (:func:`feature_arrays` reads the message's records straight
into metric rows; :func:`cans.slam.association.globalise_values` and
:func:`cans.slam.association.associate_arrays`), without building :class:`Feature` objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import FeaturesMsg, MatchesMsg, SlamStateMsg
from cans.config.errors import InputError
from cans.slam.association import associate_arrays, centroid_gate, globalise_values

__all__ = ["FeatureArrays", "MatchAgent", "feature_arrays", "pose_of"]

_FIXED = {"x": 0, "y": 1, "z": 2, "a": 3, "b": 4, "c": 5, "qx": 6, "qy": 7, "qz": 8, "qw": 9}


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


class MatchAgent(Agent):
    """Associates each frame's features with the map in ``context.store`` (read only)."""

    name = "match"
    inputs = (Topic.FEATURES, Topic.STATE)
    outputs = (Topic.MATCHES,)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self.state: SlamStateMsg | None = None
        self.threshold = float(chi2.ppf(self.config.slam.gate_probability, df=3))
        self.last_association = None

    def setup(self) -> None:
        self.features = self.mailbox(Topic.FEATURES)
        self.states = self.mailbox(Topic.STATE)

    def warm_up(self) -> None:
        """Step a twin on a private bus with a throwaway map of two features and a frame that
        observes them, with and without a SLAM state (search, trim, gate): the association's
        first call, otherwise on the first frame with a map, is paid here."""
        from cans.imaging.features import Feature
        from cans.kvdb.store import Store
        from cans.slam.ukf import PoseUKF

        kv = self.config.kvdb
        extra = [n for n in kv.metrics if n not in _FIXED]
        feats = [
            Feature(
                kind=kind,
                centroid_m=np.array([0.1 * i, 0.0, 1.5]),
                axes_m=np.array([0.1, 0.08, 0.05]),
                quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                means={n: 0.5 for n in extra},
                sigmas={n: 0.01 for n in kv.metrics},
            )
            for i, kind in enumerate(("ellipsoid", "prism"))
        ]
        msg = FeaturesMsg.from_features(0.0, 0, feats)
        store = Store(kv.metrics, kv)
        cam = feature_arrays(msg, kv.metrics)
        store.add(cam.values, cam.sigmas, list(cam.kinds))
        st = PoseUKF(self.config.slam, np.eye(4), 0.0).state
        state = SlamStateMsg(
            stamp_s=0.0,
            position_m=st.position_m,
            velocity_mps=st.velocity_mps,
            quat_xyzw=st.quat_xyzw,
            angular_rate_rps=st.angular_rate_rps,
            covariance=st.covariance,
        )
        with self._shadow(store) as twin:
            twin.bus.publish(Topic.FEATURES, msg)
            twin.step(0.0)
            twin.bus.publish(Topic.STATE, state)
            twin.bus.publish(Topic.FEATURES, msg)
            twin.step(0.0)

    def step(self, now_s: float) -> bool:
        st = self.states.take()
        if st is not None:
            self.state = st
        msg = self.features.take()
        if msg is None:
            return False
        store = self.context.store
        metrics = list(store.metrics) if store is not None else list(self.config.kvdb.metrics)
        cam = feature_arrays(msg, metrics)
        n = len(cam)
        T = pose_of(self.state)
        gate = None
        sig = cam.sigmas
        if self.state is not None and n:
            P = self.state.covariance
            pos_sigma = float(np.sqrt(max(np.trace(P[:3, :3]) / 3, 0.0)))
            att_sigma = float(np.sqrt(max(np.trace(P[6:9, 6:9]) / 3, 0.0)))
            pose_sigma = pos_sigma + att_sigma * np.linalg.norm(cam.centroid_m, axis=1)
            sig = sig.copy()
            for j, name in enumerate(metrics):
                if name in ("x", "y", "z"):
                    sig[:, j] = np.hypot(sig[:, j], pose_sigma)
            r_var = self.config.slam.r_position

            def gate(obs, maps, _T=T, _P=P, _r=r_var):
                return centroid_gate(_T, _P, obs, maps, _r)

        if store is None or len(store) == 0 or not n:
            pairs = np.zeros((0, 2), np.int64)
            unmatched = np.arange(n, dtype=np.int64)
        else:
            res = associate_arrays(
                globalise_values(cam.values, metrics, T),
                sig,
                cam.kinds,
                cam.centroid_m,
                store,
                self.config.kvdb,
                gate=gate,
                gate_threshold=self.threshold,
            )
            self.last_association = res
            pairs, unmatched = res.pairs, res.unmatched
            self.counters["candidates"] += res.candidates
            self.counters["gated_out"] += res.gated_out
        self.counters["frames"] += 1
        self.counters["matched"] += len(pairs)
        self.counters["unmatched"] += len(unmatched)
        self.bus.publish(
            Topic.MATCHES,
            MatchesMsg(
                stamp_s=msg.stamp_s,
                frame_index=msg.frame_index,
                pairs=pairs.astype(np.int64),
                unmatched=unmatched.astype(np.int64),
            ),
        )
        return True
