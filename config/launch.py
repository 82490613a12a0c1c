"""The launch manifest of the realtime runtime (section ``[launch]`` of the configuration).

The manifest declares, per agent, whether it runs, the topics it reads and writes, how it is
stepped (at a fixed rate or whenever input arrives), its restart policy (``never``,
``on-failure`` or ``always``, at most ``max_restarts`` restarts within ``restart_window_s``,
exponential back-off from ``backoff_initial_s`` doubling up to ``backoff_max_s``) and its health
timeouts; and the Zenoh endpoints of the supervisor. The model is strict like every section:
an unknown key or an out-of-range value is a :class:`~cans.config.errors.ConfigError` naming it.

This module only checks the form (names, ranges, consistent back-off). Whether an agent name is
registered and whether a topic exists and has a producer is checked by
``cans.agents.runtime.manifest.check_manifest`` (``cans launch --check``), because ``cans.config``
imports nobody.

Example (TOML)::

    [launch.zenoh]
    listen = ["tcp/127.0.0.1:7447"]

    [launch.agents.planner]
    rate_hz = 5.0
    restart = "always"

    [launch.agents.query]
    listen = ["tcp/127.0.0.1:7448"]   # its own endpoint for direct clients (the default)
"""

from __future__ import annotations

import re
from typing import Literal

from pydantic import Field, field_validator, model_validator

from cans.config.base import Section
from cans.config.bus import check_endpoints

__all__ = [
    "DEFAULT_QUERY_ENDPOINT",
    "AgentSpec",
    "LaunchConfig",
    "ZenohEndpoints",
    "default_agents",
]

#: Where the query agent answers range queries directly (beside the router's 7447).
DEFAULT_QUERY_ENDPOINT = "tcp/127.0.0.1:7448"

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_TOPIC = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")
_CLASS = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*:[A-Za-z_][A-Za-z0-9_]*$")

RestartPolicy = Literal["never", "on-failure", "always"]


def _check_topics(v: list[str], what: str) -> list[str]:
    for t in v:
        if not _TOPIC.match(t):
            raise ValueError(
                f"{what} topic {t!r} is not a topic: chunks of letters, digits, '_', '-', '.' "
                "separated by '/', no wildcards (e.g. 'slam/state')"
            )
    if len(set(v)) != len(v):
        raise ValueError(f"{what} lists a topic twice: {v}")
    return v


