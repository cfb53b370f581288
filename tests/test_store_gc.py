"""Collecting the artifact store (issue 17): with the real store, real toy-DAG runs and the
service's SQLite job store, nothing that a job, a render or a running job's lease
references is removed; the stage cache is evicted least recently used first down to the
cap; a look-up racing the collector is a miss, never a record without its trees."""

from __future__ import annotations

import datetime as dt
import json
import os
import threading
import time
import uuid
from pathlib import Path

from relight.pipeline.executor import InlineExecutor
from relight.pipeline.store import ArtifactStore
from relight.pipeline.store_gc import collect
from relight.pipeline.workflow import RUN_META, run_bundle
from relight.service.db import Database, Job, Tenant, migrate, utcnow
from relight.service.janitor import Janitor, run_references
from relight.service.settings import Settings
from tests.test_engine import write_toy_bundle

PLUGINS = ("tests.toy_stages",)
HOUR = 3600.0
MB = 1 << 20


def _run(store_root: Path, out: Path, megabytes: int, bundle: Path) -> dict[str, str]:
    """A toy run (toy_c writes ``megabytes``): stage name -> cache key."""
    result, _ = run_bundle(
        bundle,
        out,
        InlineExecutor(),
        store_root,
        {"toy_c": {"megabytes": megabytes, "seconds": 0}},
        plugins=PLUGINS,
    )
    assert result.ok
    return {o.name: o.key for o in result.outcomes if o.key}


def _age(store: ArtifactStore, seconds: float) -> None:
    """Make every tree and record ``seconds`` old."""
    then = time.time() - seconds
    for path in [*(store.root / "trees").glob("*/*"), *(store.root / "runs").glob("*.json")]:
        os.utime(path, (then, then))


def _set_used(store: ArtifactStore, key: str, seconds_ago: float) -> None:
    then = time.time() - seconds_ago
    os.utime(store.root / "runs" / f"{key}.json", (then, then))


def _referenced_ok(store: ArtifactStore, run_dir: Path) -> None:
    meta = json.loads((run_dir / RUN_META).read_text())
    for digest in [*meta["sources"].values(), *meta["artifacts"].values()]:
        assert store.verify_tree(digest), digest
    for stage in json.loads((run_dir / "report.json").read_text())["stages"]:
        if stage.get("key"):
            assert store.read_record(stage["key"]) is not None, stage["stage"]


def test_jobs_keep_what_they_reference_and_unreferenced_trees_go(tmp_path: Path) -> None:
    bundle = write_toy_bundle(tmp_path / "bundle")
    store = ArtifactStore(tmp_path / "store")
    jobs = tmp_path / "jobs"
    _run(store.root, jobs / "j1" / "run", 1, bundle)
    _run(store.root, jobs / "j2" / "run", 2, bundle)
    cache_only = _run(store.root, tmp_path / "elsewhere", 3, bundle)
    garbage = store.put_files({"left.bin": b"a failed upload's source" * 100})
    _age(store, 2 * HOUR)
    fresh = store.put_files({"new.bin": b"put a moment ago, not referenced yet"})
    trees_before = len(list((store.root / "trees").glob("*/*")))

    done = collect(store, run_references(jobs), cap_bytes=1 << 40, grace_s=HOUR)

    assert not done.skipped and done.records_removed == 0  # under the cap: the cache stays
    assert done.trees_removed == 1 and done.bytes_freed == 2400
    assert not store.has_tree(garbage) and store.verify_tree(fresh)
    for job in ("j1", "j2"):
        _referenced_ok(store, jobs / job / "run")
    assert store.read_record(cache_only["toy_c"]) is not None
    assert len(list((store.root / "trees").glob("*/*"))) == trees_before - done.trees_removed
    again = _run(store.root, tmp_path / "again", 1, bundle)
    assert all(store.read_record(k) is not None for k in again.values())


