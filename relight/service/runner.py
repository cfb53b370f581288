"""The runner: takes queued jobs and renders from the database and runs them.

Each job runs ``relight.pipeline.workflow.run_bundle`` in a thread of this process; its
stages go to the shared stage executor (the local
:class:`~relight.pipeline.worker_pool.WorkerPool` by default, or a
:class:`~relight.pipeline.dask_executor.DaskExecutor`). Every stage event is committed to
the job's row as it happens. A job accepted is never lost: its row is committed before the
API answers 202, and on start-up every job this instance was running (and every job of an
instance whose heartbeat stopped) is queued again; the content-addressed cache makes its
completed stages hits. Renders run ``render_run`` on the job's run directory, one at a time
per job, so every upstream stage (the Pixel Data Array, the shaft hierarchy) is a cache hit.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import datetime as dt
import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from sqlalchemy import select, update

from relight.pipeline.bundle import BundleError
from relight.pipeline.executor import Executor, ProgressFn, StageTask, TaskResult, make_executor
from relight.pipeline.params import ParamError
from relight.pipeline.runner import StageOutcome
from relight.pipeline.stage import StageFailure
from relight.pipeline.workflow import render_run, run_bundle
from relight.service import artifacts as artifacts_mod
from relight.service import jobs as ops
from relight.service.db import Database, Job, Render, utcnow
from relight.service.janitor import Janitor
from relight.service.logs import configure_worker_json, job_context, job_scope
from relight.service.settings import Settings

log = logging.getLogger(__name__)

Row = TypeVar("Row", Job, Render)
"""A job's or a render's row: both record stage events and progress."""


class JobCancelled(StageFailure):
    """The stage's job was cancelled."""


class JobExecutor:
    """A per-job view of the shared executor: routes progress to the job and lets a cancel
    stop its running tasks and refuse new ones."""

    def __init__(self, base: Executor, progress: ProgressFn) -> None:
        self.base = base
        self.name = base.name
        self._progress = progress
        self._lock = threading.Lock()
        self._inner: dict[cf.Future[TaskResult], cf.Future[TaskResult]] = {}
        self.cancelled = threading.Event()
        self.labels: dict[str, str] = {}
        """Added to every task's labels: the job (and render) and tenant, for worker logs."""

    def submit(self, task: StageTask, progress: ProgressFn | None = None) -> cf.Future[TaskResult]:
        proxy: cf.Future[TaskResult] = cf.Future()
        proxy.set_running_or_notify_cancel()
        if self.cancelled.is_set():
            proxy.set_exception(JobCancelled(f"stage {task.stage}: job cancelled"))
            return proxy
        if self.labels:
            task = dataclasses.replace(task, labels={**task.labels, **self.labels})
        inner = self.base.submit(task, progress=progress or self._progress)
        with self._lock:
            self._inner[proxy] = inner

        def transfer(done: cf.Future[TaskResult]) -> None:
            with self._lock:
                self._inner.pop(proxy, None)
            try:
                if done.cancelled():
                    proxy.set_exception(JobCancelled(f"stage {task.stage}: cancelled"))
                elif (error := done.exception()) is not None:
                    proxy.set_exception(error)
                else:
                    proxy.set_result(done.result())
            except cf.InvalidStateError:
                pass

        inner.add_done_callback(transfer)
        return proxy

    def cancel(self, future: cf.Future[TaskResult]) -> None:
        """Cancel one task of this job (``future`` as returned by :meth:`submit`)."""
        with self._lock:
            inner = self._inner.get(future)
        if inner is not None:
            self.base.cancel(inner)

    def cancel_all(self) -> None:
        """Cancel the job: its running tasks fail with JobCancelled, new ones are refused."""
        self.cancelled.set()
        with self._lock:
            pairs = list(self._inner.items())
        for proxy, inner in pairs:
            try:
                proxy.set_exception(JobCancelled("job cancelled"))
            except cf.InvalidStateError:
                pass
            self.base.cancel(inner)

    def shutdown(self) -> None:
        """The shared executor outlives the job: nothing to shut down."""


def _internal_error(exc: Exception) -> dict[str, Any]:
    """The error of a job or render whose run raised something unexpected."""
    detail = f"internal error: {type(exc).__name__}: {exc}"
    return ops.error_dict(detail, [("runner", detail)])