class AgentSpec(Section):
    """One agent of the manifest."""

    enabled: bool = Field(True, description="Start this agent")
    agent_class: str | None = Field(
        None,
        description="'module:Class' implementing the agent instead of the registered one "
        "(plug-ins and tests)",
    )
    inputs: list[str] = Field(default_factory=list, description="Topics the agent reads")
    outputs: list[str] = Field(default_factory=list, description="Topics the agent publishes")
    queryables: list[str] = Field(
        default_factory=list, description="Topics the agent answers queries on"
    )
    listen: list[str] = Field(
        default_factory=list,
        description="Agents with queryables: endpoints of a second Zenoh session of the agent "
        "(a peer that only listens) answering the same queries, so a client connecting here "
        "skips the router: one hop less, and a query flood never passes the router the "
        "pipeline's messages go through. [] = answer through the router only. cans launch "
        "refuses to start when one is already bound on this host; one lost later is a "
        "warning (queries still come through the router)",
    )
    store: Literal["none", "read", "write"] = Field(
        "none",
        description="The agent's access to the map: 'write' (the single writer, published to "
        "shared memory after every step that did work), 'read' (context.store is the latest "
        "published map before every step), or 'none'",
    )
    trigger: Literal["rate", "event"] = Field(
        "event",
        description="'rate': step every 1/rate_hz seconds; 'event': step when an input arrives "
        "(or after idle_s without one)",
    )
    rate_hz: float = Field(10.0, gt=0, le=1000, description="Step rate when trigger='rate', Hz")
    idle_s: float = Field(
        0.1,
        gt=0,
        le=10,
        description="trigger='event': longest wait for input before stepping anyway, s",
    )
    restart: RestartPolicy = Field("on-failure", description="Restart policy")
    max_restarts: int = Field(
        10, ge=0, le=1000, description="Most restarts within restart_window_s before giving up"
    )
    restart_window_s: float = Field(60.0, gt=0, description="Window counted by max_restarts, s")
    backoff_initial_s: float = Field(
        0.05, ge=0, le=60, description="Delay before the first restart in the window, s"
    )
    backoff_max_s: float = Field(
        5.0, ge=0, le=600, description="Longest delay before a restart (doubling stops here), s"
    )
    liveliness_timeout_s: float = Field(
        1.0,
        gt=0,
        le=600,
        description="A running agent whose liveliness token is gone this long is killed, s",
    )
    startup_timeout_s: float = Field(
        120.0,
        gt=0,
        le=600,
        description="Longest time from spawn to the liveliness token (imports and numba "
        "compilation included: 30 s was too short on a loaded machine), s",
    )
    stop_timeout_s: float = Field(
        10.0, gt=0, le=600, description="Longest time from SIGTERM to exit before SIGKILL, s"
    )
    health_period_s: float = Field(
        0.5, gt=0, le=60, description="Period of the agent's HealthMsg on health/<agent>, s"
    )
    drain_s: float = Field(
        0.2,
        ge=0,
        le=60,
        description="On stop: keep stepping while input keeps arriving within this quiet time, s",
    )

    standby: bool = Field(
        True,
        description="Keep a warm spare process (imports done, session open) to restart from, "
        "so a restart skips the interpreter start and the imports",
    )
    nice: int = Field(
        0,
        ge=0,
        le=19,
        description="Niceness of the agent's process and of its session's autogroup, set "
        "once it is up (token declared), so its start and a spare's promotion run at full "
        "priority: 0 = normal; higher gives the CPU to the others when cores are short",
    )
    max_queries_per_s: float = Field(
        500.0,
        gt=0,
        le=1e6,
        description="Agents with queryables: most queries answered per second (token bucket, "
        "bursts of a tenth of a second); the excess gets an immediate 'overloaded' error reply, "
        "so a query flood cannot starve the pipeline, queries/s",
    )

    @property
    def has_spare(self) -> bool:
        """Whether the supervisor keeps a warm spare of this agent (standby and restartable)."""
        return self.standby and self.restart != "never"

    @field_validator("inputs", "outputs", "queryables")
    @classmethod
    def _topics(cls, v: list[str], info) -> list[str]:
        return _check_topics(v, info.field_name)

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: list[str]) -> list[str]:
        return check_endpoints(v)  # the bus's checks: form, no unspecified address

    @field_validator("agent_class")
    @classmethod
    def _cls(cls, v: str | None) -> str | None:
        if v is not None and not _CLASS.match(v):
            raise ValueError(f"agent_class {v!r} is not of the form 'package.module:Class'")
        return v

    @model_validator(mode="after")
    def _backoff(self) -> AgentSpec:
        if self.backoff_initial_s > self.backoff_max_s:
            raise ValueError(
                f"backoff_initial_s {self.backoff_initial_s} > backoff_max_s {self.backoff_max_s}"
            )
        return self


class ZenohEndpoints(Section):
    """Endpoints of the realtime run.

    The supervisor opens a Zenoh *router* session that listens on ``listen`` and connects to
    ``connect`` (another host's supervisor, or a ``zenohd`` router). Every agent process opens a
    *client* session with no listen endpoint that connects to the supervisor's ``listen``
    endpoints, so one port per host is open, and clients such as ``cans query`` connect there.
    """

    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        min_length=1,
        description="Endpoints of the supervisor's router (loopback by default)",
    )
    connect: list[str] = Field(
        default_factory=list, description="Routers the supervisor connects to (other hosts)"
    )

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return check_endpoints(v)  # the bus's checks: form, no unspecified address


def _spec(**kw) -> AgentSpec:
    return AgentSpec(**kw)


