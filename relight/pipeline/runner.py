"""Planning and running the DAG: which stages a scene needs, which are cached, and why.

For each stage, in dependency order, the runner decides (cheapest check first):

1. ``skipped`` — the bundle already gives one of its outputs ("bundle gives hdr"), the
   stage's own rule says the scene does not need it ("no render in the bundle"), or a
   required input is not produced by anything (an upstream stage was skipped).
2. ``cached`` — a committed run record exists for its cache key: a hash of (stage, code
   version, parameters, the content digests of its inputs, the versions of the libraries it
   uses). A stage whose upstream re-ran but produced identical bytes is still a hit.
3. ``ran`` — otherwise, with the reason (first run, code version, parameters, inputs or
   library versions changed, compared with the stage's last committed record).

Independent stages are submitted together, so an executor with several workers runs them
in parallel.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import importlib.metadata
import logging
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from relight.pipeline.executor import DEFAULT_PLUGINS, Executor, StageTask, TaskResult
from relight.pipeline.stage import SceneFacts, StageFailure, StageParams, StageSpec
from relight.pipeline.store import ArtifactStore, canonical_json

log = logging.getLogger(__name__)

Status = Literal["ran", "cached", "skipped", "failed", "will run", "not run"]


@dataclass
class StageOutcome:
    """What happened (or, in a plan, what would happen) to one stage."""

    name: str
    status: Status
    reason: str
    key: str | None = None
    seconds: float = 0.0
    figures: dict[str, Any] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"stage": self.name, "status": self.status, "reason": self.reason}
        out.update({"seconds": round(self.seconds, 4), "figures": self.figures, "key": self.key})
        if self.error:
            out["error"] = self.error
        return out


@dataclass
class RunResult:
    outcomes: list[StageOutcome]
    artifacts: dict[str, str]

    @property
    def ok(self) -> bool:
        return all(o.status in ("ran", "cached", "skipped") for o in self.outcomes)

    def outcome(self, name: str) -> StageOutcome:
        return next(o for o in self.outcomes if o.name == name)


def library_versions(names: tuple[str, ...]) -> dict[str, str]:
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def cache_key(
    spec: StageSpec, params: StageParams, inputs: Mapping[str, str], libraries: Mapping[str, str]
) -> str:
    """The content hash that identifies one stage execution."""
    payload = {
        "stage": spec.name,
        "version": spec.version,
        "params": params.model_dump(mode="json"),
        "inputs": dict(sorted(inputs.items())),
        "libraries": dict(sorted(libraries.items())),
    }
    return hashlib.sha256(canonical_json(payload)).hexdigest()


def topological_order(specs: Mapping[str, StageSpec]) -> list[StageSpec]:
    """Stages ordered so that every producer comes before its consumers."""
    producer = {out: s.name for s in specs.values() for out in s.outputs}
    deps = {
        s.name: {
            producer[a] for a in s.all_inputs.values() if a in producer and producer[a] != s.name
        }
        for s in specs.values()
    }
    order: list[StageSpec] = []
    done: set[str] = set()
    while len(order) < len(specs):
        ready = sorted(n for n in specs if n not in done and deps[n] <= done)
        if not ready:
            raise ValueError(f"stage dependency cycle among {sorted(set(specs) - done)}")
        for name in ready:
            order.append(specs[name])
            done.add(name)
    return order


def _why_run(store: ArtifactStore, spec: StageSpec, task: StageTask) -> str:
    last = store.latest_record(spec.name)
    if last is None:
        return "no cached result"
    reasons = []
    if last.version != spec.version:
        reasons.append(f"code version {last.version} -> {spec.version}")
    if last.params != task.params:
        changed = sorted(
            k
            for k in set(last.params) | set(task.params)
            if last.params.get(k) != task.params.get(k)
        )
        reasons.append(f"parameters changed: {', '.join(changed)}")
    changed_inputs = sorted(
        k for k in set(last.inputs) | set(task.inputs) if last.inputs.get(k) != task.inputs.get(k)
    )
    if changed_inputs:
        reasons.append(f"inputs changed: {', '.join(changed_inputs)}")
    if last.libraries != task.libraries:
        reasons.append("library versions changed")
    return "; ".join(reasons) or "no cached result for this key"


def _error_message(stage: str, exc: Exception) -> str:
    """What a failed stage's outcome says: a StageFailure's message as is, a missing
    implementation as such, anything else as an internal error (logged with its traceback)."""
    if isinstance(exc, StageFailure):
        return str(exc)
    if isinstance(exc, NotImplementedError):
        return f"not implemented yet: {exc}"
    log.error("stage %s crashed: %s: %s", stage, type(exc).__name__, exc)
    log.debug("".join(traceback.format_exception(exc)))
    return f"internal error: {type(exc).__name__}: {exc}"


@dataclass(frozen=True)
class _Submitted:
    """A stage task handed to the executor, and why it runs."""

    spec: StageSpec
    task: StageTask
    reason: str
    future: cf.Future[TaskResult]
    start: float

    def outcome(self) -> StageOutcome:
        """The outcome once ``future`` is done: ``ran`` with the result, or ``failed``."""
        name, key = self.spec.name, self.task.key
        seconds = time.perf_counter() - self.start
        try:
            result = self.future.result()
        except Exception as exc:
            return StageOutcome(
                name,
                "failed",
                self.reason,
                key=key,
                seconds=seconds,
                error=_error_message(name, exc),
            )
        return StageOutcome(
            name,
            "ran",
            self.reason,
            key=key,
            seconds=result.seconds,
            figures=result.figures,
            outputs=result.outputs,
        )


@dataclass
class _Walk:
    """One plan or run in progress: the scene's sources and facts, the artifacts known so
    far (name -> digest) and the outcome of every stage decided."""

    sources: Mapping[str, str]
    facts: SceneFacts
    artifacts: dict[str, str]
    outcomes: dict[str, StageOutcome] = field(default_factory=dict)

    def record(self, outcome: StageOutcome) -> None:
        self.outcomes[outcome.name] = outcome
        self.artifacts.update(outcome.outputs)

    def result(self, order: list[StageSpec]) -> RunResult:
        return RunResult([self.outcomes[s.name] for s in order], self.artifacts)


class DagRunner:
    """Plans and runs the registered stages for one scene's sources."""

    def __init__(
        self,
        store: ArtifactStore,
        specs: Mapping[str, StageSpec],
        params: Mapping[str, StageParams],
        plugins: tuple[str, ...] = DEFAULT_PLUGINS,
        on_event: Callable[[StageOutcome], None] | None = None,
    ) -> None:
        self.store = store
        self.specs = dict(specs)
        self.params = dict(params)
        self.plugins = plugins
        self.order = topological_order(self.specs)
        self.producer = {out: s.name for s in self.specs.values() for out in s.outputs}
        self.on_event = on_event

    def _task(self, spec: StageSpec, artifacts: Mapping[str, str]) -> StageTask:
        inputs = {local: artifacts[a] for local, a in spec.all_inputs.items() if a in artifacts}
        libraries = library_versions(spec.libraries)
        params = self.params[spec.name]
        return StageTask(
            store_root=str(self.store.root),
            stage=spec.name,
            key=cache_key(spec, params, inputs, libraries),
            params=params.model_dump(mode="json"),
            inputs=inputs,
            libraries=libraries,
            plugins=self.plugins,
        )

    def _static_decision(
        self, spec: StageSpec, state: _Walk, available: set[str] | Mapping[str, str]
    ) -> StageOutcome | None:
        """Skipped or not run before any cache look-up: the bundle gives an output, the
        scene does not need the stage, or a required input is not ``available``."""
        given = [o for o in spec.outputs if o in state.sources]
        if given:
            return StageOutcome(spec.name, "skipped", f"bundle gives {', '.join(given)}")
        reason = spec.needed(state.facts)
        if reason:
            return StageOutcome(spec.name, "skipped", reason)
        outcomes = state.outcomes
        for artifact in spec.inputs.values():
            if artifact in available:
                continue
            upstream = self.producer.get(artifact)
            if upstream is None:
                why = "nothing produces it"
            else:
                up = outcomes[upstream]
                why = f"stage {upstream} {up.status}"
            status: Status = (
                "not run"
                if upstream and outcomes[upstream].status in ("failed", "not run")
                else "skipped"
            )
            return StageOutcome(spec.name, status, f"needs {artifact} ({why})")
        return None

    def _cached(self, spec: StageSpec, task: StageTask) -> StageOutcome | None:
        """The outcome of a stage whose result for this key is committed, else None."""
        record = self.store.read_record(task.key)
        if record is None:
            return None
        return StageOutcome(
            spec.name,
            "cached",
            "result for this key is committed",
            key=task.key,
            figures=record.figures,
            outputs=record.outputs,
        )

    def _planned(self, spec: StageSpec, state: _Walk, unknown: set[str]) -> StageOutcome:
        """What a run would do with one stage; ``unknown`` holds the artifacts of stages
        that will run (their digests are not known before they do)."""
        outcome = self._static_decision(spec, state, set(state.artifacts) | unknown)
        if outcome is not None:
            return outcome
        pending = sorted({self.producer[a] for a in spec.all_inputs.values() if a in unknown})
        if pending:
            return StageOutcome(
                spec.name,
                "will run",
                f"after {', '.join(pending)} (cached if their outputs are unchanged)",
            )
        task = self._task(spec, state.artifacts)
        cached = self._cached(spec, task)
        if cached is not None:
            return cached
        return StageOutcome(spec.name, "will run", _why_run(self.store, spec, task), key=task.key)

    def plan(self, sources: Mapping[str, str], facts: SceneFacts) -> RunResult:
        """What a run would do, without running anything."""
        state = _Walk(sources, facts, dict(sources))
        unknown: set[str] = set()
        for spec in self.order:
            outcome = self._planned(spec, state, unknown)
            if outcome.status == "will run":
                unknown.update(spec.outputs)
            state.record(outcome)
        return state.result(self.order)

    def _deps_done(self, spec: StageSpec, outcomes: Mapping[str, StageOutcome]) -> bool:
        """Whether every stage producing an input of ``spec`` has its outcome."""
        return all(
            self.producer.get(a) in outcomes
            or a not in self.producer
            or self.producer[a] == spec.name
            for a in spec.all_inputs.values()
        )

    def _start(
        self, spec: StageSpec, state: _Walk, executor: Executor
    ) -> StageOutcome | _Submitted:
        """Decide a stage whose upstream is done: its final outcome (skipped, not run,
        cached), or its task submitted to the executor."""
        outcome = self._static_decision(spec, state, state.artifacts)
        if outcome is not None:
            return outcome
        task = self._task(spec, state.artifacts)
        cached = self._cached(spec, task)
        if cached is not None:
            return cached
        reason = _why_run(self.store, spec, task)
        if self.on_event is not None:
            self.on_event(StageOutcome(spec.name, "will run", reason, key=task.key))
        future = executor.submit(task)
        return _Submitted(spec, task, reason, future, time.perf_counter())

    def run(self, sources: Mapping[str, str], facts: SceneFacts, executor: Executor) -> RunResult:
        """Run every needed stage; independent stages go to the executor together."""
        state = _Walk(sources, facts, dict(sources))
        running: dict[cf.Future[TaskResult], _Submitted] = {}
        remaining = list(self.order)

        def finish(outcome: StageOutcome) -> None:
            state.record(outcome)
            if self.on_event is not None:
                self.on_event(outcome)

        while remaining or running:
            for spec in [s for s in remaining if self._deps_done(s, state.outcomes)]:
                remaining.remove(spec)
                step = self._start(spec, state, executor)
                if isinstance(step, StageOutcome):
                    finish(step)
                else:
                    running[step.future] = step
            if running:
                done, _ = cf.wait(list(running), return_when=cf.FIRST_COMPLETED)
                for future in done:
                    finish(running.pop(future).outcome())
        return state.result(self.order)
