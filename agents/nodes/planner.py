"""The planner agent (thesis Fig. IV.3, the path planning & database interface).

At ``planning.rate_hz`` (in the run's clock: frame time in lockstep, wall time in realtime) it
plans with ASTRO from the newest SLAM state (position and velocity) to the goal (at rest) — ``planning.goal`` from the config or
the newest ``planning/goal`` message — fetching obstacles from the store in a prism around the
path (:func:`cans.planning.query.plan_with_queries` over
:class:`cans.planning.query.StoreSource`), and publishes ``planning/trajectory``. Without a goal
it does nothing.
"""

from __future__ import annotations

import numpy as np

from cans.agents.runtime.agent import Agent, RunContext
from cans.agents.runtime.bus import Bus, Topic
from cans.agents.runtime.messages import SlamStateMsg, TrajectoryMsg

__all__ = ["PlannerAgent"]


class PlannerAgent(Agent):
    """Replans at its own rate (module docstring)."""

    name = "planner"
    inputs = (Topic.STATE, Topic.GOAL)
    outputs = (Topic.TRAJECTORY,)

    def __init__(self, bus: Bus, context: RunContext) -> None:
        super().__init__(bus, context)
        cfg = self.config.planning
        self.goal = None if cfg.goal is None else np.asarray(cfg.goal, dtype=float)
        self.state: SlamStateMsg | None = None
        self.period_s = 1.0 / cfg.rate_hz
        self.last_plan_s = -np.inf
        self.last_result = None

    def setup(self) -> None:
        self.states = self.mailbox(Topic.STATE)
        self.goals = self.mailbox(Topic.GOAL)

    def step(self, now_s: float) -> bool:
        st = self.states.take()
        if st is not None:
            self.state = st
        g = self.goals.take()
        if g is not None:
            self.goal = np.asarray(g.position_m, dtype=float)
        store = self.context.store
        if self.goal is None or self.state is None or store is None:
            return False
        if now_s - self.last_plan_s < self.period_s:
            return False
        from cans.planning.query import StoreSource, plan_with_queries

        self.last_plan_s = now_s
        start = np.concatenate([self.state.position_m, self.state.velocity_mps])
        res = plan_with_queries(start, self.goal, StoreSource(store), self.config)
        self.last_result = res
        tr = res.trajectory
        self.counters["plans"] += 1
        self.counters["successes"] += int(tr.success)
        self.counters["queries"] += res.queries
        self.bus.publish(
            Topic.TRAJECTORY,
            TrajectoryMsg(
                stamp_s=float(self.state.stamp_s),
                success=bool(tr.success),
                reason=str(tr.reason)[:4000],
                t_s=np.asarray(tr.t, dtype=float),
                position_m=np.asarray(tr.position, dtype=float),
                velocity_mps=np.asarray(tr.velocity, dtype=float),
                cost=float(tr.cost),
                clearance_m=float(tr.clearance_m),
                iterations=int(tr.iterations),
                solve_ms=float(res.solve_ms),
            ),
        )
        return True
