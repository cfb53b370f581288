"""Executors: where a stage body runs. They receive small references (a :class:`StageTask`:
the store's root, the stage name, its parameters and its inputs' digests), never arrays, so
the same task runs in this process (``inline``), in the crash-proof local pool of worker
processes (``local``, :mod:`relight.pipeline.worker_pool`), or on a Dask worker that shares
the artifact store (:mod:`relight.pipeline.dask_executor`).

``execute_task`` is idempotent: if the run record for the task's key already exists it
returns it without running (a retried or resumed task costs nothing).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextvars
import importlib
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from relight.pipeline.stage import StageContext, StageSpec, registered_stages
from relight.pipeline.store import ArtifactStore, RunRecord

log = logging.getLogger(__name__)

DEFAULT_PLUGINS = tuple(
    m.strip() for m in os.environ.get("RELIGHT_PLUGINS", "relight.dag").split(",") if m.strip()
)
"""Modules that declare stages; ``$RELIGHT_PLUGINS`` (comma-separated) replaces the default."""
ProgressFn = Callable[[str, float, str], None]


def load_plugins(modules: tuple[str, ...] = DEFAULT_PLUGINS) -> None:
    """Import the modules that declare stages (the pipeline never imports them by name)."""
    for name in modules:
        importlib.import_module(name)


def stage_package(module_name: str) -> str:
    """The package whose stages a plugin module declares: its ``STAGE_PACKAGE`` (a module
    that imports stages from elsewhere, like ``relight.dag``), else the module itself."""
    return getattr(importlib.import_module(module_name), "STAGE_PACKAGE", module_name)


def plugin_stages(modules: tuple[str, ...] = DEFAULT_PLUGINS) -> dict[str, StageSpec]:
    """The stages declared by these plugin modules (imported if needed)."""
    load_plugins(modules)
    packages = [stage_package(m) for m in modules]
    return {
        name: spec
        for name, spec in registered_stages().items()
        if any(
            spec.body.__module__ == p or spec.body.__module__.startswith(p + ".") for p in packages
        )
    }


@dataclass(frozen=True)
class StageTask:
    """Everything a worker needs to run one stage: small, picklable references."""

    store_root: str
    stage: str
    key: str
    params: dict[str, Any]
    inputs: dict[str, str]
    libraries: dict[str, str] = field(default_factory=dict)
    plugins: tuple[str, ...] = DEFAULT_PLUGINS
    labels: dict[str, str] = field(default_factory=dict)
    """Who the task runs for (``job_id``, ``tenant``): log context only, not in the key."""


task_labels: contextvars.ContextVar[dict[str, str] | None] = contextvars.ContextVar(
    "relight_task_labels", default=None
)
"""While a task runs: its stage and labels, for the log lines it writes."""


@dataclass(frozen=True)
class TaskResult:
    outputs: dict[str, str]
    figures: dict[str, Any]
    seconds: float
    reused: bool = False


def execute_task(task: StageTask, progress: ProgressFn | None = None) -> TaskResult:
    """Run one stage body and commit its outputs (trees first, run record last)."""
    token = task_labels.set({"stage": task.stage, **task.labels})
    try:
        return _execute(task, progress)
    finally:
        task_labels.reset(token)


def _execute(task: StageTask, progress: ProgressFn | None) -> TaskResult:
    load_plugins(task.plugins)
    spec = registered_stages()[task.stage]
    store = ArtifactStore(task.store_root)
    existing = store.read_record(task.key)
    if existing is not None:
        return TaskResult(existing.outputs, existing.figures, existing.seconds, reused=True)
    params = spec.params(**task.params)
    input_paths = {local: store.tree_path(digest) for local, digest in task.inputs.items()}

    def report(fraction: float, message: str) -> None:
        if progress is not None:
            progress(task.stage, fraction, message)

    with store.staging_dir() as staging:
        output_paths = {}
        for i, name in enumerate(spec.outputs):
            output_paths[name] = staging / f"out{i}"
            output_paths[name].mkdir()
        ctx = StageContext(spec, params, input_paths, output_paths, report)
        start = time.perf_counter()
        spec.body(ctx)
        seconds = time.perf_counter() - start
        outputs = {name: store.commit_tree(path) for name, path in output_paths.items()}
    record = RunRecord(
        key=task.key,
        stage=task.stage,
        version=spec.version,
        params=params.model_dump(mode="json"),
        inputs=dict(task.inputs),
        outputs=outputs,
        figures=_jsonable(ctx.figures),
        seconds=round(seconds, 4),
        libraries=dict(task.libraries),
    )
    store.write_record(record)
    return TaskResult(outputs, record.figures, record.seconds)


def _jsonable(value: Any) -> Any:
    """Figures as plain JSON (numpy scalars and arrays converted, NaN refused)."""

    def convert(v: Any) -> Any:
        if isinstance(v, dict):
            return {str(k): convert(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [convert(x) for x in v]
        if hasattr(v, "tolist"):
            return convert(v.tolist())
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    out = convert(value)
    json.dumps(out, allow_nan=False)
    return out


class Executor(Protocol):
    """Runs StageTasks; ``submit`` returns a concurrent.futures.Future of a TaskResult and
    sends the task's progress to ``progress`` (else to the executor's own callback)."""

    name: str

    def submit(
        self, task: StageTask, progress: ProgressFn | None = None
    ) -> cf.Future[TaskResult]: ...

    def cancel(self, future: cf.Future[TaskResult]) -> None: ...

    def shutdown(self) -> None: ...


class InlineExecutor:
    """Runs each task in the calling process (debugging, tests)."""

    name = "inline"

    def __init__(self, progress: ProgressFn | None = None) -> None:
        self._progress = progress

    def submit(self, task: StageTask, progress: ProgressFn | None = None) -> cf.Future[TaskResult]:
        future: cf.Future[TaskResult] = cf.Future()
        try:
            future.set_result(execute_task(task, progress or self._progress))
        except BaseException as exc:  # handed to the caller through the future
            future.set_exception(exc)
        return future

    def cancel(self, future: cf.Future[TaskResult]) -> None:
        """Nothing to cancel: a submitted task has already run."""

    def shutdown(self) -> None:
        pass


def make_executor(
    name: str,
    progress: ProgressFn | None = None,
    workers: int = 1,
    max_crashes: int = 3,
    worker_init: Callable[[], None] | None = None,
) -> Executor:
    """``inline``, ``local`` (the crash-proof :class:`~relight.pipeline.worker_pool.WorkerPool`
    of ``workers`` processes; a stage that kills its worker ``max_crashes`` times fails) or
    ``dask://host:port`` (``dask-local``: an in-process cluster). ``worker_init``, a
    module-level function, sets up each local worker process (its logging)."""
    if name == "inline":
        return InlineExecutor(progress)
    if name == "local":
        from relight.pipeline.worker_pool import WorkerPool

        return WorkerPool(
            workers=workers, max_crashes=max_crashes, progress=progress, worker_init=worker_init
        )
    if name.startswith("dask://") or name == "dask-local":
        from relight.pipeline.dask_executor import DaskExecutor

        return DaskExecutor(name, progress=progress)
    raise ValueError(f"unknown executor {name!r}: use 'inline', 'local' or 'dask://HOST:PORT'")
