"""The loop agent (``slam.loop_closure``): keyframes, place recognition, pose graph.

Inputs: every frame's final ``slam/state`` and its ``imaging/features`` (paired by stamp), and
the ``sensor/rgbd`` frames, whose grey image and depth are kept for keyframes (the image check
of a closure, :meth:`~cans.slam.odometry.VisualOdometry.match_frames`). The work is
:class:`~cans.slam.loop.LoopCloser`'s.

Outputs:

- ``slam/correction`` (:class:`~cans.agents.runtime.messages.SlamCorrectionMsg`) after each
  keyframe once a loop has closed: the correction ``C`` of the newest keyframe, which the slam
  agent passes on in every ``slam/state`` (``correction_*`` fields; corrected pose =
  ``C · T_online``);
- ``loops.jsonl``: one record per accepted closure (the two keyframes, their stamps, inliers,
  residual and the size of the correction);
- at the end of the run ``trajectory.tum`` becomes ``trajectory_online.tum`` (the poses as
  published) and ``trajectory.tum`` holds the corrected poses (each frame moved by its
  keyframe's correction); ``summary.json`` counts keyframes, queries, closures and refusals
  (``agents.loop.counters``).

Lockstep runs it last in the fixed order; realtime runs it as a process of its own
(``launch.agents.loop``, enabled when ``slam.loop_closure`` is on), off the frame path: it
stops after the slam agent, so it has every state when it rewrites ``trajectory.tum``.

Once a loop has closed, the map is built in the corrected world: match associates and slam
globalises new observations with ``C · T`` (:func:`cans.agents.runtime.convert.map_pose_of`).
Not yet: moving the features mapped before a closure with the keyframes that saw them, and
merging the duplicates drift made.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cans.agents.nodes.match import feature_arrays
from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import SlamCorrectionMsg
from cans.agents.runtime.run_folder import TrajectoryWriter, append_jsonl
from cans.slam.evaluation import read_tum_trajectory
from cans.slam.loop import LoopCloser
from cans.slam.odometry import VisualOdometry
from cans.slam.place import place_arrays
from cans.slam.posegraph import edge_covariance_from_information

__all__ = ["LoopAgent"]

_log = logging.getLogger(__name__)

#: Keyframe images kept at most (grey uint8 + depth as uint16 mm: about 0.9 MB each at 640 × 480).
MAX_KEYFRAME_IMAGES = 400


class LoopAgent(Agent):
    """Closes loops over the run's keyframes (module docstring)."""

    name = "loop"
    inputs = (Topic.STATE, Topic.FEATURES, Topic.RGBD)
    outputs = (Topic.CORRECTION,)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        self.closer = LoopCloser(verify=self._verify)
        self._states: dict[float, np.ndarray] = {}
        self._images: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._frames: dict[float, tuple[int, np.ndarray, np.ndarray]] = {}
        self._key_of_stamp: dict[float, int] = {}
        self._stamp_of_key: dict[int, float] = {}
        self._newest_s = -np.inf  # the newest stamp seen (source time): what "old" is relative to
        self._vo: VisualOdometry | None = None

    def setup(self) -> None:
        self.state_q = self.queue(Topic.STATE, maxlen=64)
        self.feature_q = self.queue(Topic.FEATURES, maxlen=64)
        self.frame_q = self.queue(Topic.RGBD, maxlen=16)

    def _verify(self, a: int, b: int, guess: np.ndarray):
        ia, ib = self._images.get(a), self._images.get(b)
        if ia is None or ib is None or self._vo is None:
            return None
        rgb = [np.repeat(g[:, :, None], 3, axis=2) for g in (ia[0], ib[0])]
        depth = [d.astype(np.float32) / 1000.0 for d in (ia[1], ib[1])]
        r = self._vo.match_frames(rgb[0], depth[0], rgb[1], depth[1])
        if r is None:
            return None
        return r[0], 30.0 * edge_covariance_from_information(r[2])

    def step(self, now_s: float) -> bool:
        did = False
        for fr in self.frame_q.drain():
            if self._vo is None:
                self._vo = VisualOdometry(fr.intrinsics.to_intrinsics())
            grey = cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2GRAY)
            depth = np.clip(np.rint(fr.depth_m * 1000.0), 0, 65535).astype(np.uint16)
            self._frames[round(float(fr.stamp_s), 6)] = (int(fr.frame_index), grey, depth)
        for st in self.state_q.drain():
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(st.quat_xyzw).as_matrix()
            T[:3, 3] = st.position_m
            self._states[round(float(st.stamp_s), 6)] = (
                T  # the last state of a stamp wins (the update)
            )
        store = self.context.store
        metrics = list(store.metrics) if store is not None else list(self.config.kvdb.metrics)
        for fm in self.feature_q.drain():
            stamp = round(float(fm.stamp_s), 6)  # the precision of trajectory.tum
            T = self._states.get(stamp)
            frame = self._frames.pop(stamp, None)
            if T is None or frame is None:
                self.counters["frames_without_state"] += 1
                continue
            key, grey, depth = frame
            cam = feature_arrays(fm, metrics)
            c, a, k = place_arrays(cam.kinds, cam.values, metrics)
            n_kf = len(self.closer.keyframes)
            if self.closer.keyframes and key <= self.closer.keyframes[-1].key:
                continue
            self._images[key] = (grey, depth)  # before add_frame: the check may need it
            closure = self.closer.add_frame(key, T, c, a, k)
            self._key_of_stamp[stamp] = key
            new_keyframe = len(self.closer.keyframes) > n_kf
            if not new_keyframe:
                del self._images[key]  # not a keyframe
            else:
                self._stamp_of_key[key] = stamp
                if len(self._images) > MAX_KEYFRAME_IMAGES:
                    del self._images[min(self._images)]
            if closure is not None:
                self.counters["closures"] += 1
                self._record_closure(closure)
            if new_keyframe and self.closer.closures:
                self._publish_correction(stamp, key)
            did = True
        self._newest_s = max([self._newest_s, *self._states, *self._frames])
        for old in [s for s in self._states if s < self._newest_s - 5.0]:
            del self._states[old]
        for old in [s for s in self._frames if s < self._newest_s - 5.0]:
            del self._frames[old]
        self.counters["keyframes"] = len(self.closer.keyframes)
        self.counters["queries"] = self.closer.queries
        self.counters["refused_by_image_check"] = self.closer.unverified
        self.counters["refused_by_correction_gate"] = self.closer.rejected
        return did

    def _record_closure(self, closure) -> None:
        out = self.context.out_dir
        if out is None:
            return
        append_jsonl(out, "loops.jsonl", [{
            "key": closure.key,
            "anchor": closure.anchor,
            "stamp_s": self._stamp_of_key.get(closure.key),
            "anchor_stamp_s": self._stamp_of_key.get(closure.anchor),
            "inliers": closure.inliers,
            "rms_m": round(closure.rms_m, 6),
            "correction_m": round(closure.correction_m, 6),
            "correction_deg": round(closure.correction_deg, 6),
        }])  # fmt: skip

    def _publish_correction(self, stamp_s: float, key: int) -> None:
        C = self.closer.correction()
        self.bus.publish(
            Topic.CORRECTION,
            SlamCorrectionMsg(
                stamp_s=stamp_s,
                keyframe=key,
                position_m=C[:3, 3],
                quat_xyzw=Rotation.from_matrix(C[:3, :3]).as_quat(),
                closures=len(self.closer.closures),
            ),
        )
        self.counters["corrections"] += 1

    def finish(self) -> None:
        out = self.context.out_dir
        if out is None:
            return
        path = Path(out) / "trajectory.tum"
        if not path.is_file():
            return
        try:
            traj = read_tum_trajectory(path)
        except (OSError, ValueError) as exc:  # DataError, InputError: the run still finishes
            _log.warning("loop: trajectory.tum unreadable (%s): not corrected", exc)
            return
        online = Path(out) / "trajectory_online.tum"
        os.replace(path, online)
        writer = TrajectoryWriter(out, resume=False)  # a new trajectory.tum, the corrected one
        try:
            for i, t in enumerate(traj.stamps_s):
                T = np.eye(4)
                T[:3, :3] = Rotation.from_quat(traj.quat_xyzw[i]).as_matrix()
                T[:3, 3] = traj.positions_m[i]
                key = self._key_of_stamp.get(round(float(t), 6))
                if key is not None:
                    T = self.closer.corrected_pose(key, T)
                writer.write(float(t), T)
        finally:
            writer.close()
        _log.info("loop: %d closures over %d keyframes", len(self.closer.closures),
                  len(self.closer.keyframes))  # fmt: skip
