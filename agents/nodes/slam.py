"""The SLAM agent: predicts with odometry (or the gyro, or constant velocity), updates with the
matched map features, publishes ``slam/state`` and puts the observed features, globalised with
the corrected pose, into ``kvdb/buffer``.

Per frame (lockstep order, DESIGN.md): on a new ``sensor/rgbd`` frame it runs visual odometry
and predicts the UKF to the frame time, publishing the predicted state (which the match agent
uses); on that frame's ``match/matches`` it gates the pairs with the filter's innovations,
updates, publishes the corrected state, appends the pose to ``trajectory.tum`` and sends the
buffer entries: matched observations with their map id, unmatched ones as new features (-1);
observations the gate rejected are dropped. A frame whose matches never arrive still gets its
(predicted) line in the trajectory when the next frame comes, so every processed frame has a
pose; matches that arrive after the filter moved on (realtime) still go to the buffer,
globalised with the pose recorded for their frame. A restarted agent resumes from the last line of ``trajectory.tum``.
"""

from __future__ import annotations

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.convert import buffer_message, feature_arrays
from cans.agents.runtime.messages import FeaturesMsg, SlamStateMsg
from cans.agents.runtime.run_folder import TrajectoryWriter
from cans.config.metrics import CENTROID
from cans.slam.association import centroid_gate, globalise_values
from cans.slam.frontend import (
    inflate_centroid_sigmas,
    initial_pose,
    pose_sigma_m,
    select_update,
)
from cans.slam.odometry import VisualOdometry, frame_gap
from cans.slam.ukf import PoseUKF, SlamState

__all__ = ["SlamAgent"]


