"""Agent names and the classes that implement them (used by both runtimes and the manifest)."""

from __future__ import annotations

import importlib

from cans.config.errors import ConfigError

__all__ = ["AGENTS", "agent_class"]

#: Agent name -> "module:Class" (imported on demand).
AGENTS: dict[str, str] = {
    "sensor": "cans.agents.nodes.sensor:SensorAgent",
    "imaging": "cans.agents.nodes.imaging:ImagingAgent",
    "match": "cans.agents.nodes.match:MatchAgent",
    "slam": "cans.agents.nodes.slam:SlamAgent",
    "loop": "cans.agents.nodes.loop:LoopAgent",
    "dbutil": "cans.agents.nodes.dbutil:DbUtilAgent",
    "planner": "cans.agents.nodes.planner:PlannerAgent",
    "query": "cans.agents.nodes.query:QueryAgent",
    "mission": "cans.agents.nodes.mission:MissionAgent",
    "viz": "cans.agents.nodes.viz:VizAgent",
}


def agent_class(name: str) -> type:
    """The agent class registered as ``name``; :class:`ConfigError` for an unknown name."""
    target = AGENTS.get(name)
    if target is None:
        raise ConfigError(f"unknown agent {name!r}; known agents: {sorted(AGENTS)}")
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)