def make_stage_executor(settings: Settings) -> Executor:
    """The service's shared stage executor (``settings.executor``, see make_executor)."""
    return make_executor(
        settings.executor,
        workers=settings.workers,
        max_crashes=settings.max_worker_crashes,
        worker_init=configure_worker_json,
    )


class Runner:
    """Dispatcher, job and render threads, heartbeats; see the module docstring."""

    def __init__(self, settings: Settings, db: Database, executor: Executor | None = None) -> None:
        self.settings = settings
        self.db = db
        self.executor = executor
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._jobs = cf.ThreadPoolExecutor(settings.max_jobs, thread_name_prefix="relight-job")
        self._renders = cf.ThreadPoolExecutor(
            settings.max_renders, thread_name_prefix="relight-render"
        )
        self._lock = threading.Lock()
        self._active_jobs: dict[str, JobExecutor] = {}
        self._active_renders: dict[str, str] = {}  # render id -> job id
        self._job_locks: dict[str, threading.Lock] = {}
        self._threads: list[threading.Thread] = []
        self._progress: dict[str, dict[str, tuple[float, str]]] = {}
        self._progress_flushed: dict[str, float] = {}
        self.janitor = Janitor(settings, db, self.is_active)
        self.on_finish: Callable[[], None] | None = None

    # ---- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        if self.executor is None:
            self.executor = make_stage_executor(self.settings)
        stale_before = utcnow() - dt.timedelta(seconds=self.settings.stale_seconds)
        with self.db.session() as session:
            resumed = ops.resume_unfinished(session, self.settings, stale_before, own=True)
        if resumed:
            log.warning("resuming %d unfinished job(s): %s", len(resumed), ", ".join(resumed))
        for target, name in ((self._dispatch, "dispatch"), (self._heartbeat, "heartbeat")):
            thread = threading.Thread(target=target, name=f"relight-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        with self._lock:
            active = list(self._active_jobs.values())
        for job_executor in active:
            job_executor.cancelled.set()  # stop submitting; rows stay 'running' -> resumed
        if self.executor is not None:
            self.executor.shutdown()
        for thread in self._threads:
            thread.join(timeout=10)
        self._jobs.shutdown(wait=True, cancel_futures=True)
        self._renders.shutdown(wait=True, cancel_futures=True)

    def notify(self) -> None:
        self._wake.set()

    def is_active(self, job_id: str) -> bool:
        with self._lock:
            return job_id in self._active_jobs or job_id in self._active_renders.values()

    def cancel(self, job_id: str) -> bool:
        """Stop a job this instance runs (its row already says cancel_requested)."""
        with self._lock:
            job_executor = self._active_jobs.get(job_id)
        if job_executor is None:
            return False
        job_executor.cancel_all()
        return True

    def _job_lock(self, job_id: str) -> threading.Lock:
        with self._lock:
            return self._job_locks.setdefault(job_id, threading.Lock())

    # ---- dispatch ----------------------------------------------------------------------
    def _dispatch(self) -> None:
        while not self._stop.is_set():
            try:
                self._dispatch_once()
            except Exception:  # a database hiccup must not stop the runner
                log.exception("dispatch failed")
            self._wake.wait(timeout=self.settings.poll_seconds)
            self._wake.clear()

    def _dispatch_once(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                free_jobs = self.settings.max_jobs - len(self._active_jobs)
                free_renders = self.settings.max_renders - len(self._active_renders)
                busy = set(self._active_jobs) | set(self._active_renders.values())
            claimed = False
            if free_jobs > 0:
                with self.db.session() as session:
                    job_id = ops.claim_job(session, self.settings.instance)
                if job_id is not None:
                    job_executor = self._job_executor(job_id, Job)
                    with self._lock:
                        self._active_jobs[job_id] = job_executor
                    self._jobs.submit(self._run_job, job_id, job_executor)
                    claimed = True
            if free_renders > 0:
                with self.db.session() as session:
                    claimed_render = ops.claim_render(session, self.settings.instance, busy)
                if claimed_render is not None:
                    render_id, job_id = claimed_render
                    with self._lock:
                        self._active_renders[render_id] = job_id
                    self._renders.submit(self._run_render, render_id)
                    claimed = True
            if not claimed:
                return

    def _job_executor(self, row_id: str, model: type[Row]) -> JobExecutor:
        """The shared executor seen by one job or render (its progress goes to its row)."""
        if self.executor is None:
            raise RuntimeError("the runner is not started")
        return JobExecutor(self.executor, self._progress_fn(row_id, model))

    # ---- events ------------------------------------------------------------------------
    def _event_fn(self, row_id: str, model: type[Row]) -> Callable[[StageOutcome], None]:
        def on_event(outcome: StageOutcome) -> None:
            with self.db.session() as session:
                row = session.get(model, row_id)
                if row is None:
                    return
                row.stages = ops.stage_update(list(row.stages), outcome)
                ops.touch(row)

        return on_event

    def _progress_fn(self, row_id: str, model: type[Row]) -> ProgressFn:
        def on_progress(stage: str, fraction: float, message: str) -> None:
            with self._lock:
                self._progress.setdefault(row_id, {})[stage] = (float(fraction), str(message))
                now = time.monotonic()
                if now - self._progress_flushed.get(row_id, 0.0) < 0.5:
                    return
                self._progress_flushed[row_id] = now
                latest = dict(self._progress.get(row_id, {}))
            try:
                with self.db.session() as session:
                    row = session.get(model, row_id)
                    if row is not None:
                        row.stages = ops.progress_update(list(row.stages), latest)
                        ops.touch(row)
            except Exception:  # progress is best effort
                log.exception("progress update failed")

        return on_progress

    # ---- jobs --------------------------------------------------------------------------
    def _tenant_of(self, model: type[Row], row_id: str) -> str | None:
        with self.db.reader() as session:
            row = session.get(model, row_id)
            return None if row is None else row.tenant_id

    def _run_job(self, job_id: str, job_executor: JobExecutor) -> None:
        try:
            tenant = self._tenant_of(Job, job_id)
            job_executor.labels = {"job_id": job_id, **({"tenant": tenant} if tenant else {})}
            with self._job_lock(job_id), job_scope(job_id=job_id, tenant=tenant):
                self._run_job_locked(job_id, job_executor)
        except Exception:
            log.exception("job %s: runner error", job_id)
        finally:
            self._finished(job_id, self._active_jobs)

    def _finished(self, row_id: str, active: dict[str, Any]) -> None:
        """A job or render thread is done: forget it and look for more work."""
        with self._lock:
            active.pop(row_id, None)
            self._progress.pop(row_id, None)
        self._wake.set()
        if self.on_finish is not None:
            self.on_finish()

    def _run_job_locked(self, job_id: str, job_executor: JobExecutor) -> None:
        with self.db.reader() as session:
            job = session.get(Job, job_id)
            if job is None:
                return
            overrides, cancel_requested = dict(job.params), job.cancel_requested
        if cancel_requested:
            job_executor.cancel_all()
        folder = ops.job_dir(self.settings, job_id)
        run_dir = folder / "run"
        error = None
        listing: list[dict[str, Any]] = []
        log.info("job started")
        try:
            result, report = run_bundle(
                folder / "bundle",
                run_dir,
                job_executor,
                self.settings.store_root,
                overrides,
                on_event=self._event_fn(job_id, Job),
                plugins=self.settings.plugins,
                deep=False,  # checked at intake; no native reader in this process
            )
            state = "succeeded" if result.ok else "failed"
            error = ops.failure_error(report["stages"])
            listing = artifacts_mod.job_listing(run_dir, report, self.settings.plugins)
        except BundleError as exc:
            state = "failed"
            problems = [(p.where, p.message) for p in exc.problems]
            error = ops.error_dict(f"invalid bundle: {exc}", problems)
        except ParamError as exc:
            state = "failed"
            error = ops.error_dict(f"invalid parameter: {exc}", [("params", str(exc))])
        except Exception as exc:
            if self._stop.is_set():
                return  # shutting down: the row stays 'running' and is resumed on start-up
            log.exception("job %s crashed the runner", job_id)
            state, error = "failed", _internal_error(exc)
        with self.db.session() as session:
            job = session.get(Job, job_id)
            if job is None or job.state != "running":
                return
            if job.cancel_requested:
                state, error = "cancelled", None
            elif self._stop.is_set():
                return
            ops.finish_job(session, self.settings, job, state, error, list(job.stages), listing)
        detail = f": {error['detail']}" if error else ""
        log.log(logging.WARNING if state == "failed" else logging.INFO, f"job {state}{detail}")

    # ---- renders -----------------------------------------------------------------------
    def _run_render(self, render_id: str) -> None:
        try:
            with self.db.reader() as session:
                row = session.get(Render, render_id)
                job_id, tenant = (row.job_id, row.tenant_id) if row else (None, None)
            with job_scope(job_id=job_id, render_id=render_id, tenant=tenant):
                self._run_render_inner(render_id)
        except Exception:
            log.exception("render %s: runner error", render_id)
        finally:
            self._finished(render_id, self._active_renders)

    def _run_render_inner(self, render_id: str) -> None:
        with self.db.reader() as session:
            render = session.get(Render, render_id)
            if render is None:
                return
            job_id = render.job_id
        folder = ops.job_dir(self.settings, job_id)
        run_dir = folder / "run"
        placement = folder / "renders" / render_id / "placement.json"
        executor = self._job_executor(render_id, Render)
        executor.labels = dict(job_context.get() or {})  # job, render, tenant
        values: dict[str, Any] = {}
        with self._job_lock(job_id):
            start = time.perf_counter()
            try:
                result, entry = render_run(
                    run_dir, placement, executor, on_event=self._event_fn(render_id, Render)
                )
                values["run_seconds"] = round(time.perf_counter() - start, 4)
                report = json.loads((run_dir / "report.json").read_text())
                index = len(report["renders"]) - 1
                job_keys = {s["key"] for s in report.get("stages", []) if s.get("key")}
                listing = artifacts_mod.render_listing(
                    run_dir, entry, index, job_keys, self.settings.plugins
                )
                state = "succeeded" if result.ok else "failed"
                figures = {k: v for k, v in entry.items() if k not in ("stages", "placement")}
                values.update(
                    index=index,
                    artifacts=listing,
                    figures=figures,
                    error=ops.failure_error(entry["stages"]),
                )
            except (BundleError, ParamError) as exc:
                state = "failed"
                problems = [(p.where, p.message) for p in getattr(exc, "problems", [])]
                values["error"] = ops.error_dict(f"invalid render: {exc}", problems)
            except Exception as exc:
                if self._stop.is_set():
                    return
                log.exception("render %s crashed the runner", render_id)
                state, values["error"] = "failed", _internal_error(exc)
        if self._stop.is_set():
            return
        with self.db.session() as session:
            render = session.get(Render, render_id)
            if render is None or render.state != "running":
                return
            ops.finish_render(session, render, session.get(Job, job_id), state, **values)
        log.info(f"render {state}")

    # ---- heartbeats, stale runners, cancels from other instances, retention -----------
    def _heartbeat(self) -> None:
        last_janitor = 0.0
        while not self._stop.wait(self.settings.heartbeat_seconds):
            try:
                self._beat()
                if time.monotonic() - last_janitor > self.settings.janitor_seconds:
                    last_janitor = time.monotonic()
                    self.janitor.run_once()
            except Exception:
                log.exception("heartbeat failed")

    def _beat(self) -> None:
        now = utcnow()
        with self._lock:
            job_ids = list(self._active_jobs)
            render_ids = list(self._active_renders)
        with self.db.session() as session:
            if job_ids:
                session.execute(update(Job).where(Job.id.in_(job_ids)).values(heartbeat_at=now))
                cancelled = session.execute(
                    select(Job.id).where(Job.id.in_(job_ids), Job.cancel_requested.is_(True))
                ).scalars()
                for job_id in cancelled:
                    self.cancel(job_id)
            if render_ids:
                session.execute(
                    update(Render).where(Render.id.in_(render_ids)).values(heartbeat_at=now)
                )
            stale_before = now - dt.timedelta(seconds=self.settings.stale_seconds)
            if ops.resume_unfinished(session, self.settings, stale_before, own=False):
                self._wake.set()