class SlamAgent(Agent):
    """Localises the camera against the map (module docstring)."""

    name = "slam"
    inputs = (Topic.RGBD, Topic.IMU, Topic.FEATURES, Topic.MATCHES)
    outputs = (Topic.STATE, Topic.BUFFER)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self.ukf: PoseUKF | None = None
        self.vo: VisualOdometry | None = None
        self._vo_frame: int | None = None  # frame_index of the last frame given to the odometry
        self._features: dict[int, FeaturesMsg] = {}
        self._pending: tuple[int, float] | None = None  # frame awaiting its update
        self._poses: dict[int, SlamState] = {}  # recorded state per recent frame
        self.states: list[tuple[int, SlamState]] = []
        self._traj = None
        self._resume: tuple[float, np.ndarray] | None = None
        self._last_gyro = None

    def setup(self) -> None:
        self.frames = self.mailbox(Topic.RGBD)
        self.matches = self.mailbox(Topic.MATCHES)
        self.imu = self.queue(Topic.IMU)
        self.feature_msgs = self.queue(Topic.FEATURES, maxlen=64)
        out = self.context.out_dir
        if out is not None:
            self._traj = TrajectoryWriter(out, resume=self.context.resume_trajectory)
            self._resume = self._traj.last_pose

    def warm_up(self) -> None:
        """Step a twin on a private bus through two synthetic frames
        (:func:`~cans.imaging.sources.synthetic.warmup.warm_up_frame`, the second shifted): the filter's
        set-up and one visual-odometry step, whose kernels are otherwise loaded on the second
        real frame. Nothing reaches the run's bus or ``trajectory.tum``."""
        from cans.agents.runtime.messages import RGBDFrameMsg
        from cans.imaging.sources.synthetic.warmup import warm_up_frame

        with self._shadow() as twin:
            for i in range(2):
                frame = warm_up_frame(3 * i, index=i, stamp_s=i / 30.0)
                twin.bus.publish(Topic.RGBD, RGBDFrameMsg.from_frame(frame))
                twin.step(frame.stamp_s)
            twin.finish()

    # -- prediction ---------------------------------------------------------------------
    def _gyro_mean(self, samples: list[np.ndarray]) -> np.ndarray | None:
        if not samples:
            return None
        s = np.vstack(samples)
        w = s[:, 1:4]
        w = w[np.all(np.isfinite(w), axis=1)]
        return w.mean(axis=0) if len(w) else None

    def _predict(self, msg) -> None:
        # the message's arrays as they are: its schema checked dtypes, shapes and that the
        # depth is finite and >= 0 (an RGBDFrame would scan and clean the depth image again)
        stamp_s = float(msg.stamp_s)
        imu = [m.samples for m in self.imu.drain()]
        gyro = self._gyro_mean(imu)
        if self.ukf is None:
            if self._resume is not None:
                T0 = self._resume[1]
                self.counters["resumed"] += 1
            else:
                T0 = initial_pose(
                    self.config.slam.initial_attitude, np.vstack(imu) if imu else None
                )
            self.ukf = PoseUKF(self.config.slam, T0, stamp_s)
            self.vo = VisualOdometry(
                msg.intrinsics.to_intrinsics(),
                motion_prior_m=self.config.slam.odometry_motion_prior_m,
            )
        motion = self.config.slam.motion
        T_inc = None
        if motion in ("auto", "odometry"):
            # frame periods since the last frame it tracked (> 1 when frames were skipped)
            gap = frame_gap(self._vo_frame, msg.frame_index)
            self._vo_frame = msg.frame_index
            res = self.vo.step_clean(msg.rgb, msg.depth_m, frames=gap)
            if res.ok and res.reference != "none":
                T_inc = res.T_prev_curr
            else:
                self.counters["odometry_failures"] += 1
        if T_inc is not None:
            self.ukf.predict(stamp_s, T_prev_curr=T_inc)
            self.counters["predict_odometry"] += 1
        elif gyro is not None and motion in ("auto", "imu"):
            self.ukf.predict(stamp_s, gyro_rps=gyro)
            self.counters["predict_gyro"] += 1
        else:
            self.ukf.predict(stamp_s)
            self.counters["predict_constant_velocity"] += 1
        self._publish_state()

    # -- update -------------------------------------------------------------------------
    def _update(self, m) -> None:
        fm = self._features.pop(m.frame_index, None)
        if fm is None or self.ukf is None:
            self.counters["matches_without_features"] += 1
            return
        store = self.context.store
        metrics = list(store.metrics) if store is not None else list(self.config.kvdb.metrics)
        cam = feature_arrays(fm, metrics)
        pairs = m.pairs
        accepted = np.zeros(len(pairs), bool)
        if len(pairs) and store is not None and self.config.slam.update_map_features:
            rows = store.get(pairs[:, 1])
            cols = [metrics.index(c) for c in CENTROID]
            maps = rows.values[:, cols]
            obs = cam.centroid_m[pairs[:, 0]]
            sig = cam.sigmas[pairs[:, 0]][:, cols]
            st = self.ukf.state
            d2 = centroid_gate(
                st.T_world_camera, st.covariance, obs, maps, self.config.slam.r_position
            )
            accepted = d2 <= self.ukf.gate_threshold()
            self.counters["gated_in_update"] += int((~accepted).sum())
            use = select_update(
                accepted,
                [cam.kinds[i] for i in pairs[:, 0]],
                sig.max(axis=1),
                self.config.slam.max_update_features,
            )
            if use.any():
                # all matched centroids in one joint update (PoseUKF.update_centroids)
                self.ukf.update_centroids(obs[use], maps[use], sig[use])
                self.counters["updates"] += 1
                self.counters["update_features"] += int(use.sum())
        elif len(pairs):
            accepted[:] = True
        self._publish_state()
        self._record(m.frame_index)
        self._send_buffer(fm, cam, metrics, pairs, accepted, m.unmatched, self.ukf.state)

    def _late_matches(self, m) -> None:
        """Matches of a frame the filter has already moved past (realtime: imaging and match
        lag the sensor). No filter update; the observations still refine and grow the map,
        globalised with the pose recorded for their frame."""
        st = self._poses.get(m.frame_index)
        fm = self._features.pop(m.frame_index, None)
        if st is None or fm is None:
            self.counters["stale_matches"] += 1
            return
        self.counters["late_matches"] += 1
        accepted = np.ones(len(m.pairs), bool)
        store = self.context.store
        metrics = list(store.metrics) if store is not None else list(self.config.kvdb.metrics)
        cam = feature_arrays(fm, metrics)
        self._send_buffer(fm, cam, metrics, m.pairs, accepted, m.unmatched, st)

    def _send_buffer(self, fm, cam, metrics, pairs, accepted, unmatched, st: SlamState) -> None:
        obs = np.concatenate([np.asarray(pairs[:, 0])[accepted], unmatched]).astype(np.int64)
        fids = np.concatenate(
            [np.asarray(pairs[:, 1])[accepted], np.full(len(unmatched), -1)]
        ).astype(np.int64)
        if len(obs) == 0:
            return
        values = globalise_values(cam.values[obs], metrics, st.T_world_camera)
        sig = inflate_centroid_sigmas(cam.sigmas[obs], metrics, pose_sigma_m(st.covariance))
        finite = np.all(np.isfinite(values), axis=1)
        keep = np.flatnonzero(finite & np.all(np.isfinite(sig) & (sig >= 0), axis=1))
        if not finite.all():
            self.counters["buffer_skipped_missing_metric"] += int((~finite).sum())
        if len(keep) < finite.sum():
            self.counters["buffer_skipped_bad_sigma"] += int(finite.sum() - len(keep))
        if len(keep):
            msg = buffer_message(fm.stamp_s, metrics, fids[keep], [cam.kinds[i] for i in obs[keep]],
                                 values[keep], sig[keep])  # fmt: skip
            self.bus.publish(Topic.BUFFER, msg)
            self.counters["buffer_entries"] += len(keep)

    # -- output -------------------------------------------------------------------------
    def _publish_state(self) -> None:
        st = self.ukf.state
        self.bus.publish(
            Topic.STATE,
            SlamStateMsg(
                stamp_s=st.stamp_s,
                position_m=st.position_m,
                velocity_mps=st.velocity_mps,
                quat_xyzw=st.quat_xyzw,
                angular_rate_rps=st.angular_rate_rps,
                covariance=st.covariance,
            ),
        )

    def _record(self, frame_index: int) -> None:
        st = self.ukf.state
        self.states.append((frame_index, st))
        self._poses[frame_index] = st
        if len(self._poses) > 64:
            for k in sorted(self._poses)[:-64]:
                del self._poses[k]
        if self._traj is not None:
            self._traj.write(st.stamp_s, st.T_world_camera)
        self._pending = None

    def step(self, now_s: float) -> bool:
        did = False
        for fm in self.feature_msgs.drain():
            self._features[fm.frame_index] = fm
        if len(self._features) > 32:
            for k in sorted(self._features)[:-32]:
                del self._features[k]
        msg = self.frames.take()
        if msg is not None:
            if self._pending is not None:
                self._record(self._pending[0])  # its matches never came: predicted pose
            self._predict(msg)
            self._pending = (msg.frame_index, msg.stamp_s)
            did = True
        m = self.matches.take()
        if m is not None:
            for fm in self.feature_msgs.drain():
                self._features[fm.frame_index] = fm
            if self._pending is not None and m.frame_index == self._pending[0]:
                self._update(m)
            else:
                self._late_matches(m)
            did = True
        return did

    def finish(self) -> None:
        if self._pending is not None and self.ukf is not None:
            self._record(self._pending[0])
        if self._traj is not None:
            self._traj.close()
            self._traj = None