def default_agents() -> dict[str, AgentSpec]:
    """The default manifest: the agents and topics of DESIGN.md."""
    return {
        "sensor": _spec(outputs=["sensor/rgbd", "sensor/imu"], idle_s=0.005),
        "imaging": _spec(inputs=["sensor/rgbd"], outputs=["imaging/features"]),
        "match": _spec(
            inputs=["imaging/features", "slam/state"], outputs=["match/matches"], store="read"
        ),
        "slam": _spec(
            inputs=[
                "sensor/imu",
                "sensor/rgbd",
                "imaging/features",
                "match/matches",
                "slam/correction",
            ],
            outputs=["slam/state", "kvdb/buffer"],
        ),
        # loop closure off the frame path (slam.loop_closure; cans run turns it on with it)
        "loop": _spec(
            enabled=False,
            inputs=["slam/state", "imaging/features", "sensor/rgbd"],
            outputs=["slam/correction"],
            store="read",
            nice=10,
        ),
        "dbutil": _spec(
            inputs=["kvdb/buffer", "slam/state"], trigger="rate", rate_hz=10.0, store="write"
        ),
        "planner": _spec(
            inputs=["slam/state", "planning/goal"],
            outputs=["planning/trajectory"],
            trigger="rate",
            rate_hz=2.0,
            store="read",
        ),
        # off by default: the realtime process has no way yet to be given the mission file
        # (lockstep: cans run --mission FILE); docs/mission.md
        "mission": _spec(
            inputs=["slam/state", "planning/trajectory", "sensor/rgbd"],
            outputs=["planning/goal", "mission/status"],
            trigger="rate",
            rate_hz=2.0,
            store="read",
            enabled=False,
        ),
        # nice 19: range queries come from outside the pipeline and get the CPU it leaves
        # (the flood figures are in docs/decisions.md and docs/realtime.md)
        "query": _spec(
            queryables=["kvdb/query"],
            listen=[DEFAULT_QUERY_ENDPOINT],
            nice=19,
            idle_s=1.0,
            store="read",
        ),
        # the rerun viewer (optional extra 'viz'): off unless asked for (cans run --viz ...)
        "viz": _spec(
            enabled=False,
            inputs=["sensor/rgbd", "slam/state", "imaging/features", "planning/trajectory"],
            trigger="rate",
            rate_hz=2.0,
            store="read",
            nice=10,
        ),
    }


class VizSettings(Section):
    """The viz agent's recording (``launch.agents.viz``; extra ``viz``)."""

    target: str = Field(
        "save:viz.rrd",
        description="spawn (a local viewer), save:FILE.rrd (relative: in the run folder) or "
        "connect[:HOST:PORT] (a running viewer's gRPC port, default 127.0.0.1:9876)",
    )
    image_every: int = Field(
        1, ge=1, le=1000, description="Log the images of every n-th step of the agent"
    )
    image_scale: float = Field(
        0.5, gt=0, le=1, description="Scale of the logged images (decimation), 0..1"
    )


