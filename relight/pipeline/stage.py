"""Stage declarations: what a stage is, what it reads and writes, and when a scene needs it.

A stage is a pure function from input artifacts to output artifacts. Every artifact is a
*tree*: an immutable directory of files in the content-addressed store (a single-file
artifact is a tree with one file). A stage body receives a :class:`StageContext` that
gives read-only paths of its inputs and fresh directories for its outputs; it never
touches the store itself, so a crash inside a body can never leave a half-written
artifact that a later run trusts.

Declaring a stage::

    class PatchParams(StageParams):
        target_size_m: float = Field(0.25, gt=0, description="patch edge length, metres")

    @stage(
        name="patches",
        version="1",                       # bump by hand, with a reason, when outputs change
        inputs={"geometry": "geometry"},    # local name -> artifact name
        outputs=("patches",),
        params=PatchParams,
        libraries=("numpy", "trimesh"),
    )
    def patches(ctx: StageContext) -> None:
        mesh_dir = ctx.input("geometry")            # Path to the input tree
        out = ctx.output("patches")                 # Path to an empty directory to fill
        ctx.figures["patch_count"] = 123
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict


class StageParams(BaseModel):
    """Base of every stage's parameters: frozen, unknown keys are an error, and so are NaN
    and infinities (a non-finite parameter fails a stage later, far from its cause)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class NoParams(StageParams):
    """For stages without parameters."""


@dataclasses.dataclass(frozen=True)
class SceneFacts:
    """What the planner knows about a scene before running anything.

    ``provided`` is the set of artifact names the bundle itself supplies
    (e.g. ``"hdr"`` when every view has an HDR photograph).
    ``manifest`` is the validated manifest as plain JSON data.
    """

    provided: frozenset[str]
    manifest: Mapping[str, Any]


NeedRule = Callable[[SceneFacts], str | None]
"""Returns None when the scene needs the stage, else the reason it is skipped."""


def always_needed(_: SceneFacts) -> str | None:
    return None


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """A declared stage. ``inputs`` maps the body's local names to artifact names;
    ``optional_inputs`` are given to the body only when some producer makes them."""

    name: str
    version: str
    inputs: Mapping[str, str]
    outputs: tuple[str, ...]
    params: type[StageParams]
    body: Callable[[StageContext], None]
    needed: NeedRule = always_needed
    optional_inputs: Mapping[str, str] = dataclasses.field(default_factory=dict)
    libraries: tuple[str, ...] = ()
    exports: Mapping[str, str] = dataclasses.field(default_factory=dict)
    """Files copied into a run's output directory: ``"artifact/file" -> "relative/out/path"``
    (a trailing ``/`` on both sides copies a whole tree)."""
    description: str = ""

    @property
    def all_inputs(self) -> dict[str, str]:
        return {**self.inputs, **self.optional_inputs}


class StageContext:
    """What a stage body sees: input trees (read-only), output directories, parameters,
    a place for figures (small JSON-able numbers that go into the report), and progress."""

    def __init__(
        self,
        spec: StageSpec,
        params: StageParams,
        input_paths: Mapping[str, Path],
        output_paths: Mapping[str, Path],
        progress: Callable[[float, str], None] | None = None,
    ) -> None:
        self.spec = spec
        self.params = params
        self._inputs = dict(input_paths)
        self._outputs = dict(output_paths)
        self._progress = progress
        self.figures: dict[str, Any] = {}

    def input(self, local_name: str) -> Path:
        """Directory of input tree ``local_name`` (KeyError if an optional input is absent)."""
        if local_name not in self._inputs:
            raise KeyError(f"stage {self.spec.name!r} has no input {local_name!r}")
        return self._inputs[local_name]

    def has_input(self, local_name: str) -> bool:
        return local_name in self._inputs

    def output(self, artifact_name: str) -> Path:
        """Empty directory to write output artifact ``artifact_name`` into."""
        if artifact_name not in self._outputs:
            raise KeyError(f"stage {self.spec.name!r} declares no output {artifact_name!r}")
        return self._outputs[artifact_name]

    def progress(self, fraction: float, message: str = "") -> None:
        """Report progress in [0, 1]; shown as a bar on a terminal, plain lines elsewhere."""
        if self._progress is not None:
            self._progress(min(max(float(fraction), 0.0), 1.0), message)


class StageFailure(Exception):
    """A stage could not produce its outputs from these inputs (bad data, degenerate
    configuration). The message names the input, key or file and a likely cause; it is
    shown to users as is, without a traceback."""


_REGISTRY: dict[str, StageSpec] = {}


def stage(
    *,
    name: str,
    version: str,
    inputs: Mapping[str, str],
    outputs: tuple[str, ...],
    params: type[StageParams] = NoParams,
    needed: NeedRule = always_needed,
    optional_inputs: Mapping[str, str] | None = None,
    libraries: tuple[str, ...] = (),
    exports: Mapping[str, str] | None = None,
) -> Callable[[Callable[[StageContext], None]], Callable[[StageContext], None]]:
    """Declare and register a stage (see the module docstring)."""

    def register(body: Callable[[StageContext], None]) -> Callable[[StageContext], None]:
        spec = StageSpec(
            name=name,
            version=version,
            inputs=dict(inputs),
            outputs=tuple(outputs),
            params=params,
            body=body,
            needed=needed,
            optional_inputs=dict(optional_inputs or {}),
            libraries=tuple(libraries),
            exports=dict(exports or {}),
            description=(body.__doc__ or "").strip().split("\n")[0],
        )
        if name in _REGISTRY and _REGISTRY[name].body is not body:
            existing = _REGISTRY[name].body
            same = (existing.__module__, existing.__qualname__) == (
                body.__module__,
                body.__qualname__,
            )
            if not same:
                raise ValueError(f"stage {name!r} declared twice")
        _REGISTRY[name] = spec
        return body

    return register


def registered_stages() -> dict[str, StageSpec]:
    """Every stage declared so far, by name."""
    return dict(_REGISTRY)
