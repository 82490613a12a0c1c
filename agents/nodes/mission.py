"""The mission agent (issue 16 item 4): mission file, ``slam/state``, the store and the
free-space record in; ``planning/goal`` and ``mission/status`` out.

Every frame it adds the newest depth image, at the newest estimated pose, to its
:class:`~cans.planning.freespace.FreeSpace` record over the mission's room (until a freespace
agent shares one). At ``mission.rate_hz`` (run clock) it builds a
:class:`~cans.planning.mission.MapSnapshot` from the store's rows, hands it with the position
and the planner's answers since the last decision to :meth:`cans.planning.mission.Mission.step`,
publishes the goal when it changes (no goal: the current position, so that the planner holds
the robot where it is) and the status every decision. All the logic is in
:mod:`cans.planning.mission`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import GoalMsg, MissionStatusMsg, SlamStateMsg
from cans.config.errors import ConfigError

__all__ = ["MissionAgent"]


class MissionAgent(Agent):
    """Chooses goals at its own rate (module docstring)."""

    name = "mission"
    inputs = (Topic.STATE, Topic.TRAJECTORY, Topic.RGBD)
    outputs = (Topic.GOAL, Topic.MISSION_STATUS)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        from cans.config.mission import MissionFile
        from cans.planning.freespace import FreeSpace
        from cans.planning.mission import Mission

        mf = getattr(context, "mission", None)
        if not isinstance(mf, MissionFile):
            raise ConfigError("the mission agent needs a mission file (cans run --mission FILE)")
        self.mission = Mission(mf)
        m = mf.mission
        self.free = FreeSpace(m.bounds_lo_m, m.bounds_hi_m, m.free_voxel_m)
        self.stride = int(m.free_stride)
        self.period_s = 1.0 / m.rate_hz
        self.last_s = -np.inf
        self.state: SlamStateMsg | None = None
        self.published: np.ndarray | None = None
        self.holding = False
        self.last_status = None
        self.history: list[dict] = []  # one compact row per decision (for the run summary)
        self.feedback: list = []
        self.solve_ms: list[float] = []  # every plan's solve time (the replanning latency)

    def setup(self) -> None:
        self.states = self.mailbox(Topic.STATE)
        self.frames = self.mailbox(Topic.RGBD)
        self.trajectories = self.queue(Topic.TRAJECTORY, maxlen=1000)

    def step(self, now_s: float) -> bool:
        from cans.planning.mission import MapSnapshot, PlanFeedback

        st = self.states.take()
        if st is not None:
            self.state = st
        fr = self.frames.take()
        if self.state is None:
            return False
        if fr is not None:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(self.state.quat_xyzw).as_matrix()
            T[:3, 3] = self.state.position_m
            self.free.integrate(fr.depth_m, fr.intrinsics, T, stride=self.stride)
            self.counters["frames_integrated"] += 1
        for tr in self.trajectories.drain():
            self.solve_ms.append(float(tr.solve_ms))
            if len(tr.position_m):
                self.feedback.append(
                    PlanFeedback(tr.position_m[-1], bool(tr.success), tr.reason, tr.solve_ms)
                )
        if now_s - self.last_s < self.period_s:
            return False
        self.last_s = now_s
        store = self.context.store
        if store is not None:
            snap = MapSnapshot.from_rows(
                store.rows(), store.metrics, free=self.free,
                classes=self.config.imaging.areas.classes,
            )  # fmt: skip
        else:
            snap = MapSnapshot(free=self.free)
        dec = self.mission.step(now_s, self.state.position_m, snap, self.feedback)
        self.feedback = []
        self.counters["decisions"] += 1
        goal = dec.goal_m
        if goal is not None:
            if self.published is None or np.linalg.norm(goal - self.published) > 1e-9:
                self.bus.publish(Topic.GOAL, GoalMsg(position_m=goal))
                self.published = goal.copy()
                self.holding = False
                self.counters["goals"] += 1
        elif self.published is not None and not self.holding:
            # no goal now: hold where the robot is (the planner keeps its last goal otherwise)
            here = np.asarray(self.state.position_m, float)
            self.bus.publish(Topic.GOAL, GoalMsg(position_m=here))
            self.published = here.copy()
            self.holding = True
            self.counters["holds"] += 1
        s = dec.status
        self.last_status = s
        self.history.append(
            {"t": round(float(now_s), 3), "state": s.state, "task": s.task_index,
             "goal": None if s.goal_m is None else np.round(s.goal_m, 3).tolist(),
             "ms": round(s.decide_ms, 3)}
        )  # fmt: skip
        self.bus.publish(
            Topic.MISSION_STATUS,
            MissionStatusMsg(
                stamp_s=float(now_s),
                state=s.state,
                task_index=int(s.task_index),
                goal_m=None if s.goal_m is None else np.asarray(s.goal_m, float),
                reason=s.reason[:4000],
                tasks_json=json.dumps([t.to_dict() for t in s.tasks])[:65000],
            ),
        )
        return True

    def finish(self) -> None:
        """Realtime: write :meth:`run_summary` to ``mission.json`` (the supervisor puts it in
        ``summary.json``; lockstep does that itself)."""
        if self.context.runtime == "realtime" and self.context.out_dir is not None:
            from cans.agents.runtime.run_folder import write_json_atomic

            write_json_atomic(Path(self.context.out_dir) / "mission.json", self.run_summary())

    def run_summary(self) -> dict:
        """The final status and the decision times (for ``summary.json``)."""
        ms = [h["ms"] for h in self.history]
        out = {
            "decisions": len(self.history),
            "decide_ms_median": round(float(np.median(ms)), 3) if ms else None,
            "decide_ms_max": round(float(np.max(ms)), 3) if ms else None,
            "plans": len(self.solve_ms),
            "plan_ms_median": round(float(np.median(self.solve_ms)), 3) if self.solve_ms else None,
            "plan_ms_max": round(float(np.max(self.solve_ms)), 3) if self.solve_ms else None,
        }
        if self.last_status is not None:
            out["status"] = self.last_status.to_dict()
        return out
