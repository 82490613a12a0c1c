"""cans.planning: the ASTRO trajectory optimiser and its obstacle queries (thesis section V.B).

``plan(start, goal, obstacles, config) -> Trajectory`` plans one minimum-energy trajectory;
``plan_with_queries(start, goal, query, config)`` runs the plan-query-replan loop against an
obstacle source (``brute_force_source`` in memory, ``StoreSource`` over a kvdb store);
``load_map`` reads a ``map.json`` or ``map.sqlite``.
"""

# numba's cache of an installed cans goes outside site-packages (issue 15, item 8), set up
# before any kernel module is imported
import cans.config.numba_cache  # noqa: F401
from cans.planning.astro import Trajectory, bfgs, plan, planning_config
from cans.planning.basis import LegendreBasis
from cans.planning.mapfile import load_map
from cans.planning.obstacles import Obstacle, clearance, ellipsoid_distance, to_obstacles
from cans.planning.query import (
    MemorySource,
    ObstacleSource,
    Prism,
    QueryPlanResult,
    Replanner,
    StoreSource,
    brute_force_source,
    obstacles_in_prism,
    path_prism,
    plan_with_queries,
)

__all__ = [
    "LegendreBasis",
    "MemorySource",
    "Obstacle",
    "ObstacleSource",
    "Prism",
    "QueryPlanResult",
    "Replanner",
    "StoreSource",
    "Trajectory",
    "bfgs",
    "brute_force_source",
    "clearance",
    "ellipsoid_distance",
    "load_map",
    "obstacles_in_prism",
    "path_prism",
    "plan",
    "plan_with_queries",
    "planning_config",
    "to_obstacles",
]
