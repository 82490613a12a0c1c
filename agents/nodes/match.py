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

import numpy as np
from scipy.stats import chi2

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.convert import feature_arrays, map_pose_of
from cans.agents.runtime.messages import FeaturesMsg, MatchesMsg, SlamStateMsg
from cans.config.metrics import AREA_CLASS, GEOMETRY
from cans.imaging.areas import classify_areas
from cans.slam.association import associate_arrays, centroid_gate, globalise_values
from cans.slam.frontend import inflate_centroid_sigmas, pose_sigma_m

__all__ = ["MatchAgent"]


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
        extra = [n for n in kv.metrics if n not in GEOMETRY]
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
        T, P = map_pose_of(self.state)  # the map lives in the loop closer's corrected world
        gate = None
        sig = cam.sigmas
        if self.state is not None and n:
            sig = inflate_centroid_sigmas(sig, metrics, pose_sigma_m(P, cam.centroid_m))
            r_var = self.config.slam.r_position

            def gate(obs, maps, _T=T, _P=P, _r=r_var):
                return centroid_gate(_T, _P, obs, maps, _r)

        if store is None or len(store) == 0 or not n:
            pairs = np.zeros((0, 2), np.int64)
            unmatched = np.arange(n, dtype=np.int64)
        else:
            world = globalise_values(cam.values, metrics, T)
            if AREA_CLASS in metrics and "area" in cam.kinds:  # the class needs the world's up
                world = classify_areas(world, cam.kinds, metrics, self.config.imaging.areas)
            res = associate_arrays(
                world,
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