class LaunchConfig(Section):
    """The launch manifest of ``cans launch`` and ``cans run --mode realtime``."""

    agents: dict[str, AgentSpec] = Field(
        default_factory=default_agents, description="Agents by name (registry names)"
    )
    zenoh: ZenohEndpoints = Field(default_factory=ZenohEndpoints)
    viz: VizSettings = Field(default_factory=VizSettings)
    external_inputs: list[str] = Field(
        # slam/correction: the loop agent's when it runs, else nobody's (the slam agent then
        # passes on the identity) or an outside system's (a pose fix)
        default_factory=lambda: ["planning/goal", "slam/correction"],
        description="Topics produced outside the run (clients), exempt from the producer check",
    )
    stop_order: list[str] = Field(
        default_factory=lambda: ["sensor", "imaging", "match", "slam", "loop", "dbutil"],
        description="Agents stopped one after the other (each drained and exited before the "
        "next); the others stop together afterwards",
    )
    finish_agent: str | None = Field(
        "sensor",
        description="The run ends (ordered stop) when this agent reports the health state "
        "'finished' (the end of a recorded source)",
    )
    kill_timeout_s: float = Field(
        5.0, gt=0, le=600, description="Wait after SIGKILL for stragglers to be reaped, s"
    )
    sensor_ready_timeout_s: float = Field(
        60.0,
        ge=0,
        le=600,
        description="A sensor replaying a recording waits before its first frame until the "
        "enabled agents downstream of its outputs (sensor/rgbd consumers, and theirs) have "
        "declared their liveliness tokens (set up and warmed up), at most this long, then "
        "starts anyway with a warning; 0: no wait. Live devices never wait, s",
    )
    sensor_flow_topic: str | None = Field(
        "imaging/features",
        description="Flow control of a replayed recording: the sensor publishes a frame only "
        "while fewer than sensor_max_in_flight of its frames are still without a message on "
        "this topic for them (a message carrying their frame_index or a later one). A frame "
        "that comes due meanwhile is skipped without being decoded (--rate 1) or waits "
        "(--rate max: every frame, as fast as the pipeline takes them). Off when no enabled "
        "agent publishes the topic, for live devices, and with null",
    )
    sensor_max_in_flight: int = Field(
        2,
        ge=1,
        le=64,
        description="Frames published and not yet answered on sensor_flow_topic at most (2: one "
        "being processed and the next one waiting, so the consumer never waits for a decode)",
    )
    sensor_flow_timeout_s: float = Field(
        1.0,
        gt=0,
        le=600,
        description="With no answer on sensor_flow_topic for this long, the sensor publishes "
        "anyway (the consumer is restarting or gone) and counts it (flow_timeouts), s",
    )

    @field_validator("sensor_flow_topic")
    @classmethod
    def _flow_topic(cls, v: str | None) -> str | None:
        return v if v is None else _check_topics([v], "sensor_flow_topic")[0]

    @field_validator("agents")
    @classmethod
    def _names(cls, v: dict[str, AgentSpec]) -> dict[str, AgentSpec]:
        for name in v:
            if not _NAME.match(name) or len(name) > 64:
                raise ValueError(
                    f"agent name {name!r} is not valid: 1-64 letters, digits, '_' or '-'"
                )
        return v

    @field_validator("external_inputs")
    @classmethod
    def _ext(cls, v: list[str]) -> list[str]:
        return _check_topics(v, "external_inputs")

    @model_validator(mode="after")
    def _known(self) -> LaunchConfig:
        for what, names in (
            ("stop_order", self.stop_order),
            ("finish_agent", [] if self.finish_agent is None else [self.finish_agent]),
        ):
            unknown = [n for n in names if n not in self.agents]
            if unknown:
                raise ValueError(
                    f"{what} names agents not in the manifest: {unknown} "
                    f"(agents: {sorted(self.agents)})"
                )
        writers = [n for n, s in self.agents.items() if s.enabled and s.store == "write"]
        if len(writers) > 1:
            raise ValueError(f"more than one agent writes the store: {writers}")
        if len(set(self.stop_order)) != len(self.stop_order):
            raise ValueError(f"stop_order lists an agent twice: {self.stop_order}")
        taken = {e: "launch.zenoh.listen" for e in self.zenoh.listen}
        for n, s in self.enabled().items():
            if s.listen and not s.queryables:
                raise ValueError(
                    f"agents.{n}.listen {s.listen}: the agent has no queryables to answer there"
                )
            for e in s.listen:
                if e in taken:
                    raise ValueError(f"agents.{n}.listen: {e!r} is already {taken[e]}'s")
                taken[e] = f"agents.{n}.listen"
        return self

    def query_endpoints(self, topic: str = "kvdb/query") -> list[str]:
        """The own endpoints of the enabled agents answering ``topic`` (``listen``), for
        clients that query directly instead of through the router."""
        return [e for s in self.enabled().values() if topic in s.queryables for e in s.listen]

    def store_writer(self) -> str | None:
        """The enabled agent with ``store = "write"`` (the shared store's owner), or None."""
        return next((n for n, s in self.enabled().items() if s.store == "write"), None)

    def enabled(self) -> dict[str, AgentSpec]:
        """The agents that run, in manifest order."""
        return {n: s for n, s in self.agents.items() if s.enabled}
