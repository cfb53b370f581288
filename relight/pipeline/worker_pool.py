"""The local executor (``relight run --executor local`` and the service): a pool of worker
processes, one stage at a time each, where a stage that kills its process (segfault,
SIGKILL, out of memory) costs only that process. Unlike
``concurrent.futures.ProcessPoolExecutor``, whose pool breaks for every caller when one
worker dies, each worker here is replaced alone, its task is retried, and after
``max_crashes`` deaths the task fails with a :class:`~relight.pipeline.stage.StageFailure`
that says so. Other jobs' stages never notice.

A worker runs :func:`relight.pipeline.executor.execute_task` (idempotent by cache key, so a
retried task that had committed costs nothing) and sends progress messages back over its
pipe. Workers exit when the process that started them disappears.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import logging
import multiprocessing
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from relight.pipeline.executor import ProgressFn, StageTask, TaskResult, execute_task
from relight.pipeline.stage import StageFailure

log = logging.getLogger(__name__)


class TaskCancelled(StageFailure):
    """The job this stage belongs to was cancelled."""


def describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(70)
        time.sleep(0.5)


def _worker_main(conn: Any, parent: int, init: Callable[[], None] | None = None) -> None:
    """A worker process: run tasks received on ``conn`` until it closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if init is not None:
        init()
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()

    def progress(stage: str, fraction: float, message: str) -> None:
        conn.send(("progress", stage, fraction, message))

    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        try:
            result = execute_task(task, progress)
        except BaseException as exc:  # sent to the caller through its future
            try:
                pickle.loads(pickle.dumps(exc))
                conn.send(("error", exc))
            except Exception:
                conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
        else:
            conn.send(("done", result))


@dataclass
class _Item:
    task: StageTask
    future: cf.Future[TaskResult]
    progress: ProgressFn | None
    crashes: int = 0
    started: bool = False
    cancelled: bool = False


class _Worker:
    """One worker process and the thread that feeds it."""

    def __init__(self, pool: WorkerPool, index: int) -> None:
        self.pool = pool
        self.index = index
        self.process: Any = None
        self.conn: Any = None
        self.current: _Item | None = None
        self.thread = threading.Thread(target=self._loop, name=f"relight-worker-{index}")
        self.thread.daemon = True

    def _start_process(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        parent_conn, child_conn = ctx.Pipe()
        process = ctx.Process(
            target=_worker_main,
            args=(child_conn, os.getpid(), self.pool.worker_init),
            name=f"relight-stage-{self.index}",
        )
        process.daemon = True
        process.start()
        child_conn.close()
        self.process, self.conn = process, parent_conn

    def _stop_process(self) -> None:
        if self.process is not None:
            if self.process.is_alive():
                self.process.kill()
            self.process.join(timeout=5)
            self.conn.close()
        self.process = self.conn = None

    def kill_current(self) -> None:
        """Kill the process (the cancelled task it runs); the loop starts a new one."""
        process = self.process
        if process is not None and process.is_alive():
            process.kill()

    def _loop(self) -> None:
        self._start_process()  # ready before the first task arrives
        while True:
            item = self.pool._next()
            if item is None:
                self._stop_process()
                return
            if self.process is None or not self.process.is_alive():
                self._stop_process()
                self._start_process()
            self.current = item
            try:
                self._run(item)
            finally:
                self.current = None

    def _run(self, item: _Item) -> None:
        try:
            self.conn.send(item.task)
        except (OSError, EOFError):
            self._died(item)
            return
        while True:
            try:
                if not self.conn.poll(0.2):
                    if not self.process.is_alive() and not self.conn.poll(0):
                        self._died(item)
                        return
                    continue
                message = self.conn.recv()
            except (EOFError, OSError):
                self._died(item)
                return
            kind = message[0]
            if kind == "progress":
                if item.progress is not None and not item.cancelled:
                    try:
                        item.progress(*message[1:])
                    except Exception:  # a progress consumer must not kill the pool
                        log.exception("progress callback failed")
            elif kind == "done":
                _settle(item.future, result=message[1])
                return
            else:
                _settle(item.future, error=message[1])
                return

    def _died(self, item: _Item) -> None:
        code = None
        if self.process is not None:
            self.process.join(timeout=5)
            code = self.process.exitcode
        self._stop_process()
        if item.cancelled or self.pool._closed:
            _settle(item.future, error=TaskCancelled(f"stage {item.task.stage}: cancelled"))
            return
        item.crashes += 1
        how = describe_exit(code)
        log.warning("stage %s killed its worker (%s) x%d", item.task.stage, how, item.crashes)
        if item.crashes >= self.pool.max_crashes:
            _settle(
                item.future,
                error=StageFailure(
                    f"stage {item.task.stage} killed its worker process {item.crashes} times "
                    f"(last: {how}); not retried again"
                ),
            )
        else:
            self.pool._requeue(item)


def _settle(future: cf.Future[TaskResult], result: Any = None, error: Any = None) -> None:
    try:
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)
    except cf.InvalidStateError:
        pass


class WorkerPool:
    """An :class:`~relight.pipeline.executor.Executor` over ``workers`` isolated processes."""

    name = "local"

    def __init__(
        self,
        workers: int = 2,
        max_crashes: int = 3,
        progress: ProgressFn | None = None,
        worker_init: Callable[[], None] | None = None,
    ) -> None:
        self.max_crashes = max_crashes
        self.worker_init = worker_init
        self._progress = progress
        self._queue: collections.deque[_Item] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False
        self._workers = [_Worker(self, i) for i in range(workers)]
        for worker in self._workers:
            worker.thread.start()

    def submit(self, task: StageTask, progress: ProgressFn | None = None) -> cf.Future[TaskResult]:
        future: cf.Future[TaskResult] = cf.Future()
        item = _Item(task, future, progress or self._progress)
        with self._cond:
            if self._closed:
                raise RuntimeError("the worker pool is shut down")
            self._queue.append(item)
            self._cond.notify()
        return future

    def cancel(self, future: cf.Future[TaskResult]) -> None:
        """Cancel a task: dropped if queued, its process killed if running."""
        with self._cond:
            for item in self._queue:
                if item.future is future:
                    item.cancelled = True
                    _settle(future, error=TaskCancelled(f"stage {item.task.stage}: cancelled"))
                    return
        for worker in self._workers:
            running = worker.current
            if running is not None and running.future is future:
                running.cancelled = True
                worker.kill_current()

    def worker_pids(self) -> list[int]:
        return [w.process.pid for w in self._workers if w.process is not None]

    def _next(self) -> _Item | None:
        with self._cond:
            while True:
                while self._queue and not self._closed:
                    item = self._queue.popleft()
                    if item.cancelled:
                        continue
                    if not item.started:
                        if not item.future.set_running_or_notify_cancel():
                            continue
                        item.started = True
                    return item
                if self._closed:
                    return None
                self._cond.wait()

    def _requeue(self, item: _Item) -> None:
        with self._cond:
            self._queue.appendleft(item)
            self._cond.notify()

    def shutdown(self, wait: bool = True) -> None:
        with self._cond:
            self._closed = True
            pending = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
        for item in pending:
            _settle(item.future, error=TaskCancelled(f"stage {item.task.stage}: shut down"))
        for worker in self._workers:
            worker.kill_current()
        if wait:
            for worker in self._workers:
                worker.thread.join(timeout=10)
