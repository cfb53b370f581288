"""The Dask executor on a real ``distributed.LocalCluster`` (issue 7): the toy DAG runs,
caches and reports progress exactly as with the local pool; futures work with
``concurrent.futures.wait``; cancelling a task fails its future; a task that killed its
workers (``KilledWorker``) becomes a StageFailure saying so."""

from __future__ import annotations

import concurrent.futures as cf
from types import SimpleNamespace

import pytest

from relight.pipeline.dask_executor import DaskExecutor, DaskTaskCancelled
from relight.pipeline.executor import StageTask
from relight.pipeline.stage import StageFailure
from relight.pipeline.workflow import run_bundle
from tests import test_service_harness as harness
from tests.test_engine import statuses, write_toy_bundle

pytestmark = pytest.mark.timeout(120)
dask_cluster = harness.dask_cluster
PLUGINS = ("tests.toy_stages",)


@pytest.fixture(scope="module")
def executor(dask_cluster):
    seen: list[tuple[str, float, str]] = []
    ex = DaskExecutor(dask_cluster, progress=lambda *event: seen.append(event))
    ex.seen = seen
    yield ex
    ex.shutdown()


def test_the_toy_dag_runs_and_caches_on_dask(tmp_path, executor):
    bundle = write_toy_bundle(tmp_path / "bundle")
    first, report = run_bundle(
        bundle, tmp_path / "out", executor, tmp_path / "store", plugins=PLUGINS
    )
    assert set(statuses(first).values()) == {"ran"}, [o.error for o in first.outcomes]
    assert report["ok"]
    second, _ = run_bundle(bundle, tmp_path / "out2", executor, tmp_path / "store", plugins=PLUGINS)
    assert set(statuses(second).values()) == {"cached"}
    assert first.artifacts == second.artifacts
    assert ("toy_a", 1.0, "counted") in executor.seen  # progress travelled as Dask events


def test_futures_work_with_concurrent_wait_and_can_be_cancelled(tmp_path, executor):
    from relight.pipeline.store import ArtifactStore

    store = ArtifactStore(tmp_path / "store")
    views = store.put_files({"views.json": b'{"views": [{"name": "v"}]}'})
    task = StageTask(
        str(store.root), "toy_a", "k" * 64, {"factor": 3}, {"views": views}, {}, PLUGINS
    )
    future = executor.submit(task)
    done, _ = cf.wait([future], timeout=30)
    assert future in done and future.result().outputs
    slow = StageTask(
        str(store.root),
        "toy_c",
        "s" * 64,
        {"megabytes": 2, "seconds": 2.0},
        {"b": views, "known": views},
        {},
        PLUGINS,
    )
    slow_future = executor.submit(slow)
    executor.cancel(slow_future)
    with pytest.raises(DaskTaskCancelled):
        slow_future.result(timeout=30)


def test_killed_worker_becomes_a_stage_failure_naming_the_stage():
    from distributed import KilledWorker

    task = SimpleNamespace(stage="pixel_data")
    error = DaskExecutor._translate(task, KilledWorker("key", None, 2))
    assert isinstance(error, StageFailure)
    assert str(error) == "stage pixel_data killed its Dask worker 3 times; not retried again"
    other = ValueError("x")
    assert DaskExecutor._translate(task, other) is other
