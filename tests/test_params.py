"""Parameters declared once (issue 12): every field of every stage's params model is part
of the stage's cache key, and a ``--set`` key no stage declares is an error that lists the
valid ones.

The values are derived from each field's type (Literal choices, booleans, numbers, unions,
tuples, enums, nested models) and checked by the model itself (its ranges), so a field
added to any stage is covered without listing it here.
"""

from __future__ import annotations

import enum
import json
import types
from collections.abc import Iterator
from typing import Any, Literal, Union, get_args, get_origin

import pytest
from pydantic import BaseModel, ValidationError

from relight.pipeline.executor import plugin_stages
from relight.pipeline.params import ParamError, parse_overrides, resolve_params
from relight.pipeline.runner import cache_key
from relight.pipeline.stage import StageSpec
from relight.service.cli import main

PLUGINS = ("relight.dag",)
SPECS = plugin_stages(PLUGINS)
FIELDS = [
    (stage_name, field_name)
    for stage_name, spec in sorted(SPECS.items())
    for field_name in spec.params.model_fields
]


def _bounds(metadata: list[Any]) -> tuple[float | None, float | None]:
    """The field's declared range (``ge``/``gt``, ``le``/``lt``), open ends None."""
    low = high = None
    for item in metadata:
        for name in ("ge", "gt"):
            if getattr(item, name, None) is not None:
                low = getattr(item, name)
        for name in ("le", "lt"):
            if getattr(item, name, None) is not None:
                high = getattr(item, name)
    return low, high


def _numbers(kind: type, default: Any, metadata: list[Any]) -> Iterator[Any]:
    """Numbers near the default, then inside the declared range, then small ones."""
    base = default if isinstance(default, int | float) and not isinstance(default, bool) else 1
    low, high = _bounds(metadata)
    near = (base + 1, base - 1, base * 2, base / 2, base * 1.25, base * 0.8, base + 0.5)
    inside = [v for v in (low, high) if v is not None]
    if low is not None and high is not None:
        inside += [(low + high) / 2, low + (high - low) / 4]
    if low is not None:
        inside += [low + 1, low * 2, low * 1.5]
    if high is not None:
        inside += [high - 1, high / 2, high * 0.75]
    for value in (*near, *inside, 1, 2, 0.5, 0.1, 0):
        yield int(value) if kind is int else float(value)


def candidates(annotation: Any, default: Any, metadata: list[Any] | None = None) -> Iterator[Any]:
    """Values of type ``annotation`` other than ``default`` (not all valid for the field);
    ``metadata`` holds the field's constraints (its range)."""
    metadata = metadata or []
    origin, args = get_origin(annotation), get_args(annotation)
    if origin is Literal:
        yield from (a for a in args if a != default)
    elif origin in (Union, types.UnionType):
        for arm in args:
            if arm is type(None):
                if default is not None:
                    yield None
            else:
                yield from candidates(arm, default, metadata)
    elif annotation is bool:
        yield not default
    elif annotation in (int, float):
        yield from _numbers(annotation, default, metadata)
    elif annotation is str:
        yield from (f"{default}x", "a")
    elif isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        yield from (m for m in annotation if m != default)
    elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
        yield from _model_candidates(annotation, default)
    elif origin in (tuple, list) and isinstance(default, tuple | list) and default:
        yield from _sequence_candidates(args, default)


def _sequence_candidates(args: tuple[Any, ...], default: tuple | list) -> Iterator[Any]:
    """The default with one item changed (``tuple[float, ...]``, ``tuple[int, str]``...)."""
    for i, item in enumerate(default):
        item_type = args[0] if len(args) == 1 or args[-1] is Ellipsis else args[i]
        for value in candidates(item_type, item):
            yield [*default[:i], value, *default[i + 1 :]]


def _model_candidates(model: type[BaseModel], default: Any) -> Iterator[Any]:
    """A nested model's default with one of its fields changed."""
    base = default.model_dump() if isinstance(default, BaseModel) else {}
    for name, info in model.model_fields.items():
        for value in candidates(info.annotation, base.get(name, info.default), info.metadata):
            yield {**base, name: value}


