"""The plan-query-replan loop of thesis section V.B (the agent of Fig. IV.3).

ASTRO plans with the obstacles known so far; a prism (box) around the planned path plus
``prism_margin_m`` is formed, every feature in it is fetched from the map, and the plan is
repeated with what was found until a round finds nothing new.

The map is an *obstacle source*: any callable ``query(lo (3,), hi (3,)) -> list of Obstacle``
returning the obstacles whose **centroid** lies in the axis-aligned box ``[lo, hi]`` (the range
search of the k-vector store on its ``x y z`` metrics). A box on centroids misses a large
obstacle whose centre lies outside the prism while its body reaches into it, so the box sent to
the source is the prism widened by ``max_extent_m + safety_margin_m`` (the largest bounding
radius expected); the returned obstacles are then kept exactly when their inflated bounding
sphere intersects the prism. An obstacle bigger than ``max_extent_m`` is found in either of two
ways: a source with a ``larger_than(radius_m)`` method (both sources here have one; the store
answers it with range searches on the axis metrics) returns every obstacle larger than the
extent, wherever it is, and those are tested against the prism exactly; and an obstacle bigger
than assumed that a box query returns widens the box and the query is repeated. Without
``larger_than``, an obstacle bigger than ``max_extent_m`` whose centre lies beyond the widened
box is missed: set ``max_extent_m`` to the map's largest bounding radius then.

The prism is oriented along the path (config ``prism_oriented``, see :func:`path_prism`): the
store's range search is per metric, so the box sent is the oriented prism's axis-aligned hull
(widened as above), and the exact sphere-prism test then drops what lies outside the prism.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.metrics import GEOMETRY
from cans.config.validation import check_array
from cans.planning.astro import Trajectory, ensure_compiled, plan, planning_config
from cans.planning.obstacles import Obstacle, to_obstacles

__all__ = [
    "MemorySource",
    "ObstacleSource",
    "Prism",
    "QueryPlanResult",
    "Replanner",
    "StoreSource",
    "brute_force_source",
    "obstacles_in_prism",
    "path_prism",
    "plan_with_queries",
    "sphere_box_overlap",
]

#: ``query(lo (3,), hi (3,)) -> obstacles whose centroid lies in [lo, hi]``.
ObstacleSource = Callable[[np.ndarray, np.ndarray], Sequence[Obstacle]]


@dataclass(frozen=True)
class Prism:
    """An oriented box: the points ``x`` with ``lo <= R.T x <= hi`` (componentwise).

    Attributes
    ----------
    rotation : numpy.ndarray
        (3, 3) the box axes as columns, world frame (identity: axis aligned).
    lo, hi : numpy.ndarray
        (3,) bounds along those axes, metres.
    """

    rotation: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """The world axis-aligned box ``(lo, hi)`` holding the prism (what the store searches)."""
        corners = np.array(
            [[(self.lo, self.hi)[i][0], (self.lo, self.hi)[j][1], (self.lo, self.hi)[k][2]]
             for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        )  # fmt: skip
        world = corners @ self.rotation.T
        return world.min(axis=0), world.max(axis=0)

    def overlaps(self, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(K,) True where a sphere (centre (K, 3), radius (K,)) meets the prism."""
        local = np.asarray(centers, dtype=np.float64).reshape(-1, 3) @ self.rotation
        return sphere_box_overlap(local, radii, self.lo, self.hi)

    @property
    def volume_m3(self) -> float:
        """Volume, cubic metres."""
        return float(np.prod(self.hi - self.lo))


