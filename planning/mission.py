"""Mission logic (issue 16 item 4): from a mission file's tasks, the map and the free-space
record to the next navigation goal, and a status that says why.

A :class:`Mission` is stepped at the mission agent's rate with the robot's position, a
:class:`MapSnapshot` (the store's features as obstacles, areas of interest, the
:class:`~cans.planning.freespace.FreeSpace` record) and the planner's answers since the last
step (:class:`PlanFeedback`). It returns a :class:`Decision`: the goal to publish (or None) and a
:class:`MissionStatus`. Pure: no bus, no files; every input is a small record or an array.

Tasks (see :mod:`cans.config.mission`):

- ``visit``: a point or the nearest area of a class. The goal is the point at ``standoff_m``
  (on the side of the robot; when that spot is blocked, the next of 12 directions around the
  target). Done within ``mission.reach_tolerance_m`` of the goal.
- ``explore``: goals are *frontiers* of the free-space record in the cruise layer (free voxels
  at the goal height with an unknown face-neighbour, inside the box), scored by the unknown
  voxels of the box in a 0.5 m column around them over one plus their distance. Without a
  frontier goal (the first frames, a narrow view) it *probes*: a move of
  ``min_goal_distance_m + 0.3`` m toward the most unknown of 8 directions. Done when the
  share of known voxels in the box reaches ``coverage``; ends failed (and says the coverage)
  at its time limit or after 10 s with neither a frontier nor a probe goal.
- ``inspect``: every map feature of ``kind`` (or area of ``area_class``) seen at least
  ``min_observations`` times, nearest first, each visited at ``standoff_m``.
- ``return``: home.

Every goal is checked before it is published: inside the room shrunk by the robot radius,
farther than the radius from every mapped obstacle, and not in space seen occupied. A goal the
planner fails on ``mission.max_plan_failures`` times in a row is *unreachable*: it is dropped
(and nothing within 0.3 m of it is tried again for that task) and the next candidate is taken;
a task with no candidate left fails, saying why, and the mission goes on with the next task.

Reassessment: when the map changes (its :attr:`MapSnapshot.version`), the current goal is
re-checked (a new obstacle on it: a new goal); when an area of a class a waiting task asks for
appears, that task becomes ready (with ``order = "priority"`` it pre-empts a lower one); a
goal the planner had reached and now fails on (a blocked path) counts as a reassessment too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.metrics import AREA_CLASS, AREA_CLASSES
from cans.config.mission import (
    ExploreTask,
    InspectTask,
    MissionFile,
    ReturnTask,
    VisitTask,
)
from cans.config.validation import check_array
from cans.planning.freespace import FREE, OCCUPIED, UNKNOWN, FreeSpace
from cans.planning.obstacles import Obstacle, clearance, pack_obstacles

__all__ = [
    "Area",
    "Decision",
    "MapSnapshot",
    "Mission",
    "MissionStatus",
    "PlanFeedback",
    "TaskStatus",
    "check_mission",
]

_AROUND = 12  # candidate directions around a target
_BLACKLIST_M = 0.3  # no goal this close to an unreachable one (same task)
_GAIN_WINDOW = 5  # voxels: the 0.5 m column of the frontier score
_STUCK_S = 10.0  # s: explore fails after this long with neither a frontier nor a probe goal


@dataclass(frozen=True)
class Area:
    """An area of interest of the map (a store feature of kind ``area``).

    Attributes
    ----------
    id : int
    area_class : str
    center_m : numpy.ndarray
        (3,) centroid, run world, metres.
    n_obs : int
    """

    id: int
    area_class: str
    center_m: np.ndarray
    n_obs: int = 1


@dataclass(frozen=True)
class MapSnapshot:
    """What the mission sees of the map at one step.

    Attributes
    ----------
    obstacles : sequence of Obstacle
        Every mapped ellipsoid and prism, run world.
    n_obs : numpy.ndarray
        (len(obstacles),) observation counts.
    areas : sequence of Area
    free : FreeSpace or None
        The free-space record (None: not available; ``explore`` then cannot run).
    version : int
        Changes whenever the map changes (e.g. the store's row count and largest id).
    """

    obstacles: Sequence[Obstacle] = ()
    n_obs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    areas: Sequence[Area] = ()
    free: FreeSpace | None = None
    version: int = 0

    @classmethod
    def from_rows(
        cls,
        rows: Any,
        metrics: Sequence[str],
        *,
        free: FreeSpace | None = None,
        classes: Sequence[str] = AREA_CLASSES,
    ) -> MapSnapshot:
        """A snapshot from store rows (:class:`cans.kvdb.store.Rows`: ``ids``, ``kinds``,
        ``values``, ``n_obs``) with metrics ``x y z a b c qx qy qz qw`` (and ``area_class``,
        the index of an area's class in ``classes``, ``imaging.areas.classes``, when the store
        has areas). An area without a valid code is left out."""
        names = list(metrics)
        class_names = list(classes)
        jc = names.index(AREA_CLASS) if AREA_CLASS in names else -1
        need = ["x", "y", "z", "a", "b", "c", "qx", "qy", "qz", "qw"]
        missing = [n for n in need if n not in names]
        if missing:
            raise InputError(f"metrics: expected {need}, missing {missing}")
        col = [names.index(n) for n in need]
        obs, n_obs, areas = [], [], []
        ids = np.asarray(rows.ids, dtype=np.int64)
        vals = np.asarray(rows.values, dtype=np.float64).reshape(len(ids), len(names))
        counts = np.asarray(rows.n_obs, dtype=np.int64)
        for j, fid in enumerate(ids.tolist()):
            kind = str(rows.kinds[j])
            v = vals[j, col]
            if not np.isfinite(v[:6]).all():
                continue
            if kind == "area":
                code = vals[j, jc] if jc >= 0 else math.nan
                if math.isfinite(code) and 0 <= int(code) < len(class_names):
                    areas.append(Area(fid, class_names[int(code)], v[:3].copy(), int(counts[j])))
                continue
            if kind not in ("ellipsoid", "prism"):
                continue
            obs.append(Obstacle.from_metrics(kind, v[:3], np.abs(v[3:6]), v[6:10], id=fid))
            n_obs.append(int(counts[j]))
        version = hash((len(ids), int(ids.max()) if len(ids) else -1, int(counts.sum())))
        return cls(tuple(obs), np.array(n_obs, np.int64), tuple(areas), free, version)


@dataclass(frozen=True)
class PlanFeedback:
    """One planner answer: the goal it planned to, and how it went."""

    goal_m: np.ndarray
    success: bool
    reason: str = ""
    solve_ms: float = 0.0


@dataclass
class TaskStatus:
    """Where one task stands."""

    index: int
    type: str
    state: str = "pending"  # pending | active | waiting | done | failed
    reason: str = ""
    goals: int = 0
    reached: int = 0
    unreachable: int = 0
    started_s: float | None = None
    ended_s: float | None = None
    coverage: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {k: v for k, v in self.__dict__.items()}


@dataclass
class MissionStatus:
    """The whole mission: ``state`` is ``running``, ``done`` (every task done),
    ``finished`` (every task ended, some failed) or ``failed`` (could not start)."""

    stamp_s: float
    state: str
    task_index: int
    goal_m: np.ndarray | None
    reason: str
    tasks: list[TaskStatus]
    reassessments: int = 0
    map_changes: int = 0
    decide_ms: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {
            "stamp_s": self.stamp_s,
            "state": self.state,
            "task_index": self.task_index,
            "goal_m": None if self.goal_m is None else [float(v) for v in self.goal_m],
            "reason": self.reason,
            "reassessments": self.reassessments,
            "map_changes": self.map_changes,
            "decide_ms": round(self.decide_ms, 3),
            "tasks": [t.to_dict() for t in self.tasks],
        }


@dataclass(frozen=True)
class Decision:
    """What the mission wants now: ``goal_m`` (3,) run world or None (stay), and its status."""

    goal_m: np.ndarray | None
    status: MissionStatus


@dataclass
class _Work:
    """Per-task working state (candidates, blacklist, inspected targets)."""

    candidates: list[np.ndarray] = field(default_factory=list)
    blacklist: list[np.ndarray] = field(default_factory=list)
    done_targets: set = field(default_factory=set)
    target_id: int | None = None
    target_m: np.ndarray | None = None
    initial_gain: float = 0.0
    stuck_since: float | None = None


class Mission:
    """The mission state machine (module docstring).

    Parameters
    ----------
    mission : MissionFile
        The validated mission file (:func:`cans.config.mission.load_mission`).
    """

    def __init__(self, mission: MissionFile) -> None:
        if not isinstance(mission, MissionFile):
            raise InputError(f"mission: expected a MissionFile, got {type(mission).__name__}")
        self.file = mission
        self.cfg = mission.mission
        self.radius = float(mission.robot.radius_m)
        self.lo = np.array(self.cfg.bounds_lo_m, float)
        self.hi = np.array(self.cfg.bounds_hi_m, float)
        self.tasks = [TaskStatus(k, t.type) for k, t in enumerate(mission.task)]
        self._work = [_Work() for _ in mission.task]
        self.home: np.ndarray | None = (
            None if self.cfg.home_m is None else np.array(self.cfg.home_m, float)
        )
        self.goal: np.ndarray | None = None
        self.active: int | None = None
        self.reassessments = 0
        self.map_changes = 0
        self._version: int | None = None
        self._fails = 0
        self._had_success = False
        self._reason = ""
        self._now = 0.0

    # ------------------------------------------------------------------ helpers
    @property
    def cruise_z(self) -> float:
        if self.cfg.cruise_height_m is not None:
            return float(self.cfg.cruise_height_m)
        return float(self.home[2]) if self.home is not None else 0.0

    def goal_problem(self, p: np.ndarray, snap: MapSnapshot) -> str:
        """Why ``p`` (3,) cannot be a goal ("" if it can)."""
        r = self.radius
        if np.any(p < self.lo + r) or np.any(p > self.hi - r):
            return f"goal {np.round(p, 2).tolist()} is outside the room less the robot radius"
        if len(snap.obstacles):
            c = clearance(p[None, :], pack_obstacles(list(snap.obstacles), margin_m=r))[0]
            if c <= r:
                return f"goal {np.round(p, 2).tolist()} is within {r} m of a mapped obstacle"
        if snap.free is not None:
            s = snap.free.state(p[None, :])[0]
            if s == OCCUPIED:
                return f"goal {np.round(p, 2).tolist()} is in space seen occupied"
        return ""

    def _blacklisted(self, k: int, p: np.ndarray) -> bool:
        return any(np.linalg.norm(p - b) < _BLACKLIST_M for b in self._work[k].blacklist)

    def _around(self, target: np.ndarray, standoff: float, pos: np.ndarray, z: float | None):
        """Candidate goals at ``standoff`` around ``target``, the robot's side first."""
        if standoff <= 0:
            return [target.copy()]
        d = pos - target
        base = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 1e-6 else 0.0
        out = []
        for j in range(_AROUND):
            # 0, +1, -1, +2, -2 ... steps of 30 degrees from the robot's side
            s = (j + 1) // 2 * (1 if j % 2 else -1)
            a = base + s * 2 * math.pi / _AROUND
            q = target + standoff * np.array([math.cos(a), math.sin(a), 0.0])
            if z is not None:
                q[2] = z
            out.append(q)
        return out

    def _first_valid(self, k: int, cands, snap: MapSnapshot) -> tuple[np.ndarray | None, str]:
        why = "no candidate goal"
        for q in cands:
            if self._blacklisted(k, q):
                why = "every candidate goal was unreachable"
                continue
            prob = self.goal_problem(q, snap)
            if not prob:
                return q, ""
            why = prob
        return None, why

    # ------------------------------------------------------------------ tasks
    def _choose(self, k: int, now_s: float, pos: np.ndarray, snap: MapSnapshot):
        """(goal or None, state, reason) for task ``k``; state: active, waiting, done, failed."""
        t = self.file.task[k]
        st = self.tasks[k]
        elapsed = now_s - (st.started_s if st.started_s is not None else now_s)
        tol = self.cfg.reach_tolerance_m
        if isinstance(t, ReturnTask):
            if self.home is None:
                return None, "failed", "no home (no pose yet and no mission.home_m)"
            g, why = self._first_valid(k, [self.home], snap)
            if g is None:
                return None, "failed", f"home unreachable: {why}"
            if np.linalg.norm(pos - g) <= tol:
                return None, "done", f"home reached ({np.linalg.norm(pos - g):.3f} m)"
            return g, "active", "returning home"
        if isinstance(t, VisitTask):
            if t.point_m is not None:
                target = np.array(t.point_m, float)
                z = None
            else:
                areas = [a for a in snap.areas if a.area_class == t.area_class]
                if not areas:
                    return None, "waiting", f"no area of class {t.area_class!r} in the map yet"
                target = min(areas, key=lambda a: float(np.linalg.norm(a.center_m - pos))).center_m
                z = self.cruise_z
            if self.goal is not None and self.active == k and not self._blacklisted(k, self.goal):
                if not self.goal_problem(self.goal, snap):
                    if np.linalg.norm(pos - self.goal) <= tol:
                        return None, "done", "stand-off point reached"
                    return self.goal, "active", "visiting"
            g, why = self._first_valid(k, self._around(target, t.standoff_m, pos, z), snap)
            if g is None:
                return None, "failed", f"visit {np.round(target, 2).tolist()}: {why}"
            if np.linalg.norm(pos - g) <= tol:
                return None, "done", "stand-off point reached"
            return g, "active", "visiting"
        if isinstance(t, InspectTask):
            return self._inspect(k, t, elapsed, pos, snap)
        if isinstance(t, ExploreTask):
            return self._explore(k, t, pos, snap)
        raise InputError(f"unknown task {t!r}")  # pragma: no cover - the model forbids it

    def _inspect(self, k, t: InspectTask, elapsed: float, pos, snap: MapSnapshot):
        w = self._work[k]
        tol = self.cfg.reach_tolerance_m
        if t.area_class is not None:
            targets = [
                (a.id, a.center_m) for a in snap.areas
                if a.area_class == t.area_class and a.n_obs >= t.min_observations
            ]  # fmt: skip
        elif t.kind == "area":
            targets = [(a.id, a.center_m) for a in snap.areas if a.n_obs >= t.min_observations]
        else:
            targets = [
                (o.id, o.center_m) for o, n in zip(snap.obstacles, snap.n_obs, strict=True)
                if o.kind == t.kind and n >= t.min_observations
                and np.all(o.center_m > self.lo) and np.all(o.center_m < self.hi)
            ]  # fmt: skip
        what = t.area_class or t.kind
        if not targets and not w.done_targets:
            if elapsed >= t.wait_s:
                return None, "failed", f"no {what} in the map after {t.wait_s:.0f} s"
            return None, "waiting", f"no {what} in the map yet"
        # the current target, while it still exists and is not reached
        if w.target_id is not None and self.goal is not None and self.active == k:
            if np.linalg.norm(pos - self.goal) <= tol:
                w.done_targets.add(w.target_id)
                self.tasks[k].reached += 1
                w.target_id = None
            elif not self._blacklisted(k, self.goal) and not self.goal_problem(self.goal, snap):
                return self.goal, "active", f"inspecting feature {w.target_id}"
            else:
                w.done_targets.add(w.target_id)
                w.target_id = None
        left = [(i, c) for i, c in targets if i not in w.done_targets]
        if len(w.done_targets) >= t.max_targets or not left:
            return None, "done", f"{self.tasks[k].reached} of {len(w.done_targets)} targets reached"
        left.sort(key=lambda ic: float(np.linalg.norm(ic[1] - pos)))
        for fid, c in left:
            g, _ = self._first_valid(k, self._around(c, t.standoff_m, pos, self.cruise_z), snap)
            if g is not None:
                w.target_id = fid
                return g, "active", f"inspecting feature {fid}"
            w.done_targets.add(fid)
            self.tasks[k].unreachable += 1
        return None, "done", f"{self.tasks[k].reached} of {len(w.done_targets)} targets reached"

    def _coverage(self, t: ExploreTask, free: FreeSpace) -> tuple[float, np.ndarray, tuple]:
        """Known share of the box's voxels, the state grid, and the box's index slices."""
        st = free.states()
        lo = np.clip(np.floor((np.array(t.box_lo_m) - free.lo) / free.voxel), 0, None).astype(int)
        hi = np.minimum(
            np.ceil((np.array(t.box_hi_m) - free.lo) / free.voxel).astype(int), free.shape
        )
        sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        box = st[sl]
        cov = float((box != UNKNOWN).mean()) if box.size else 0.0
        return cov, st, sl

    def _explore(self, k, t: ExploreTask, pos, snap: MapSnapshot):
        from scipy.ndimage import uniform_filter

        w = self._work[k]
        free = snap.free
        if free is None:
            return None, "failed", "explore needs the free-space record; none is available"
        cov, st, sl = self._coverage(t, free)
        self.tasks[k].coverage = round(cov, 4)
        if cov >= t.coverage:
            return None, "done", f"coverage {cov:.3f} >= {t.coverage}"
        tol = self.cfg.reach_tolerance_m
        unknown = np.zeros(st.shape, np.float32)
        unknown[sl] = st[sl] == UNKNOWN
        column = unknown.sum(axis=2)
        gain = uniform_filter(column, size=_GAIN_WINDOW, mode="constant") * _GAIN_WINDOW**2
        z = self.cruise_z
        kz = int(np.floor((z - free.lo[2]) / free.voxel))
        if not 0 <= kz < st.shape[2]:
            return None, "failed", f"cruise height {z} m is outside the free-space record"
        # keep the current goal while it still shows unknown space and is not reached
        if self.goal is not None and self.active == k:
            gi = np.floor((self.goal - free.lo) / free.voxel).astype(int)
            g_gain = (
                float(gain[gi[0], gi[1]])
                if 0 <= gi[0] < st.shape[0] and 0 <= gi[1] < st.shape[1]
                else 0.0
            )
            reached = np.linalg.norm(pos - self.goal) <= max(tol, 0.25)
            if reached:
                self.tasks[k].reached += 1
            elif (
                g_gain > 0.3 * w.initial_gain
                and not self._blacklisted(k, self.goal)
                and not self.goal_problem(self.goal, snap)
            ):
                return self.goal, "active", f"exploring (coverage {cov:.3f})"
            else:
                self.reassessments += 1  # the goal's unknown space was seen from elsewhere
        layer = st[:, :, kz]
        free_l = layer == FREE
        near = np.zeros_like(free_l)
        unk = st == UNKNOWN
        for nb in (unk[:, :, max(kz - 1, 0)], unk[:, :, min(kz + 1, st.shape[2] - 1)]):
            near |= nb
        u2 = layer == UNKNOWN
        near[1:, :] |= u2[:-1, :]
        near[:-1, :] |= u2[1:, :]
        near[:, 1:] |= u2[:, :-1]
        near[:, :-1] |= u2[:, 1:]
        box2 = np.zeros_like(free_l)
        box2[sl[0], sl[1]] = True
        idx = np.argwhere(free_l & near & box2 & (gain > 0))
        why = "no frontier in the box"
        if len(idx):
            cent = free.lo[:2] + (idx + 0.5) * free.voxel
            d = np.hypot(cent[:, 0] - pos[0], cent[:, 1] - pos[1])
            ok = (d >= t.min_goal_distance_m) & (d <= t.max_goal_distance_m)
            if not ok.any():
                ok = d >= t.min_goal_distance_m
            why = f"no frontier farther than {t.min_goal_distance_m} m"
            g_all = gain[idx[:, 0], idx[:, 1]]
            score = np.where(ok, g_all / (1.0 + d), -np.inf)
            for j in np.argsort(-score, kind="stable")[:40]:
                if not np.isfinite(score[j]):
                    break
                q = np.array([cent[j, 0], cent[j, 1], z])
                if self._blacklisted(k, q):
                    continue
                prob = self.goal_problem(q, snap)
                why = prob or why
                if not prob:
                    w.initial_gain = float(g_all[j])
                    w.stuck_since = None
                    return q, "active", f"exploring (coverage {cov:.3f})"
        # no frontier goal (the first frames, a narrow view): probe - a short move toward the
        # most unknown space around, which also turns the camera (it looks along the motion)
        r = t.min_goal_distance_m + 0.3
        best, best_gain = None, -1.0
        for j in range(8):
            a = 2 * math.pi * j / 8
            q = np.array([pos[0] + r * math.cos(a), pos[1] + r * math.sin(a), z])
            gi = np.floor((q - free.lo) / free.voxel).astype(int)
            if not (0 <= gi[0] < st.shape[0] and 0 <= gi[1] < st.shape[1]):
                continue
            gq = float(gain[gi[0], gi[1]])
            if gq > best_gain and not self._blacklisted(k, q) and not self.goal_problem(q, snap):
                best, best_gain = q, gq
        if best is not None and best_gain > 0:
            w.initial_gain = best_gain
            w.stuck_since = None
            return best, "active", f"probing for unknown space ({why}; coverage {cov:.3f})"
        if w.stuck_since is None:
            w.stuck_since = self._now
        if self._now - w.stuck_since >= _STUCK_S:
            return None, "failed", f"{why} for {_STUCK_S:.0f} s (coverage {cov:.3f})"
        return None, "waiting", f"{why} (coverage {cov:.3f})"

    # ------------------------------------------------------------------ the step
    def _order(self) -> list[int]:
        ks = list(range(len(self.tasks)))
        if self.cfg.order == "priority":
            ks.sort(key=lambda k: -self.file.task[k].priority)
        return ks

    def step(
        self,
        now_s: float,
        position_m: Any,
        snapshot: MapSnapshot,
        feedback: Sequence[PlanFeedback] = (),
    ) -> Decision:
        """Advance the mission (module docstring).

        Parameters
        ----------
        now_s : float
            Run time, seconds.
        position_m : array_like
            (3,) robot position, run world, metres.
        snapshot : MapSnapshot
        feedback : sequence of PlanFeedback
            Planner answers since the last step, oldest first.
        """
        t0 = time.perf_counter()
        self._now = float(now_s)
        pos = check_array(position_m, "position_m", shape=(3,), finite=True)
        if not isinstance(snapshot, MapSnapshot):
            raise InputError(f"snapshot: expected a MapSnapshot, got {type(snapshot).__name__}")
        if self.home is None:
            self.home = pos.copy()
        if self._version is not None and snapshot.version != self._version:
            self.map_changes += 1
            if self.goal is not None and self.goal_problem(self.goal, snapshot):
                self.reassessments += 1  # a new obstacle on the goal: choose again below
        self._version = snapshot.version
        self._take_feedback(feedback)
        goal = None
        for k in self._order():
            st = self.tasks[k]
            if st.state in ("done", "failed"):
                continue
            if st.started_s is None:
                st.started_s = float(now_s)
            limit = self.file.task[k].time_limit_s
            if limit is not None and now_s - st.started_s >= limit:
                self._end(k, now_s, "failed", f"time limit {limit:g} s", snapshot)
                continue
            g, state, reason = self._choose(k, now_s, pos, snapshot)
            if state in ("done", "failed"):
                self._end(k, now_s, state, reason, snapshot)
                continue
            st.state, st.reason = state, reason
            if state == "waiting" and self.cfg.order == "priority":
                continue  # a task that cannot start yet yields to the next one
            if g is not None and (self.goal is None or np.linalg.norm(g - self.goal) > 1e-9):
                st.goals += 1
                self._fails = 0
                self._had_success = False
            if self.active is not None and self.active != k:
                if self.tasks[self.active].state == "active":
                    self.tasks[self.active].state = "pending"
                    self.reassessments += 1  # pre-empted
            self.active = k
            goal = g
            break
        else:
            self.active = None
        self.goal = goal
        ended = all(t.state in ("done", "failed") for t in self.tasks)
        if ended:
            state = "done" if all(t.state == "done" for t in self.tasks) else "finished"
            failed = [
                f"task {t.index} ({t.type}): {t.reason}" for t in self.tasks if t.state == "failed"
            ]
            reason = "every task done" if state == "done" else "; ".join(failed)
        else:
            state = "running"
            cur = self.tasks[self.active] if self.active is not None else None
            reason = cur.reason if cur is not None else "waiting"
        status = MissionStatus(
            stamp_s=float(now_s),
            state=state,
            task_index=-1 if self.active is None else int(self.active),
            goal_m=None if goal is None else goal.copy(),
            reason=reason,
            tasks=[TaskStatus(**t.__dict__) for t in self.tasks],
            reassessments=self.reassessments,
            map_changes=self.map_changes,
            decide_ms=(time.perf_counter() - t0) * 1e3,
        )
        return Decision(None if goal is None else goal.copy(), status)

    def _end(self, k: int, now_s: float, state: str, reason: str, snap: MapSnapshot) -> None:
        st = self.tasks[k]
        st.state, st.reason, st.ended_s = state, reason, float(now_s)
        if state == "done" and st.type in ("visit", "return"):
            st.reached += 1
        if self.active == k:
            self.goal = None
            self.active = None

    def _take_feedback(self, feedback: Sequence[PlanFeedback]) -> None:
        if self.goal is None or self.active is None:
            return
        for fb in feedback:
            g = np.asarray(fb.goal_m, float)
            if g.shape != (3,) or np.linalg.norm(g - self.goal) > 1e-3:
                continue  # an answer to an older goal
            if fb.success:
                self._fails = 0
                self._had_success = True
                continue
            self._fails += 1
            if self._had_success:
                self.reassessments += 1  # the path got blocked
                self._had_success = False
            if self._fails >= self.cfg.max_plan_failures:
                k = self.active
                self._work[k].blacklist.append(self.goal.copy())
                self.tasks[k].unreachable += 1
                self.reassessments += 1
                self._fails = 0
                self.tasks[k].reason = f"goal unreachable ({fb.reason[:200]})"
                if self._work[k].target_id is not None:
                    self._work[k].done_targets.add(self._work[k].target_id)
                    self._work[k].target_id = None
                self.goal = None
                return


def check_mission(mission: MissionFile, snapshot: MapSnapshot | None = None) -> list[str]:
    """Static problems of a validated mission, against a map when given.

    Returns a list of sentences (empty: nothing found): a ``visit`` point or ``home_m`` inside
    a mapped obstacle (within the robot radius), an ``inspect`` of a kind the map has none of,
    an ``explore`` box outside the free-space record, a map with no feature at all.
    """
    out: list[str] = []
    m = Mission(mission)
    if snapshot is None:
        return out
    if not len(snapshot.obstacles) and not len(snapshot.areas):
        out.append("the map is empty: inspect and visit-by-class tasks have nothing to go to")
    for k, t in enumerate(mission.task):
        if isinstance(t, VisitTask) and t.point_m is not None:
            p = np.array(t.point_m, float)
            if t.standoff_m == 0:
                prob = m.goal_problem(p, snapshot)
                if prob:
                    out.append(f"task[{k}] (visit): {prob}")
        if isinstance(t, InspectTask) and t.kind in ("ellipsoid", "prism"):
            if not any(o.kind == t.kind for o in snapshot.obstacles):
                out.append(f"task[{k}] (inspect): the map has no {t.kind}")
        if isinstance(t, InspectTask | VisitTask) and t.area_class is not None:
            if not any(a.area_class == t.area_class for a in snapshot.areas):
                out.append(f"task[{k}] ({t.type}): the map has no area of class {t.area_class!r}")
    if mission.mission.home_m is not None:
        prob = m.goal_problem(np.array(mission.mission.home_m, float), snapshot)
        if prob:
            out.append(f"mission.home_m: {prob}")
    return out