def test_cache_is_evicted_least_recently_used_first_down_to_the_cap(tmp_path: Path) -> None:
    bundle = write_toy_bundle(tmp_path / "bundle")
    store = ArtifactStore(tmp_path / "store")
    keys = {mb: _run(store.root, tmp_path / f"out{mb}", mb, bundle) for mb in (3, 4, 5)}
    _age(store, 2 * HOUR)
    _set_used(store, keys[4]["toy_c"], 1000)  # 4 MB: the least recently used
    _set_used(store, keys[5]["toy_c"], 900)
    assert store.read_record(keys[3]["toy_c"]) is not None  # 3 MB: used just now

    done = collect(store, [], cap_bytes=9 * MB, grace_s=0)  # 12 MB of toy_c: one must go

    assert keys[4]["toy_c"] in done.evicted
    assert keys[3]["toy_c"] not in done.evicted and keys[5]["toy_c"] not in done.evicted
    assert store.read_record(keys[4]["toy_c"]) is None
    assert store.read_record(keys[3]["toy_c"]) is not None
    assert store.read_record(keys[5]["toy_c"]) is not None
    assert done.bytes_kept <= 9 * MB and done.bytes_freed >= 4 * MB


def test_a_running_jobs_lease_keeps_its_entries_past_the_cap(tmp_path: Path) -> None:
    bundle = write_toy_bundle(tmp_path / "bundle")
    store = ArtifactStore(tmp_path / "store")
    keys = _run(store.root, tmp_path / "out", 2, bundle)
    record = store.read_record(keys["toy_c"])
    assert record is not None
    _age(store, 2 * HOUR)
    with store.lease() as lease:  # a job that found toy_c cached and will read it
        lease.add(keys["toy_c"])
        done = collect(store, [], cap_bytes=0, grace_s=0)
        assert keys["toy_c"] not in done.evicted
        assert all(store.verify_tree(d) for d in record.outputs.values())
    done = collect(store, [], cap_bytes=0, grace_s=0)  # the job is over
    assert keys["toy_c"] in done.evicted
    assert not any(store.has_tree(d) for d in record.outputs.values())


def test_a_lookup_racing_the_collector_is_a_miss_not_a_broken_record(tmp_path: Path) -> None:
    bundle = write_toy_bundle(tmp_path / "bundle")
    store = ArtifactStore(tmp_path / "store")
    keys = _run(store.root, tmp_path / "out", 1, bundle)
    found: list[object] = []
    with store.exclusive_lock() as locked:  # the collector has chosen its victims
        assert locked
        lookup = threading.Thread(target=lambda: found.append(store.read_record(keys["toy_c"])))
        lookup.start()
        lookup.join(timeout=0.5)
        assert lookup.is_alive(), "a look-up must wait for the collector"
        (store.root / "runs" / f"{keys['toy_c']}.json").unlink()  # ... and removes it
    lookup.join(timeout=10)
    assert found == [None]
    with store.exclusive_lock() as locked:  # a second collector does not wait
        with store.exclusive_lock() as second:
            assert locked and not second


def test_janitor_collects_after_a_job_expires_with_sqlite(tmp_path: Path) -> None:
    data = tmp_path / "data"
    settings = Settings(
        data=data, plugins=PLUGINS, store_cap_bytes=0, store_grace_seconds=0, run_jobs=False
    )
    (data / "jobs").mkdir(parents=True)
    migrate(settings.database_url)
    db = Database(settings.database_url)
    bundle = write_toy_bundle(tmp_path / "bundle")
    job_id = str(uuid.uuid4())
    run_dir = data / "jobs" / job_id / "run"
    _run(settings.store_root, run_dir, 2, bundle)
    cache_only = _run(settings.store_root, tmp_path / "elsewhere", 3, bundle)
    store = ArtifactStore(settings.store_root)
    with db.session() as session:
        session.add(Tenant(id="alice"))
        session.flush()
        session.add(
            Job(
                id=job_id,
                tenant_id="alice",
                state="succeeded",
                finished_at=utcnow(),
                expires_at=utcnow() + dt.timedelta(days=1),
            )
        )
    janitor = Janitor(settings, db, is_active=lambda _: False)
    try:
        counts = janitor.run_once()
        assert counts["store_records"] >= 1 and counts["expired"] == 0
        assert store.read_record(cache_only["toy_c"]) is None  # cap 0: the cache goes
        _referenced_ok(store, run_dir)  # the job's references stay
        with db.session() as session:
            job = session.get(Job, job_id)
            assert job is not None
            job.expires_at = utcnow() - dt.timedelta(seconds=1)
        counts = janitor.run_once()
        assert counts["expired"] == 1 and counts["store_trees"] >= 1
        assert not run_dir.exists()
        assert list((store.root / "trees").glob("*/*")) == []
        assert list((store.root / "runs").glob("*.json")) == []
    finally:
        db.dispose()