def path_prism(positions: np.ndarray, margin_m: float, *, oriented: bool = True) -> Prism:
    """The prism around path samples (N, 3) plus ``margin_m`` metres on every side.

    Oriented: the first axis runs from the first to the last sample, the second is the principal
    direction of the samples' offsets from that line (PCA), the third completes a right-handed
    frame; this box is much smaller than the axis-aligned one for a diagonal path. Otherwise the
    box is aligned with the world axes. A degenerate path (both ends equal) gets world axes.
    """
    p = check_array(positions, "positions", shape=(None, 3), finite=True)
    if p.shape[0] == 0:
        raise InputError("positions: expected at least one sample, got none")
    R = np.eye(3)
    chord = p[-1] - p[0]
    if oriented and np.linalg.norm(chord) > 1e-9:
        e1 = chord / np.linalg.norm(chord)
        off = (p - p[0]) - np.outer((p - p[0]) @ e1, e1)
        w, v = np.linalg.eigh(off.T @ off)
        e2 = v[:, 2] - (v[:, 2] @ e1) * e1
        if np.linalg.norm(e2) < 1e-6 or w[2] < 1e-18:
            ref = np.array([0.0, 0.0, 1.0]) if abs(e1[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            e2 = np.cross(ref, e1)
        e2 /= np.linalg.norm(e2)
        R = np.column_stack([e1, e2, np.cross(e1, e2)])
    local = p @ R
    return Prism(R, local.min(axis=0) - margin_m, local.max(axis=0) + margin_m)


def sphere_box_overlap(
    centers: np.ndarray, radii: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """(K,) True where a sphere (centre (K, 3), radius (K,)) meets the box ``[lo, hi]``."""
    nearest = np.clip(centers, lo, hi)
    return ((centers - nearest) ** 2).sum(axis=1) <= np.asarray(radii) ** 2


def obstacles_in_prism(
    obstacles: Sequence[Obstacle], prism: Prism, margin_m: float
) -> list[Obstacle]:
    """The obstacles whose bounding sphere, inflated by ``margin_m``, meets the prism."""
    if not obstacles:
        return []
    c = np.array([o.center_m for o in obstacles])
    r = np.array([o.bounding_radius(margin_m) for o in obstacles])
    keep = prism.overlaps(c, r)
    return [o for o, k in zip(obstacles, keep, strict=True) if k]


class MemorySource:
    """An in-memory obstacle source: linear scans (for tests, benchmarks and ``cans plan``)."""

    def __init__(self, obstacles: Sequence[Any]) -> None:
        self.obstacles = to_obstacles(obstacles)
        self.centers = np.array([o.center_m for o in self.obstacles]).reshape(-1, 3)
        self.radii = np.array([o.bounding_radius() for o in self.obstacles])
        self.queries = 0

    def __call__(self, lo: np.ndarray, hi: np.ndarray) -> list[Obstacle]:
        """Obstacles whose centroid lies in ``[lo, hi]``."""
        self.queries += 1
        inside = ((self.centers >= lo) & (self.centers <= hi)).all(axis=1)
        return [self.obstacles[i] for i in np.nonzero(inside)[0]]

    def larger_than(self, radius_m: float) -> list[Obstacle]:
        """Obstacles whose bounding radius exceeds ``radius_m``, wherever they are."""
        return [self.obstacles[i] for i in np.nonzero(self.radii > radius_m)[0]]


def brute_force_source(obstacles: Sequence[Any]) -> MemorySource:
    """An in-memory obstacle source over ``obstacles`` (see :class:`MemorySource`)."""
    return MemorySource(obstacles)


class StoreSource:
    """Obstacle source over a kvdb ``Store`` with metrics ``x y z a b c qx qy qz qw``.

    It calls ``store.search(lo, hi)`` with bounds on ``x y z`` only (NaN elsewhere: unbounded)
    and reads the rows with ``store.get(ids)`` (quaternions, averaged in the store, are
    normalised by :meth:`Obstacle.from_metrics`). ``kinds`` maps ids to ``"ellipsoid"`` or
    ``"prism"`` when the store's rows do not carry it (default: ellipsoid).

    Parameters
    ----------
    store : object
        Has ``metrics`` (sequence of names), ``search(lo (m,), hi (m,)) -> ids`` and
        ``get(ids)`` returning either an (n, m) value array, a dict with ``values`` (and
        optionally ``kinds``), or an object with those attributes.
    """

    NAMES = GEOMETRY

    def __init__(self, store: Any, kinds: dict[int, str] | None = None) -> None:
        metrics = list(getattr(store, "metrics", []))
        missing = [n for n in self.NAMES if n not in metrics]
        if missing:
            raise InputError(f"store: expected metrics {list(self.NAMES)}, missing {missing}")
        self.store = store
        self.metrics = metrics
        self.cols = [metrics.index(n) for n in self.NAMES]
        self.kinds = kinds or {}
        self.queries = 0

    def __call__(self, lo: np.ndarray, hi: np.ndarray) -> list[Obstacle]:
        """Obstacles whose centroid lies in ``[lo, hi]`` (one range search on ``x y z``)."""
        m = len(self.metrics)
        qlo = np.full(m, np.nan)
        qhi = np.full(m, np.nan)
        qlo[self.cols[:3]] = lo
        qhi[self.cols[:3]] = hi
        self.queries += 1
        return self._rows(np.asarray(self.store.search(qlo, qhi), dtype=np.int64).ravel())

    def larger_than(self, radius_m: float) -> list[Obstacle]:
        """Obstacles with a bounding radius above ``radius_m``: range searches ``a``, ``b`` or
        ``c > radius_m / sqrt(3)`` (a box's radius is at most sqrt(3) times its largest half
        extent), then the exact radius test."""
        m = len(self.metrics)
        ids: set[int] = set()
        for col in self.cols[3:6]:
            qlo = np.full(m, np.nan)
            qhi = np.full(m, np.nan)
            qlo[col] = radius_m / np.sqrt(3.0)
            self.queries += 1
            ids.update(np.asarray(self.store.search(qlo, qhi), dtype=np.int64).ravel().tolist())
        got = self._rows(np.array(sorted(ids), dtype=np.int64))
        return [o for o in got if o.bounding_radius() > radius_m]

    def _rows(self, ids: np.ndarray) -> list[Obstacle]:
        m = len(self.metrics)
        if ids.size == 0:
            return []
        got = self.store.get(ids)
        kinds = None
        if isinstance(got, dict):
            values, kinds = got.get("values"), got.get("kinds")
        elif hasattr(got, "values") and not isinstance(got, np.ndarray):
            values, kinds = got.values, getattr(got, "kinds", None)
        else:
            values = got
        values = np.asarray(values, dtype=np.float64).reshape(ids.size, m)
        out = []
        for j, i in enumerate(ids.tolist()):
            row = values[j, self.cols]
            kind = kinds[j] if kinds is not None else self.kinds.get(i, "ellipsoid")
            if kind == "area":  # an area of interest is a surface, not an obstacle
                continue
            out.append(Obstacle.from_metrics(str(kind), row[:3], row[3:6], row[6:10], id=i))
        return out


def _same_geometry(a: Obstacle, b: Obstacle) -> bool:
    return (
        a.kind == b.kind
        and np.array_equal(a.center_m, b.center_m)
        and np.array_equal(a.axes_m, b.axes_m)
        and np.array_equal(a.quat_xyzw, b.quat_xyzw)
    )


@dataclass(frozen=True)
class QueryPlanResult:
    """Result of :func:`plan_with_queries`.

    Attributes
    ----------
    trajectory : Trajectory
        The last plan.
    obstacles : list of Obstacle
        Every obstacle fetched (the set the last plan used).
    rounds : int
        Plans made (at most ``max_replans + 1``: the last plan after the round limit uses
        everything fetched).
    queries : int
        Calls of the obstacle source (box queries, and one per ``larger_than`` call).
    converged : bool
        True when the last query found nothing new.
    prisms : list of Prism
        The prism of each round.
    solve_ms : float
        Wall time of the whole loop, milliseconds.
    """

    trajectory: Trajectory
    obstacles: list[Obstacle]
    rounds: int
    queries: int
    converged: bool
    prisms: list = field(default_factory=list)
    solve_ms: float = 0.0


def plan_with_queries(
    start: Any,
    goal: Any,
    query: ObstacleSource,
    config: Any = None,
    *,
    bounds: Any = None,
    known: Sequence[Obstacle] = (),
    initial: Trajectory | None = None,
) -> QueryPlanResult:
    """Plan, fetch the obstacles in a prism around the path, replan until nothing new is found.

    Parameters
    ----------
    start, goal : array_like
        (3,) or (6,) states, as for :func:`~cans.planning.astro.plan`.
    query : callable
        The obstacle source (see the module docstring).
    config : PlanningConfig or CansConfig, optional
        Uses ``prism_margin_m``, ``max_extent_m``, ``safety_margin_m``, ``max_replans`` (the
        most query rounds) and ``loop_time_limit_s`` (no new round starts after it), and
        everything :func:`plan` uses. After either limit one last plan uses everything found.
    bounds : (lo, hi), optional
        Workspace bounds passed to :func:`plan`.
    known : sequence of Obstacle
        Obstacles known before the first round (for example last cycle's).
    initial : Trajectory, optional
        Warm start of the first plan (later rounds warm-start from the round before when
        ``warm_start`` is set).

    Returns
    -------
    QueryPlanResult
        ``converged`` is False when a limit ended the loop while new obstacles were still being
        found: the trajectory then avoids everything fetched, but the map was not searched
        around its final shape.
    """
    if not callable(query):
        raise InputError(f"query: expected a callable query(lo, hi), got {type(query).__name__}")
    ensure_compiled()
    t0 = time.perf_counter()
    cfg = planning_config(config)
    found: dict[tuple, Obstacle] = {o.key(): o for o in to_obstacles(known)}
    extent = cfg.max_extent_m
    larger = getattr(query, "larger_than", None)
    queries = 0
    prisms = []
    converged = False
    rounds = 0
    warm = initial if cfg.warm_start else None
    while True:
        traj = plan(start, goal, list(found.values()), cfg, bounds=bounds, initial=warm)
        warm = traj if cfg.warm_start else None
        rounds += 1
        if rounds > cfg.max_replans or time.perf_counter() - t0 > cfg.loop_time_limit_s:
            break  # the last plan used everything found; the limits stop further queries
        prism = path_prism(
            traj.sample(max(cfg.check_samples, 2))[1],
            cfg.prism_margin_m,
            oriented=cfg.prism_oriented,
        )
        prisms.append(prism)
        lo, hi = prism.aabb()
        new = 0
        while True:
            widen = extent + cfg.safety_margin_m
            got = to_obstacles(query(lo - widen, hi + widen))
            queries += 1
            biggest = max((o.bounding_radius() for o in got), default=0.0)
            if biggest <= extent:
                break
            extent = biggest  # an obstacle bigger than assumed: widen and ask again
        if larger is not None:
            got = got + to_obstacles(larger(extent))
            queries += 1
        for o in obstacles_in_prism(got, prism, cfg.safety_margin_m):
            old = found.get(o.key())
            if old is None or not _same_geometry(old, o):
                found[o.key()] = o  # new, or moved since it was known (the map's values win)
                new += 1
        if new == 0:
            converged = True
            break
    return QueryPlanResult(
        trajectory=traj,
        obstacles=list(found.values()),
        rounds=rounds,
        queries=queries,
        converged=converged,
        prisms=prisms,
        solve_ms=(time.perf_counter() - t0) * 1e3,
    )


class Replanner:
    """Repeated planning for an agent: the obstacles fetched in one cycle seed the next.

    Parameters
    ----------
    query : callable
        The obstacle source (for example ``StoreSource(store)``).
    config : PlanningConfig or CansConfig, optional
    bounds : (lo, hi), optional
        Workspace bounds.

    Examples
    --------
    >>> rp = Replanner(brute_force_source([]))
    >>> rp.step([0, 0, 0, 0, 0, 0], [1, 0, 0]).trajectory.success
    True
    """

    def __init__(self, query: ObstacleSource, config: Any = None, *, bounds: Any = None) -> None:
        if not callable(query):
            raise InputError(
                f"query: expected a callable query(lo, hi), got {type(query).__name__}"
            )
        self.query = query
        self.config = planning_config(config)
        self.bounds = bounds
        self.known: list[Obstacle] = []
        self.last: QueryPlanResult | None = None

    def step(self, state: Any, goal: Any) -> QueryPlanResult:
        """Plan from ``state`` ((3,) or (6,): position and velocity) to ``goal``.

        The obstacles known from the last cycle start the loop; the map's current values
        replace any that moved. Obstacles the last cycle knew that are no longer returned by
        the map are kept until ``reset`` (a feature deleted from the map stays an obstacle).
        """
        res = plan_with_queries(
            state,
            goal,
            self.query,
            self.config,
            bounds=self.bounds,
            known=self.known,
            initial=None if self.last is None else self.last.trajectory,
        )
        self.known = res.obstacles
        self.last = res
        return res

    def reset(self) -> None:
        """Forget the obstacles carried between cycles."""
        self.known = []
        self.last = None
