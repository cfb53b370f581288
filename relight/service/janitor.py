"""Retention: how long files are kept, and the clean-up that enforces it.

- a finished job's files (bundle, run directory, renders) are deleted ``retention_days``
  after it finished (its status keeps saying so: ``retention.files_deleted``);
- a deleted job's row and files go once no runner holds it;
- an upload not committed within ``upload_expiry_hours`` is dropped;
- job folders without a row (a crash between unpacking and committing) are removed;
- the content-addressed artifact store is collected (``relight/pipeline/store_gc.py``): a
  tree or cache entry that no job's or render's run directory (its sources, artifacts and
  stage keys) and no running job's lease references is removed, and the stage cache is
  kept under ``store_cap_bytes`` by evicting its least recently used entries; nothing used
  within ``store_grace_seconds`` is touched.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from sqlalchemy import delete, select

from relight.pipeline.store import ArtifactStore
from relight.pipeline.store_gc import Collected, collect
from relight.pipeline.workflow import RUN_META
from relight.service import jobs as ops
from relight.service.db import Database, Job, Render, Upload, utcnow
from relight.service.settings import Settings

log = logging.getLogger(__name__)

ORPHAN_AGE_S = 3600


class Janitor:
    def __init__(self, settings: Settings, db: Database, is_active: Callable[[str], bool]) -> None:
        self.settings = settings
        self.db = db
        self.is_active = is_active

    def run_once(self) -> dict[str, int]:
        """One clean-up pass; returns how many of each thing it removed."""
        now = utcnow()
        counts = {"expired": 0, "deleted": 0, "uploads": 0, "orphans": 0}
        with self.db.session() as session:
            expired = session.execute(
                select(Job).where(
                    Job.state.in_(ops.TERMINAL),
                    Job.expires_at < now,
                    Job.files_deleted.is_(False),
                )
            ).scalars()
            for job in expired:
                ops.remove_job_files(self.settings, job.id)
                log.info("job files removed: retention over", extra=_who(job))
                job.files_deleted = True
                job.artifacts = []
                ops.touch(job)
                counts["expired"] += 1
            deleted = session.execute(select(Job).where(Job.deleted_at.is_not(None))).scalars()
            for job in deleted:
                if job.state == "running" or self.is_active(job.id):
                    continue
                ops.remove_job_files(self.settings, job.id)
                log.info("job removed: deleted by its tenant", extra=_who(job))
                session.execute(delete(Render).where(Render.job_id == job.id))
                session.delete(job)
                counts["deleted"] += 1
            uploads = session.execute(
                select(Upload).where(Upload.state == "open", Upload.expires_at < now)
            ).scalars()
            for upload in uploads:
                (self.settings.data / "uploads" / f"{upload.id}.part").unlink(missing_ok=True)
                session.delete(upload)
                counts["uploads"] += 1
            known = set(session.execute(select(Job.id)).scalars())
        jobs_root = self.settings.data / "jobs"
        if jobs_root.is_dir():
            for folder in jobs_root.iterdir():
                age = time.time() - folder.stat().st_mtime
                if folder.name not in known and age > ORPHAN_AGE_S:
                    shutil.rmtree(folder, ignore_errors=True)
                    counts["orphans"] += 1
        incoming = self.settings.data / "incoming"
        if incoming.is_dir():
            cutoff = time.time() - ORPHAN_AGE_S
            for path in incoming.iterdir():
                if path.stat().st_mtime < cutoff:
                    if path.is_dir():
                        shutil.rmtree(path, ignore_errors=True)
                    else:
                        path.unlink(missing_ok=True)
        collected = self.collect_store()
        counts["store_trees"] = collected.trees_removed
        counts["store_records"] = collected.records_removed
        if any(counts.values()):
            log.info("janitor: %s", counts, extra={"store_bytes_kept": collected.bytes_kept})
        return counts

    def collect_store(self) -> Collected:
        """Collect the artifact store, keeping what every job folder on disk references."""
        store = ArtifactStore(self.settings.store_root)
        return collect(
            store,
            run_references(self.settings.data / "jobs"),
            self.settings.store_cap_bytes,
            self.settings.store_grace_seconds,
        )


def _who(job: Job) -> dict[str, str]:
    return {"job_id": job.id, "tenant": job.tenant_id}


def run_references(jobs_root: Path) -> Iterator[str]:
    """The store digests and record keys that the run directories under ``jobs_root``
    reference: sources and artifacts (``.relight/run.json``), and the cache key of every
    stage of the run and of its renders (``report.json``)."""
    if not jobs_root.is_dir():
        return
    for run_dir in jobs_root.glob("*/run"):
        try:
            meta = json.loads((run_dir / RUN_META).read_text())
            yield from meta.get("sources", {}).values()
            yield from meta.get("artifacts", {}).values()
        except (FileNotFoundError, json.JSONDecodeError, AttributeError):
            pass
        try:
            report = json.loads((run_dir / "report.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            continue
        stages = list(report.get("stages", []))
        for render in report.get("renders", []):
            stages += render.get("stages", [])
        yield from (s["key"] for s in stages if isinstance(s, dict) and s.get("key"))
