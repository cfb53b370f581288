"""Stage parameters: defaults from ``configs/defaults.toml``, overrides from ``--set``.

``--set stage.param=value`` parses ``value`` as JSON when it can (numbers, booleans,
lists) and as a string otherwise; pydantic then checks type and range. An unknown stage or
parameter is an error naming it, never a silent default.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from relight.pipeline.stage import StageParams, StageSpec

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "defaults.toml"


class ParamError(ValueError):
    """An unknown or invalid stage parameter."""


def parse_overrides(items: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``["patches.target_size_m=0.2"]`` -> ``{"patches": {"target_size_m": 0.2}}``."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        stage_name, dot, param = key.strip().partition(".")
        if not sep or not dot or not stage_name or not param:
            raise ParamError(f"--set {item!r}: expected STAGE.PARAM=VALUE")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.setdefault(stage_name, {})[param] = value
    return out


def load_config(path: Path | None = None) -> dict[str, dict[str, Any]]:
    """Stage parameter defaults from a TOML file with one table per stage."""
    path = path or DEFAULT_CONFIG
    if not path.is_file():
        return {}
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(f"{path}: {exc}") from None
    return {k: dict(v) for k, v in data.items() if isinstance(v, dict)}


def merge(*layers: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for stage_name, values in layer.items():
            out.setdefault(stage_name, {}).update(values)
    return out


def resolve_params(
    specs: Mapping[str, StageSpec], values: Mapping[str, Mapping[str, Any]]
) -> dict[str, StageParams]:
    """Validated parameters for every stage; raises ParamError naming the key."""
    unknown = sorted(set(values) - set(specs))
    if unknown:
        raise ParamError(f"unknown stage(s) {unknown}; stages are {sorted(specs)}")
    out = {}
    for name, spec in specs.items():
        given = dict(values.get(name, {}))
        extra = sorted(set(given) - set(spec.params.model_fields))
        if extra:
            fields = sorted(spec.params.model_fields)
            raise ParamError(f"stage {name!r} has no parameter(s) {extra}; it has {fields}")
        try:
            out[name] = spec.params(**given)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"])
            raise ParamError(f"{name}.{loc}: {first['msg']} (got {first.get('input')!r})") from None
    return out


def stage_params(
    specs: Mapping[str, StageSpec],
    overrides: Mapping[str, Mapping[str, Any]],
    config: Path | None = None,
) -> dict[str, StageParams]:
    """Every stage's parameters: the config file's defaults (for the stages present) under
    the overrides; an unknown stage or parameter in the overrides is an error."""
    defaults = {k: v for k, v in load_config(config).items() if k in specs}
    return resolve_params(specs, merge(defaults, overrides))


def describe_params(specs: Mapping[str, StageSpec]) -> list[dict[str, Any]]:
    """Every stage parameter with type, default, range and help (for /v1/options)."""
    rows = []
    for name, spec in sorted(specs.items()):
        schema = spec.params.model_json_schema()
        for field_name, prop in schema.get("properties", {}).items():
            rows.append(
                {
                    "stage": name,
                    "name": field_name,
                    "type": prop.get("type", "any"),
                    "default": prop.get("default"),
                    "minimum": prop.get("minimum", prop.get("exclusiveMinimum")),
                    "maximum": prop.get("maximum", prop.get("exclusiveMaximum")),
                    "enum": prop.get("enum"),
                    "help": prop.get("description", ""),
                }
            )
    return rows
