"""Checks of the launch manifest that need the agents package: registered names, topics, schemas.

:class:`cans.config.launch.LaunchConfig` checks the form of the manifest; this module checks its
meaning against the registry (:mod:`cans.agents.runtime.registry`) and the topic table
(:data:`cans.agents.runtime.messages.TOPIC_MESSAGES`), like the dataflow validator of dora-rs:

- every enabled agent is registered (or names an ``agent_class``) and its class imports;
- every topic is a known topic (``health/<agent>`` included), used the right way (``kvdb/query``
  is answered by a queryable, the others are published and subscribed);
- every input of an enabled agent has an enabled producer, or is listed in ``external_inputs``;
- the schemas match: each topic carries one message class of the current schema version, and
  the topics an agent class declares (its ``inputs`` / ``outputs`` class attributes) cover the
  manifest's.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from cans.config.errors import ConfigError
from cans.config.launch import AgentSpec, LaunchConfig

__all__ = ["ManifestReport", "check_manifest", "resolve_agent_class", "validate_manifest"]

#: Topics answered by queryables rather than published.
QUERY_TOPICS = frozenset({"kvdb/query"})


@dataclass
class ManifestReport:
    """The outcome of :func:`check_manifest`: ``errors`` make the manifest invalid."""

    errors: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when there is no error."""
        return not self.errors


def resolve_agent_class(name: str, spec: AgentSpec) -> type:
    """The class implementing agent ``name``: ``spec.agent_class`` or the registered one.

    Raises
    ------
    ConfigError
        Unknown agent name, or a class that cannot be imported.
    """
    from cans.agents.runtime.registry import AGENTS

    target = spec.agent_class or AGENTS.get(name)
    if target is None:
        raise ConfigError(
            f"unknown agent {name!r}: not registered (known agents: {sorted(AGENTS)}) and no "
            "agent_class given"
        )
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"agent {name!r}: cannot import {module_name!r} ({exc})") from None
    cls = getattr(module, cls_name, None)
    if not isinstance(cls, type):
        raise ConfigError(f"agent {name!r}: {module_name!r} has no class {cls_name!r}")
    return cls


def _topic_class(topic: str) -> type | None:
    from cans.agents.runtime.messages import TOPIC_MESSAGES, HealthMsg

    if topic.startswith("health/") and topic.count("/") == 1:
        return HealthMsg
    return TOPIC_MESSAGES.get(topic)


def check_manifest(launch: LaunchConfig, *, import_classes: bool = True) -> ManifestReport:
    """Check the manifest's meaning; return every problem found (see the module notes).

    Parameters
    ----------
    launch : LaunchConfig
        The ``[launch]`` section.
    import_classes : bool
        Import each enabled agent's class and compare its declared topics.
    """
    from cans.agents.runtime.messages import MESSAGE_TYPES, TOPIC_MESSAGES
    from cans.agents.runtime.registry import AGENTS

    if not isinstance(launch, LaunchConfig):
        raise ConfigError(f"expected a LaunchConfig, got {type(launch).__name__}")
    rep = ManifestReport()
    enabled = launch.enabled()
    if not enabled:
        rep.errors.append("no agent is enabled")
    known_topics = sorted(TOPIC_MESSAGES) + ["health/<agent>"]

    def check_topic(topic: str, where: str) -> bool:
        if _topic_class(topic) is None:
            rep.errors.append(f"{where}: unknown topic {topic!r} (known: {known_topics})")
            return False
        return True

    producers: dict[str, list[str]] = {}
    for name, spec in launch.agents.items():
        if name not in AGENTS and spec.agent_class is None:
            rep.errors.append(
                f"unknown agent {name!r}: not registered (registered: {sorted(AGENTS)}) and "
                "no agent_class = 'module:Class' given"
            )
        for t in spec.inputs + spec.outputs:
            if check_topic(t, f"agent {name!r}") and t in QUERY_TOPICS:
                rep.errors.append(
                    f"agent {name!r}: {t!r} is answered by a queryable; list it under "
                    "queryables, not inputs or outputs"
                )
        for t in spec.queryables:
            if check_topic(t, f"agent {name!r} queryables") and t not in QUERY_TOPICS:
                rep.errors.append(
                    f"agent {name!r}: {t!r} is a pub/sub topic, not a queryable "
                    f"(queryable topics: {sorted(QUERY_TOPICS)})"
                )
        if spec.enabled:
            for t in spec.outputs:
                producers.setdefault(t, []).append(name)
    for t in launch.external_inputs:
        check_topic(t, "external_inputs")
    for name, spec in enabled.items():
        for t in spec.inputs:
            if _topic_class(t) is None or t in QUERY_TOPICS:
                continue
            if t not in producers and t not in launch.external_inputs:
                rep.errors.append(
                    f"agent {name!r}: input {t!r} has no producer (no enabled agent lists it in "
                    "outputs, and it is not in external_inputs)"
                )
    # schemas: one current message class per topic
    for t in sorted({t for s in enabled.values() for t in s.inputs + s.outputs + s.queryables}):
        cls = _topic_class(t)
        if cls is None:
            continue
        if MESSAGE_TYPES.get(cls.KIND) is not cls:
            rep.errors.append(f"topic {t!r}: message class {cls.__name__} is not registered")
        version = cls.model_fields["schema_version"].default
        if version != cls.VERSION:  # each kind has its own version (docs/wire-format.md)
            rep.errors.append(
                f"topic {t!r}: {cls.__name__} has schema_version {version}, the bus carries "
                f"{cls.KIND} version {cls.VERSION}"
            )
    if import_classes:
        for name, spec in enabled.items():
            try:
                cls = resolve_agent_class(name, spec)
            except ConfigError as exc:
                if name in AGENTS or spec.agent_class is not None:
                    rep.errors.append(str(exc))
                continue
            for what in ("inputs", "outputs"):
                declared = {str(t) for t in getattr(cls, what, ()) or ()}
                if not declared:
                    continue
                extra = [t for t in getattr(spec, what) if t not in declared]
                if extra:
                    rep.errors.append(
                        f"agent {name!r}: the manifest's {what} {extra} are not among the "
                        f"{what} {cls.__name__} declares {sorted(declared)}"
                    )
    if rep.ok:
        rep.notes.append(
            f"{len(enabled)} agents enabled ({', '.join(enabled)}); "
            f"{len(producers)} topics produced; external inputs {launch.external_inputs}"
        )
    return rep


def validate_manifest(launch: LaunchConfig, *, import_classes: bool = True) -> None:
    """Raise :class:`ConfigError` listing every problem :func:`check_manifest` finds."""
    rep = check_manifest(launch, import_classes=import_classes)
    if not rep.ok:
        raise ConfigError("invalid launch manifest: " + "; ".join(rep.errors))
