"""The Dask executor: stages run on a ``distributed`` cluster whose workers share the
artifact store's folder (the same path on every machine), so a task is only references
(a :class:`~pipeline.executor.StageTask`) and its result is the digests it committed.

``DaskExecutor("dask://HOST:PORT")`` connects to a running scheduler; ``"dask-local"``
starts an in-process ``LocalCluster`` (threads, for tests and one-machine use). Each
submitted task becomes a ``concurrent.futures.Future`` so the DAG runner's
``concurrent.futures.wait`` works unchanged. Progress travels from workers to the client as
Dask events (``relight-progress`` topic). A task whose worker dies is retried by the
scheduler (``distributed.scheduler.allowed-failures``); when it gives up (``KilledWorker``)
the stage fails with a :class:`~pipeline.stage.StageFailure` that says so.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import threading
import uuid
from typing import Any

from relight.pipeline.executor import ProgressFn, StageTask, TaskResult, execute_task
from relight.pipeline.stage import StageFailure

log = logging.getLogger(__name__)

TOPIC = "relight-progress"
LOCAL_ALLOWED_FAILURES = 2
"""For ``dask-local``: a task may be on a dying worker 3 times (2 retries) before failing."""


class DaskTaskCancelled(StageFailure):
    """The task was cancelled (its job was cancelled, or the executor shut down)."""


def _run_on_worker(task: StageTask) -> TaskResult:
    """The function Dask runs: ``execute_task`` with progress sent as Dask events."""
    from distributed import get_worker

    worker = get_worker()
    key = str(worker.get_current_task())

    def progress(stage: str, fraction: float, message: str) -> None:
        worker.log_event(
            TOPIC, {"key": key, "stage": stage, "fraction": float(fraction), "message": message}
        )

    return execute_task(task, progress)


def _address(name: str) -> str:
    rest = name.removeprefix("dask://")
    if not rest:
        raise ValueError(f"executor {name!r}: expected dask://HOST:PORT")
    return rest if "://" in rest else f"tcp://{rest}"


class DaskExecutor:
    """Runs StageTasks on a Dask cluster; see the module docstring."""

    name = "dask"

    def __init__(
        self,
        address: str,
        progress: ProgressFn | None = None,
        workers: int = 1,
        timeout: float = 20.0,
    ) -> None:
        import dask
        from distributed import Client, LocalCluster

        self._progress = progress
        self._cluster: Any = None
        if address == "dask-local":
            with dask.config.set(
                {"distributed.scheduler.allowed-failures": LOCAL_ALLOWED_FAILURES}
            ):
                self._cluster = LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=False,
                    dashboard_address=None,
                )
            self.client = Client(self._cluster, set_as_default=False)
        else:
            self.client = Client(_address(address), timeout=timeout, set_as_default=False)
        scheduler = self.client.scheduler
        if scheduler is None:
            raise RuntimeError(f"executor {address!r}: no Dask scheduler")
        self.address = scheduler.address
        self._lock = threading.Lock()
        self._pending: dict[str, tuple[Any, cf.Future[TaskResult], StageTask, Any]] = {}
        self._keys: dict[int, str] = {}
        self._cancelled: set[str] = set()
        self.client.subscribe_topic(TOPIC, self._on_event)

    def _on_event(self, event: tuple[float, dict[str, Any]]) -> None:
        _, msg = event
        with self._lock:
            entry = self._pending.get(msg.get("key", ""))
        if entry is None:
            return
        callback = entry[3]
        if callback is not None:
            try:
                callback(msg["stage"], msg["fraction"], msg["message"])
            except Exception:  # progress must never break the client's event loop
                log.exception("progress callback failed")

    def submit(self, task: StageTask, progress: ProgressFn | None = None) -> cf.Future[TaskResult]:
        key = f"relight-{task.stage}-{task.key[:12]}-{uuid.uuid4().hex[:8]}"
        future: cf.Future[TaskResult] = cf.Future()
        future.set_running_or_notify_cancel()
        with self._lock:
            # registered before submitting, so an instant result finds its entry
            self._pending[key] = (None, future, task, progress or self._progress)
            self._keys[id(future)] = key
        dask_future = self.client.submit(_run_on_worker, task, key=key, pure=False)
        with self._lock:
            if key in self._pending:
                self._pending[key] = (dask_future, future, task, self._pending[key][3])
        dask_future.add_done_callback(self._done)
        return future

    def _done(self, dask_future: Any) -> None:
        key = dask_future.key
        with self._lock:
            entry = self._pending.pop(key, None)
            cancelled = key in self._cancelled
            self._cancelled.discard(key)
        if entry is None:
            return
        _, future, task, _ = entry
        with self._lock:
            self._keys.pop(id(future), None)
        try:
            if dask_future.status == "finished":
                future.set_result(dask_future.result())
            elif dask_future.status == "cancelled" or cancelled:
                why = "cancelled" if cancelled else "lost by the Dask cluster"
                future.set_exception(DaskTaskCancelled(f"stage {task.stage}: {why}"))
            else:
                future.set_exception(self._translate(task, dask_future.exception()))
        except cf.InvalidStateError:
            pass
        except Exception as exc:  # e.g. the result could not be fetched
            try:
                future.set_exception(exc)
            except cf.InvalidStateError:
                pass

    @staticmethod
    def _translate(task: StageTask, exc: BaseException) -> BaseException:
        from distributed import KilledWorker

        if isinstance(exc, KilledWorker):
            tries = exc.allowed_failures + 1
            return StageFailure(
                f"stage {task.stage} killed its Dask worker {tries} times; not retried again"
            )
        return exc

    def cancel(self, future: cf.Future[TaskResult]) -> None:
        """Cancel a submitted task (its future fails with DaskTaskCancelled)."""
        with self._lock:
            key = self._keys.get(id(future))
            entry = self._pending.get(key) if key is not None else None
            if key is not None and entry is not None:
                self._cancelled.add(key)
        if entry is not None and entry[0] is not None:
            entry[0].cancel()

    def shutdown(self) -> None:
        with self._lock:
            pending = list(self._pending.values())
        for dask_future, future, task, _ in pending:
            if dask_future is not None:
                dask_future.cancel()
            try:
                future.set_exception(DaskTaskCancelled(f"stage {task.stage}: shut down"))
            except cf.InvalidStateError:
                pass
        try:
            self.client.unsubscribe_topic(TOPIC)
        except Exception:  # the scheduler may already be gone
            pass
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()
