"""The root configuration and its layering.

Layers, later ones winning: the defaults (thesis Table V.1) → a TOML file (``--config F``) →
``CANS_*`` environment variables (``CANS_IMAGING__SEGMENTATION__K=2``, sections joined by a
double underscore) → ``--set section.key=value`` overrides. Every layer is validated against the
same strict models: an unknown key or an out-of-range value raises :class:`ConfigError` naming the
key, the value given and what is allowed.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import Field, ValidationError, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from cans.config.bus import BusConfig
from cans.config.errors import ConfigError
from cans.config.imaging import ImagingConfig
from cans.config.kvdb import KvdbConfig
from cans.config.launch import LaunchConfig
from cans.config.planning import PlanningConfig
from cans.config.slam import SlamConfig

__all__ = ["CansConfig", "config_schema", "config_to_toml", "load_config"]

ENV_PREFIX = "CANS_"
ENV_DELIMITER = "__"


class CansConfig(BaseSettings):
    """Every tunable of CANS, grouped by package."""

    model_config = SettingsConfigDict(extra="forbid", frozen=True, validate_default=True)

    seed: int = Field(0, ge=0, description="Seed of every random generator of a run")
    imaging: ImagingConfig = Field(default_factory=ImagingConfig)
    kvdb: KvdbConfig = Field(default_factory=KvdbConfig)
    slam: SlamConfig = Field(default_factory=SlamConfig)
    planning: PlanningConfig = Field(default_factory=PlanningConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    launch: LaunchConfig = Field(default_factory=LaunchConfig)

    @model_validator(mode="after")
    def _gis_metrics_in_store_are_computed(self) -> CansConfig:
        # a GIS metric the store keeps but imaging does not compute would be NaN in every
        # feature, and the buffer drops rows with a NaN: the map would stay empty
        from cans.config.imaging import CHANNEL_NAMES

        gis = set(CHANNEL_NAMES[9:])
        missing = [m for m in self.kvdb.metrics if m in gis and m not in self.imaging.gis_metrics]
        if missing:
            raise ValueError(
                f"kvdb.metrics holds GIS metrics {missing} that imaging.gis_metrics "
                f"{list(self.imaging.gis_metrics)} does not compute; add them there or remove "
                "them from kvdb.metrics"
            )
        return self

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, *args, **kwargs):
        # Layering is done explicitly by load_config so that every layer is checked for
        # unknown keys; the model itself only validates what it is given.
        return (init_settings,)


def _deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def _parse_scalar(text: str) -> Any:
    """Parse a value the way TOML would (numbers, booleans, arrays, strings); bare words are strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _nest(keys: list[str], value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {keys[-1]: value}
    for k in reversed(keys[:-1]):
        out = {k: out}
    return out


def _format_validation(exc: ValidationError, layer: str) -> str:
    lines = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(root)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        given = err.get("input")
        given_txt = "" if isinstance(given, dict) else f" (got {given!r})"
        lines.append(f"{key}: {msg}{given_txt}")
    return f"invalid configuration from {layer}: " + "; ".join(lines)


def _check_layer(data: dict[str, Any], layer: str) -> None:
    try:
        CansConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation(exc, layer)) from None


def _resolve_env_keys(keys: list[str]) -> list[str]:
    """Map environment-variable segments (any case) onto field names and dict keys."""
    out: list[str] = []
    node: Any = CansConfig()
    for key in keys:
        if hasattr(type(node), "model_fields"):
            names = list(type(node).model_fields)
        elif isinstance(node, Mapping):
            names = list(node)
        else:
            names = []
        match = [n for n in names if n.lower() == key.lower()]
        name = match[0] if len(match) == 1 else key
        out.append(name)
        if isinstance(node, Mapping):
            node = node.get(name)
        else:
            node = getattr(node, name, None)
    return out


def _env_layer(env: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, raw in sorted(env.items()):
        if not name.startswith(ENV_PREFIX):
            continue
        keys = [k for k in name[len(ENV_PREFIX) :].split(ENV_DELIMITER) if k]
        if not keys:
            continue
        keys = _resolve_env_keys(keys)
        out = _deep_merge(out, _nest(keys, _parse_scalar(raw)))
    return out


def _set_layer(overrides: Iterable[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        keys = [k.strip() for k in key.split(".")]
        if not all(keys):
            raise ConfigError(f"--set {item!r}: empty key in {key!r}")
        out = _deep_merge(out, _nest(keys, _parse_scalar(raw.strip())))
    return out


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: Iterable[str] = (),
    env: Mapping[str, str] | None = None,
) -> CansConfig:
    """Build the effective configuration from defaults, a TOML file, the environment and overrides.

    Parameters
    ----------
    path : path-like, optional
        A TOML file whose tables mirror :class:`CansConfig` (``[imaging.segmentation]`` …).
    overrides : iterable of str
        ``section.key=value`` strings; values are parsed as TOML literals (``3``, ``true``,
        ``[1, 2]``, ``"text"``) and bare words as strings.
    env : mapping, optional
        Environment to read ``CANS_*`` variables from (default ``os.environ``).

    Returns
    -------
    CansConfig
        The validated, immutable configuration.

    Raises
    ------
    ConfigError
        For an unreadable TOML file, an unknown key or an out-of-range value, naming the layer,
        the key and the value.
    """
    data: dict[str, Any] = CansConfig().model_dump()
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"config file {str(p)!r}: cannot read ({exc.strerror})") from None
        try:
            file_data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {str(p)!r}: not valid TOML ({exc})") from None
        _check_layer(_deep_merge(data, file_data), f"file {str(p)!r}")
        data = _deep_merge(data, file_data)
    env_data = _env_layer(os.environ if env is None else env)
    if env_data:
        _check_layer(_deep_merge(data, env_data), "environment (CANS_*)")
        data = _deep_merge(data, env_data)
    set_data = _set_layer(overrides)
    if set_data:
        data = _deep_merge(data, set_data)
        _check_layer(data, "--set")
    try:
        return CansConfig.model_validate(data)
    except ValidationError as exc:  # pragma: no cover - every layer was checked above
        raise ConfigError(_format_validation(exc, "the merged layers")) from None


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


def config_to_toml(config: CansConfig) -> str:
    """Return ``config`` as TOML text that :func:`load_config` reads back to an equal config."""
    return tomli_w.dumps(_drop_none(config.model_dump(mode="json")))


def config_schema() -> str:
    """Return the JSON schema of :class:`CansConfig` (indented JSON text)."""
    return json.dumps(CansConfig.model_json_schema(), indent=2, sort_keys=True)