def other_valid_value(spec: StageSpec, field_name: str) -> Any:
    """A JSON value for ``field_name`` that the params model accepts and that changes it."""
    info = spec.params.model_fields[field_name]
    default = spec.params()
    for value in candidates(info.annotation, getattr(default, field_name), info.metadata):
        value = json.loads(json.dumps(value, default=str))  # as --set would give it
        try:
            changed = spec.params(**{field_name: value})
        except ValidationError:
            continue
        if changed.model_dump(mode="json") != default.model_dump(mode="json"):
            return value
    raise AssertionError(
        f"{spec.name}.{field_name} ({info.annotation}): no other valid value derived; "
        "teach tests/test_params.py:candidates this type"
    )


def stage_key(spec: StageSpec, overrides: dict[str, dict[str, Any]]) -> str:
    """The stage's cache key with these overrides and fixed inputs and library versions."""
    params = resolve_params(SPECS, overrides)[spec.name]
    inputs = {local: f"{i:064x}" for i, local in enumerate(sorted(spec.all_inputs))}
    return cache_key(spec, params, inputs, {lib: "1.0" for lib in spec.libraries})


def test_every_stage_is_found_and_has_defaults_for_every_field():
    assert len(SPECS) >= 13 and len(FIELDS) >= len(SPECS)
    resolved = resolve_params(SPECS, {})
    assert set(resolved) == set(SPECS)


@pytest.mark.parametrize(("stage_name", "field_name"), FIELDS, ids=[".".join(f) for f in FIELDS])
def test_changing_any_declared_parameter_changes_the_stage_key(stage_name, field_name):
    spec = SPECS[stage_name]
    value = other_valid_value(spec, field_name)
    overrides = parse_overrides([f"{stage_name}.{field_name}={json.dumps(value)}"])
    assert stage_key(spec, overrides) != stage_key(spec, {}), (
        f"{stage_name}.{field_name}={value!r} does not change the cache key"
    )
    assert stage_key(spec, {}) == stage_key(spec, {})


def test_an_undeclared_key_is_rejected_and_the_valid_ones_listed(capsys):
    for stage_name, spec in sorted(SPECS.items()):
        code = main(["plan", "no-such-bundle", "--set", f"{stage_name}.not_declared=1"])
        err = capsys.readouterr().err
        assert code == 2, err
        assert "not_declared" in err and stage_name in err
        assert all(name in err for name in spec.params.model_fields), err
    code = main(["run", "no-such-bundle", "--out", "x", "--set", "no_such_stage.x=1"])
    err = capsys.readouterr().err
    assert code == 2 and "no_such_stage" in err
    assert all(name in err for name in SPECS), err


def test_resolve_rejects_unknown_stages_keys_and_values():
    with pytest.raises(ParamError, match="stages are"):
        resolve_params(SPECS, {"no_such_stage": {}})
    name, field_name = FIELDS[0]
    with pytest.raises(ParamError, match=f"{field_name}"):
        resolve_params(SPECS, {name: {"not_declared": 1}})
    with pytest.raises(ParamError, match=f"{name}.{field_name}"):
        resolve_params(SPECS, {name: {field_name: {"not": "a value"}}})
    with pytest.raises(ParamError, match="STAGE.PARAM=VALUE"):
        parse_overrides(["no_dot=1"])


@pytest.mark.parametrize(
    ("stage_name", "options_path", "renamed"),
    [
        ("light_position", "relight.light.refine:RefineOptions", {}),
        (
            "inverse_radiosity",
            "relight.inverse.definitions:InverseOptions",
            {"joint": "joint_refinement"},
        ),
        (
            "insert_objects",
            "relight.insertion.request:InsertionSettings",
            # per render, from the request; the ray offset from the Pixel Data Array
            {"shadow_rays": None, "supersample": None, "ray_offset_m": None},
        ),
    ],
)
def test_science_option_defaults_are_the_declared_parameters(stage_name, options_path, renamed):
    """The science's option dataclasses are what the stage passes on: every field of them is a
    declared parameter of the stage with the same default (so the cache key sees it), or
    (``None`` in ``renamed``) a value of the stage's input."""
    import dataclasses
    import importlib

    module_name, _, class_name = options_path.partition(":")
    options = getattr(importlib.import_module(module_name), class_name)
    declared = SPECS[stage_name].params.model_fields
    for field in dataclasses.fields(options):
        name = renamed.get(field.name, field.name)
        if name is None:
            continue
        assert name in declared, f"{class_name}.{field.name} is not a parameter of {stage_name}"
        assert declared[name].default == field.default, f"{stage_name}.{name}"
