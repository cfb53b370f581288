"""Stage parameters: declared once, as the fields of each stage's params model (type,
default, range, description); a run's overrides come from ``--set`` or the API.

``--set stage.param=value`` parses ``value`` as JSON when it can (numbers, booleans,
lists) and as a string otherwise; pydantic then checks type and range. An unknown stage or
parameter is an error that lists the valid ones, never a silent default.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

from relight.pipeline.stage import StageParams, StageSpec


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


def merge(*layers: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Override layers merged per stage, later layers winning key by key."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for stage_name, values in layer.items():
            out.setdefault(stage_name, {}).update(values)
    return out


def _unknown_keys(spec: StageSpec, given: Mapping[str, Any]) -> str | None:
    """The error for keys that are not fields of the stage's params model, or None."""
    extra = sorted(set(given) - set(spec.params.model_fields))
    if not extra:
        return None
    fields = sorted(spec.params.model_fields)
    valid = f"its parameters are {fields}" if fields else "it has no parameters"
    return f"stage {spec.name!r} has no parameter(s) {extra}; {valid}"


def resolve_params(
    specs: Mapping[str, StageSpec], values: Mapping[str, Mapping[str, Any]]
) -> dict[str, StageParams]:
    """Validated parameters for every stage: its model's defaults under ``values``.
    Raises ParamError naming the key (and listing the valid stages or parameters)."""
    unknown = sorted(set(values) - set(specs))
    if unknown:
        raise ParamError(f"unknown stage(s) {unknown}; stages are {sorted(specs)}")
    out = {}
    for name, spec in specs.items():
        given = dict(values.get(name, {}))
        problem = _unknown_keys(spec, given)
        if problem:
            raise ParamError(problem)
        try:
            out[name] = spec.params(**given)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"])
            raise ParamError(f"{name}.{loc}: {first['msg']} (got {first.get('input')!r})") from None
    return out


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
