"""The SLAM agent: predicts with odometry (or the gyro, or constant velocity), updates with the
matched map features, publishes ``slam/state`` and puts the observed features, globalised with
the corrected pose, into ``kvdb/buffer``.

With ``slam.imu_fusion`` and a source whose IMU has a gyro, the filter is
:class:`~cans.slam.imu.InertialUKF` instead: the IMU samples since the last frame predict, the
odometry increment updates through its chi-square gate, and the pose is cloned for the next
increment (map-centroid updates are then not applied). Every frame gets a row in
``slam_status.csv`` (:data:`STATUS_COLUMNS`): the motion input (``odometry``, ``gyro``,
``constant_velocity``, ``imu``, ``imu_gap``), the odometry's outcome (``keyframe`` = KLT,
``descriptor`` = the ORB fallback, ``gated``, ``failed``), its inliers, the increment's
normalised innovation squared, and whether the covariance was ``repaired`` or ``reset``;
``summary.json``'s ``slam`` entry counts them (:meth:`SlamAgent.run_summary`).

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

import logging

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.convert import buffer_message, correction_matrix, feature_arrays
from cans.agents.runtime.messages import FeaturesMsg, SlamStateMsg
from cans.agents.runtime.run_folder import CsvAppender, TrajectoryWriter
from cans.config.errors import InputError
from cans.config.metrics import AREA_CLASS, CENTROID
from cans.imaging.areas import classify_areas
from cans.slam.association import centroid_gate, globalise_values
from cans.slam.frontend import (
    inflate_centroid_sigmas,
    initial_pose,
    pose_sigma_m,
    select_update,
)
from cans.slam.imu import InertialUKF, level_from_accelerometer
from cans.slam.odometry import VisualOdometry, frame_gap
from cans.slam.place import PlaceIndex, place_arrays, recognise_place
from cans.slam.ukf import PoseUKF, SlamState

_log = logging.getLogger(__name__)

#: Columns of ``slam_status.csv``, one row per processed frame (see :meth:`SlamAgent._status`).
STATUS_COLUMNS = ("frame", "stamp_s", "motion", "odometry", "inliers", "nis", "covariance")

__all__ = ["STATUS_COLUMNS", "SlamAgent"]


class SlamAgent(Agent):
    """Localises the camera against the map (module docstring)."""

    name = "slam"
    inputs = (Topic.RGBD, Topic.IMU, Topic.FEATURES, Topic.MATCHES, Topic.CORRECTION)
    outputs = (Topic.STATE, Topic.BUFFER)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self.ukf: PoseUKF | InertialUKF | None = None
        self.vo: VisualOdometry | None = None
        self._vo_frame: int | None = None  # frame_index of the last frame given to the odometry
        self._features: dict[int, FeaturesMsg] = {}
        self._pending: tuple[int, float] | None = None  # frame awaiting its update
        self._poses: dict[int, SlamState] = {}  # recorded state per recent frame
        self.states: list[tuple[int, SlamState]] = []
        self._traj = None
        self._resume: tuple[float, np.ndarray] | None = None
        self._last_gyro = None
        self._status_file = None
        self._frame_status: dict | None = None  # of the frame being processed
        # relocalisation on a stored map: {"index", "tried", "held"} while searching
        self._reloc: dict | None = None

    def setup(self) -> None:
        self.frames = self.mailbox(Topic.RGBD)
        self.matches = self.mailbox(Topic.MATCHES)
        self.imu = self.queue(Topic.IMU)
        self.feature_msgs = self.queue(Topic.FEATURES, maxlen=64)
        # the loop closer's latest correction, passed on in every state (identity until then)
        self.corrections = self.mailbox(Topic.CORRECTION)
        self._correction = (np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
        self._C: np.ndarray | None = None  # the same as a matrix; None: identity
        out = self.context.out_dir
        if out is not None:
            self._traj = TrajectoryWriter(out, resume=self.context.resume_trajectory)
            self._resume = self._traj.last_pose
            self._status_file = CsvAppender(out, "slam_status.csv", STATUS_COLUMNS)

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

    def _make_filter(self, imu: list[np.ndarray], stamp_s: float) -> None:
        cfg = self.config.slam
        rows = np.vstack(imu) if imu else np.zeros((0, 7))
        has_gyro = bool(len(rows)) and bool(np.isfinite(rows[:, 1:4]).all(axis=1).any())
        has_acc = bool(len(rows)) and bool(np.isfinite(rows[:, 4:7]).all(axis=1).any())
        inertial = cfg.imu_fusion and has_gyro and cfg.motion in ("auto", "imu")
        if self._resume is not None:
            T0 = self._resume[1]
            self.counters["resumed"] += 1
        elif inertial and has_acc and cfg.imu_use_accelerometer:
            T0 = level_from_accelerometer(rows)  # the accelerometer needs a levelled world
        else:
            T0 = initial_pose(cfg.initial_attitude, rows if len(rows) else None)
        if inertial:
            use_acc = has_acc and cfg.imu_use_accelerometer
            self.ukf = InertialUKF(cfg, T0, stamp_s, use_accelerometer=use_acc)
            self.counters["filter_inertial"] = 1
        else:
            self.ukf = PoseUKF(cfg, T0, stamp_s)

    def _predict(self, msg) -> None:
        # the message's arrays as they are: its schema checked dtypes, shapes and that the
        # depth is finite and >= 0 (an RGBDFrame would scan and clean the depth image again)
        stamp_s = float(msg.stamp_s)
        imu = [m.samples for m in self.imu.drain()]
        first = self.ukf is None
        if first:
            self._make_filter(imu, stamp_s)
            self._start_relocalisation()
            self.vo = VisualOdometry(
                msg.intrinsics.to_intrinsics(),
                motion_prior_m=self.config.slam.odometry_motion_prior_m,
            )
        ukf = self.ukf
        repairs0 = ukf.guard.repairs + ukf.guard.resets
        st = {"motion": "none", "odometry": "none", "inliers": 0, "nis": float("nan")}
        inertial = isinstance(ukf, InertialUKF)
        if inertial and not first:
            ukf.predict_imu(stamp_s, np.vstack(imu) if imu else None)
            st["motion"] = ukf.last_motion
            self.counters["predict_" + ukf.last_motion] += 1
        motion = self.config.slam.motion
        res = None
        if motion in ("auto", "odometry"):  # (inertial with motion = "imu": IMU alone)
            # frame periods since the last frame it tracked (> 1 when frames were skipped)
            gap = frame_gap(self._vo_frame, msg.frame_index)
            self._vo_frame = msg.frame_index
            res = self.vo.step_clean(msg.rgb, msg.depth_m, frames=gap)
            st["inliers"] = int(res.inliers)
            if res.ok and res.reference != "none":
                st["odometry"] = res.reference  # "keyframe" (KLT) or "descriptor" (fallback)
                if res.reference == "descriptor":
                    self.counters["odometry_descriptor"] += 1
            else:
                st["odometry"] = "failed"
                self.counters["odometry_failures"] += 1
        good = res is not None and st["odometry"] not in ("failed", "none")
        if inertial:
            if good and not first:
                if ukf.update_odometry(res.T_prev_curr, res.information):
                    self.counters["odometry_updates"] += 1
                else:
                    st["odometry"] = "gated"
                    self.counters["odometry_gated"] += 1
                st["nis"] = ukf.last_nis
            ukf.clone()
        else:
            gyro = self._gyro_mean(imu)
            if good:
                ukf.predict(stamp_s, T_prev_curr=res.T_prev_curr)
            elif gyro is not None and motion in ("auto", "imu"):
                ukf.predict(stamp_s, gyro_rps=gyro)
            else:
                ukf.predict(stamp_s)
            st["motion"] = ukf.last_motion
            self.counters["predict_" + ukf.last_motion] += 1
        if ukf.guard.repairs + ukf.guard.resets > repairs0:
            st["covariance"] = "repaired" if ukf.guard.resets == 0 else "reset"
        self.counters["covariance_repairs"] = ukf.guard.repairs
        self.counters["covariance_resets"] = ukf.guard.resets
        st.setdefault("covariance", "ok")
        self._frame_status = {"frame": int(msg.frame_index), "stamp_s": stamp_s, **st}
        self._publish_state()

    # -- relocalisation on a stored map -------------------------------------------------
    def _start_relocalisation(self) -> None:
        store = self.context.store
        if (
            not self.config.slam.relocalise_on_resume
            or self._resume is not None  # a restarted agent knows its pose
            or store is None
            or len(store) == 0
        ):
            return
        rows = store.rows()
        try:
            c, a, k = place_arrays(rows.kinds, rows.values, store.metrics)
        except InputError as exc:
            _log.warning("relocalisation impossible: %s", exc)
            self.counters["relocalisation_impossible"] += 1
            return
        if len(c) < 3:
            _log.warning(
                "the stored map has %d ellipsoids, too few to relocalise: this run starts a "
                "new frame at its initial pose",
                len(c),
            )
            self.counters["relocalisation_impossible"] += 1
            return
        self._reloc = {"index": PlaceIndex(c, a, k), "tried": 0, "held": []}

    def _relocalise(self, cam, metrics) -> None:
        """Try to place this frame in the stored map; on success move the filter's world."""
        r = self._reloc
        qc, qa, qk = place_arrays(cam.kinds, cam.values, metrics)
        if len(qc) < 3:
            return  # nothing to place by: does not count as a try
        r["tried"] += 1
        match = recognise_place(r["index"], qc, qa, qk)
        if match is not None:
            C = match.T_map_query @ np.linalg.inv(self.ukf.state.T_world_camera)
            self.ukf.move_world(C)
            self._flush_held(C)
            self.counters["relocalised"] = 1
            self.counters["relocalised_after_tries"] = r["tried"]
            _log.info(
                "relocalised in the stored map after %d frame(s): %d ellipsoids matched, "
                "RMS %.3f m",
                r["tried"],
                match.inliers,
                match.rms_m,
            )
            self._reloc = None
        elif r["tried"] >= self.config.slam.relocalise_within_frames:
            _log.warning(
                "no relocalisation in the stored map within %d frames: this run goes on in a "
                "new frame from its initial pose",
                r["tried"],
            )
            self.counters["relocalisation_failed"] = 1
            self._flush_held(None)
            self._reloc = None

    def _flush_held(self, C: np.ndarray | None) -> None:
        for stamp_s, T in self._reloc["held"]:
            self._write_pose(stamp_s, T if C is None else C @ T)
        self._reloc["held"] = []

    def _write_pose(self, stamp_s: float, T: np.ndarray) -> None:
        if self._traj is not None:
            self._traj.write(stamp_s, T)

    # -- update -------------------------------------------------------------------------
    def _update(self, m) -> None:
        fm = self._features.pop(m.frame_index, None)
        if fm is None or self.ukf is None:
            self.counters["matches_without_features"] += 1
            return
        store = self.context.store
        metrics = list(store.metrics) if store is not None else list(self.config.kvdb.metrics)
        cam = feature_arrays(fm, metrics)
        if self._reloc is not None:
            # until the frame is placed in the stored map, nothing is written to the map
            self._relocalise(cam, metrics)
            self.counters["frames_before_relocalisation"] += 1
            self._publish_state()
            self._record(m.frame_index)
            return
        pairs = m.pairs
        accepted = np.zeros(len(pairs), bool)
        map_updates = self.config.slam.update_map_features and isinstance(self.ukf, PoseUKF)
        if len(pairs) and store is not None and map_updates:
            rows = store.get(pairs[:, 1])
            cols = [metrics.index(c) for c in CENTROID]
            maps = rows.values[:, cols]
            if self._C is not None:  # the map is in the corrected world, the filter is not
                Ci = np.linalg.inv(self._C)
                maps = maps @ Ci[:3, :3].T + Ci[:3, 3]
            obs = cam.centroid_m[pairs[:, 0]]
            sig = cam.sigmas[pairs[:, 0]][:, cols]
            st = self.ukf.state
            d2 = centroid_gate(
                st.T_world_camera, st.covariance, obs, maps, self.config.slam.r_position
            )
            accepted = d2 <= self.ukf.gate_threshold()
            # an area's centroid is its visible part's: not gated (cans.slam.association)
            accepted |= np.array([cam.kinds[i] == "area" for i in pairs[:, 0]], dtype=bool)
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
        T = st.T_world_camera if self._C is None else self._C @ st.T_world_camera
        values = globalise_values(cam.values[obs], metrics, T)  # into the map's world
        kinds = [cam.kinds[i] for i in obs]
        unclassified = np.zeros(len(obs), bool)
        if AREA_CLASS in metrics and "area" in kinds:
            # the class needs the world's up; an area no rule holds for is not stored
            values = classify_areas(values, kinds, metrics, self.config.imaging.areas)
            unclassified = np.isnan(values[:, metrics.index(AREA_CLASS)])
            self.counters["areas_unclassified"] += int(unclassified.sum())
        sig = inflate_centroid_sigmas(cam.sigmas[obs], metrics, pose_sigma_m(st.covariance))
        finite = np.all(np.isfinite(values), axis=1)
        keep = np.flatnonzero(finite & np.all(np.isfinite(sig) & (sig >= 0), axis=1))
        if not (finite | unclassified).all():
            self.counters["buffer_skipped_missing_metric"] += int((~finite & ~unclassified).sum())
        if len(keep) < finite.sum():
            self.counters["buffer_skipped_bad_sigma"] += int(finite.sum() - len(keep))
        if len(keep):
            msg = buffer_message(fm.stamp_s, metrics, fids[keep], [kinds[i] for i in keep],
                                 values[keep], sig[keep])  # fmt: skip
            self.bus.publish(Topic.BUFFER, msg)
            self.counters["buffer_entries"] += len(keep)

    # -- output -------------------------------------------------------------------------
    def _publish_state(self) -> None:
        st = self.ukf.state
        corr = self.corrections.take()
        if corr is not None:
            self._correction = (corr.position_m, corr.quat_xyzw)
            self._C = correction_matrix(corr.position_m, corr.quat_xyzw)
            self.counters["corrections"] += 1
        self.bus.publish(
            Topic.STATE,
            SlamStateMsg(
                stamp_s=st.stamp_s,
                position_m=st.position_m,
                velocity_mps=st.velocity_mps,
                quat_xyzw=st.quat_xyzw,
                angular_rate_rps=st.angular_rate_rps,
                covariance=st.covariance,
                correction_position_m=self._correction[0],
                correction_quat_xyzw=self._correction[1],
            ),
        )

    def _record(self, frame_index: int) -> None:
        st = self.ukf.state
        self.states.append((frame_index, st))
        self._poses[frame_index] = st
        if len(self._poses) > 64:
            for k in sorted(self._poses)[:-64]:
                del self._poses[k]
        if self._reloc is not None:
            self._reloc["held"].append((st.stamp_s, st.T_world_camera))
        else:
            self._write_pose(st.stamp_s, st.T_world_camera)
        fs = self._frame_status
        if self._status_file is not None and fs is not None and fs["frame"] == frame_index:
            self._status_file.write_row(
                f"{fs['frame']},{fs['stamp_s']:.6f},{fs['motion']},{fs['odometry']},"
                f"{fs['inliers']},{fs['nis']:.4g},{fs['covariance']}"
            )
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
        if self._reloc is not None:  # the run ended while still searching
            _log.warning(
                "no relocalisation in the stored map before the run ended (%d frames tried)",
                self._reloc["tried"],
            )
            self.counters["relocalisation_failed"] = 1
            self._flush_held(None)
            self._reloc = None
        if self._traj is not None:
            self._traj.close()
            self._traj = None
        if self._status_file is not None:
            self._status_file.close()
            self._status_file = None

    def run_summary(self) -> dict:
        """The run's SLAM figures for ``summary.json`` (filter kind, odometry outcomes, gate
        rejections, covariance repairs and resets, IMU rows set aside)."""
        c = self.counters
        out = {
            "filter": "inertial" if isinstance(self.ukf, InertialUKF) else "odometry",
            "odometry_failures": int(c["odometry_failures"]),
            "odometry_descriptor": int(c["odometry_descriptor"]),
            "odometry_gated": int(c["odometry_gated"]),
            "covariance_repairs": int(c["covariance_repairs"]),
            "covariance_resets": int(c["covariance_resets"]),
            "relocalised": int(c["relocalised"]),
            "relocalised_after_tries": int(c["relocalised_after_tries"]),
            "relocalisation_failed": int(c["relocalisation_failed"]),
        }
        if isinstance(self.ukf, InertialUKF):
            out["imu_rows_set_aside"] = self.ukf.imu_counts.as_dict()
            out["gyro_bias_rps"] = [round(float(v), 6) for v in self.ukf.gyro_bias_rps]
            out["accel_bias_mps2"] = [round(float(v), 5) for v in self.ukf.accel_bias_mps2]
        return out
