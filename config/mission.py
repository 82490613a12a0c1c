"""Mission files (issue 16 item 4): the tasks a robot is sent to do, the robot, and the active
synthetic camera that carries it out in simulation.

A mission file is TOML, validated as strictly as the configuration (unknown keys, unknown task
types, classes or kinds, out-of-range values are :class:`ConfigError` naming the key)::

    [mission]
    order = "sequence"            # or "priority": highest priority first, ties in file order
    bounds_lo_m = [-1.0, -3.0, -1.25]   # the room, run world (metres)
    bounds_hi_m = [5.0, 3.0, 1.75]

    [robot]
    radius_m = 0.2

    [[task]]
    type = "explore"
    box_lo_m = [-0.5, -2.5, -1.25]
    box_hi_m = [4.5, 2.5, 1.0]
    coverage = 0.6
    time_limit_s = 100

    [[task]]
    type = "return"

Coordinates are in the **run's world**: the frame SLAM estimates poses in (the first camera's
position, x its forward direction, z up; ``slam.initial_attitude``). ``home_m`` defaults to
the first pose of the run.

Task types: ``visit`` (``point_m``, or the nearest area of ``area_class``, at ``standoff_m``),
``explore`` (a box, until ``coverage`` of its voxels are known or ``time_limit_s``),
``inspect`` (every map feature of ``kind`` or every area of ``area_class``, each at
``standoff_m``), ``return`` (home).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from cans.config.base import Section
from cans.config.errors import ConfigError
from cans.config.metrics import AREA_CLASSES as _AREA_CLASSES

__all__ = [
    "AREA_CLASSES",
    "FEATURE_KINDS",
    "ActiveConfig",
    "ExploreTask",
    "InspectTask",
    "MissionConfig",
    "MissionFile",
    "ReturnTask",
    "RobotConfig",
    "VisitTask",
    "load_mission",
    "parse_mission",
    "with_mission",
]

#: Classes of areas of interest a mission may name (the default imaging.areas.classes).
AREA_CLASSES = _AREA_CLASSES
#: Kinds of store features a mission may name.
FEATURE_KINDS = ("ellipsoid", "prism", "area")

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Task(Section):
    priority: int = Field(0, description="Larger first when mission.order = 'priority'")
    time_limit_s: float | None = Field(
        None, gt=0, description="The task ends (failed, or done for explore) after this long, s"
    )


class VisitTask(_Task):
    """Go to a point, or to the nearest area of a class, and stop at a stand-off distance."""

    type: Literal["visit"]
    point_m: Vec3 | None = Field(None, description="Target point, run world, metres")
    area_class: Literal[AREA_CLASSES] | None = Field(  # type: ignore[valid-type]
        None, description="Target: the nearest area of this class in the map"
    )
    standoff_m: float = Field(0.0, ge=0, description="Stop this far from the target, metres")

    @model_validator(mode="after")
    def _one_target(self) -> VisitTask:
        if (self.point_m is None) == (self.area_class is None):
            raise ValueError("visit: give exactly one of point_m and area_class")
        return self


class ExploreTask(_Task):
    """Explore a box until a share of its voxels is known or a time limit."""

    type: Literal["explore"]
    box_lo_m: Vec3 = Field(description="Box corner, run world, metres")
    box_hi_m: Vec3 = Field(description="Opposite box corner, run world, metres")
    coverage: float = Field(
        0.8, gt=0, le=1, description="Done when this share of the box's voxels is known"
    )
    min_goal_distance_m: float = Field(
        0.5, ge=0, description="Frontier goals at least this far from the robot, metres"
    )
    max_goal_distance_m: float = Field(
        2.5, gt=0, description="Frontier goals at most this far from the robot, metres"
    )

    @model_validator(mode="after")
    def _box(self) -> ExploreTask:
        if any(h <= lo for lo, h in zip(self.box_lo_m, self.box_hi_m, strict=True)):
            raise ValueError(
                f"explore: box_lo_m {self.box_lo_m} < box_hi_m {self.box_hi_m} expected"
            )
        if self.min_goal_distance_m >= self.max_goal_distance_m:
            raise ValueError("explore: min_goal_distance_m < max_goal_distance_m expected")
        return self


class InspectTask(_Task):
    """Visit every map feature of a kind, or every area of a class, at a stand-off distance."""

    type: Literal["inspect"]
    kind: Literal[FEATURE_KINDS] | None = Field(  # type: ignore[valid-type]
        None, description="Feature kind to inspect"
    )
    area_class: Literal[AREA_CLASSES] | None = Field(  # type: ignore[valid-type]
        None, description="Area class to inspect"
    )
    standoff_m: float = Field(0.8, ge=0, description="Stand-off distance, metres")
    min_observations: int = Field(3, ge=1, description="Features seen fewer times are skipped")
    max_targets: int = Field(20, ge=1, description="At most this many targets (nearest first)")
    wait_s: float = Field(
        20.0, gt=0, description="With no target in the map after this long, the task fails, s"
    )

    @model_validator(mode="after")
    def _one_selector(self) -> InspectTask:
        if (self.kind is None) == (self.area_class is None):
            raise ValueError("inspect: give exactly one of kind and area_class")
        return self


class ReturnTask(_Task):
    """Go home (``mission.home_m``, default the run's first pose)."""

    type: Literal["return"]


Task = Annotated[VisitTask | ExploreTask | InspectTask | ReturnTask, Field(discriminator="type")]


class RobotConfig(Section):
    """The robot the mission drives."""

    radius_m: float = Field(
        0.2, gt=0, le=2, description="Robot radius: goals and collisions keep this clear, metres"
    )


class MissionConfig(Section):
    """How the tasks are ordered and judged."""

    order: Literal["sequence", "priority"] = Field(
        "sequence", description="Tasks in file order, or highest priority first"
    )
    bounds_lo_m: Vec3 = Field(
        [-1.0, -3.0, -1.25], description="Room corner, run world, metres (default: the synthetic "
        "room seen from the active source's default start)"
    )  # fmt: skip
    bounds_hi_m: Vec3 = Field([5.0, 3.0, 1.75], description="Opposite room corner, metres")
    home_m: Vec3 | None = Field(None, description="Home, run world (default: the first pose)")
    cruise_height_m: float | None = Field(
        None, description="z of every goal, run world metres (default: home's z)"
    )
    reach_tolerance_m: float = Field(
        0.1, gt=0, description="A goal is reached within this distance, metres"
    )
    max_plan_failures: int = Field(
        4, ge=1, description="Failed plans in a row before a goal counts as unreachable"
    )
    rate_hz: float = Field(2.0, gt=0, description="Mission decisions per second")
    plan_duration_s: float | None = Field(
        4.0,
        gt=0,
        description="planning.duration_s during the mission (the time the planner gives each "
        "leg; its default, 10 s, makes the robot crawl to near goals); None: the config's",
    )
    free_voxel_m: float = Field(0.1, gt=0, description="Edge of a free-space voxel, metres")
    free_stride: int = Field(8, ge=1, description="Depth pixels used: every n-th row and column")

    @model_validator(mode="after")
    def _bounds(self) -> MissionConfig:
        if any(h <= lo for lo, h in zip(self.bounds_lo_m, self.bounds_hi_m, strict=True)):
            raise ValueError(
                f"mission: bounds_lo_m {self.bounds_lo_m} < bounds_hi_m {self.bounds_hi_m} expected"
            )
        return self


class ActiveConfig(Section):
    """The active synthetic camera (:mod:`cans.imaging.sources.synthetic.active`)."""

    start_m: Vec3 = Field(
        [-2.0, 0.0, 1.25], description="Start position of the camera, scene world, metres"
    )
    start_yaw_rad: float = Field(0.0, description="Start heading about scene z, radians")
    speed_limit_mps: float = Field(0.4, gt=0, le=5, description="Speed limit, m/s")
    accel_limit_mps2: float = Field(0.8, gt=0, description="Acceleration limit, m/s^2")
    yaw_rate_limit_rps: float = Field(0.6, gt=0, description="Turn-rate limit, rad/s")
    tracking_gain_per_s: float = Field(
        2.0, gt=0, description="Feedback gain of the tracking controller, 1/s"
    )
    tracking_error_m: float = Field(
        0.02, ge=0, description="RMS of a slowly varying (1 s) tracking error, metres"
    )
    look: Literal["motion", "point"] = Field(
        "motion", description="Heading along the motion, or toward look_at_m"
    )
    look_at_m: Vec3 = Field(
        [0.0, 0.0, 0.9], description="Point looked at with look = 'point', scene world, metres"
    )
    duration_s: float = Field(120.0, gt=0, description="Simulated time of a run, seconds")


class MissionFile(Section):
    """A whole mission file."""

    mission: MissionConfig = Field(default_factory=MissionConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    active: ActiveConfig = Field(default_factory=ActiveConfig)
    task: list[Task] = Field(min_length=1, description="The tasks")

    @model_validator(mode="after")
    def _targets_in_room(self) -> MissionFile:
        lo, hi = self.mission.bounds_lo_m, self.mission.bounds_hi_m
        r = self.robot.radius_m

        def inside(p: list[float]) -> bool:
            return all(a + r <= v <= b - r for a, v, b in zip(lo, p, hi, strict=True))

        for k, t in enumerate(self.task):
            if isinstance(t, VisitTask) and t.point_m is not None and not inside(t.point_m):
                raise ValueError(
                    f"task[{k}] (visit): point_m {t.point_m} is outside the room "
                    f"{lo}..{hi} less the robot radius {r} m"
                )
            if isinstance(t, ExploreTask):
                if any(
                    b <= a2 or b2 <= a
                    for a, b, a2, b2 in zip(t.box_lo_m, t.box_hi_m, lo, hi, strict=True)
                ):
                    raise ValueError(f"task[{k}] (explore): the box does not overlap the room")
        if self.mission.home_m is not None and not inside(self.mission.home_m):
            raise ValueError(f"mission.home_m {self.mission.home_m} is outside the room")
        return self


def _format(exc: ValidationError, where: str) -> str:
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        got = e.get("input")
        shown = "" if isinstance(got, dict | list) else f" (got {got!r})"
        lines.append(f"{loc}: {msg}{shown}" if loc else msg)
    return f"{where}: " + "; ".join(lines)


def parse_mission(text: str, where: str = "mission") -> MissionFile:
    """Validate mission TOML text; :class:`ConfigError` naming every bad key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    if "task" in data and not isinstance(data["task"], list):
        raise ConfigError(f"{where}: 'task' must be an array of tables ([[task]])")
    for k, t in enumerate(data.get("task", [])):
        if isinstance(t, dict) and t.get("type") not in ("visit", "explore", "inspect", "return"):
            raise ConfigError(
                f"{where}: task[{k}]: unknown task type {t.get('type')!r}; known: visit, "
                "explore, inspect, return"
            )
    try:
        return MissionFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, where)) from None


def load_mission(path: str | Path) -> MissionFile:
    """Read and validate a mission file (:func:`parse_mission`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"mission file {str(p)!r}: cannot read ({exc.strerror})") from None
    return parse_mission(text, f"mission file {str(p)!r}")


def with_mission(config: Any, mission: MissionFile) -> Any:
    """``config`` (a :class:`~cans.config.CansConfig`) as a run of ``mission`` needs it:
    ``planning.duration_s`` from ``mission.plan_duration_s`` when given (both runtimes)."""
    if not isinstance(mission, MissionFile):
        raise ConfigError(f"mission: expected a MissionFile, got {type(mission).__name__}")
    if mission.mission.plan_duration_s is None:
        return config
    planning = config.planning.model_copy(update={"duration_s": mission.mission.plan_duration_s})
    return config.model_copy(update={"planning": planning})
