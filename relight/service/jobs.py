"""Job-store operations shared by the API and the runner: where a job's files live, its
initial stage list, claiming work, recording stage events, finishing, resuming after a
crash. Each function runs inside the caller's transaction (``Database.session()``), so a
state change and the webhook delivery that reports it commit together."""

from __future__ import annotations

import datetime as dt
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

from sqlalchemy import func, or_, select, update
from sqlalchemy.engine import CursorResult
from sqlalchemy.orm import Session

from relight.pipeline.executor import plugin_stages
from relight.pipeline.runner import StageOutcome, topological_order
from relight.service import webhooks
from relight.service.db import Job, Render, utcnow
from relight.service.errors import public_error
from relight.service.settings import Settings

TERMINAL = ("succeeded", "failed", "cancelled")


def job_dir(settings: Settings, job_id: str) -> Path:
    return settings.data / "jobs" / job_id


def remove_job_files(settings: Settings, job_id: str) -> None:
    shutil.rmtree(job_dir(settings, job_id), ignore_errors=True)


def initial_stages(plugins: tuple[str, ...]) -> list[dict[str, Any]]:
    """Every stage of the DAG, in dependency order, as ``pending``."""
    return [
        {
            "name": spec.name,
            "status": "pending",
            "reason": "",
            "seconds": 0.0,
            "progress": 0.0,
            "message": "",
            "error": None,
            "figures": {},
        }
        for spec in topological_order(plugin_stages(plugins))
    ]


def stage_update(stages: list[dict[str, Any]], outcome: StageOutcome) -> list[dict[str, Any]]:
    """A new stage list with one stage's outcome applied."""
    status = "running" if outcome.status == "will run" else outcome.status
    out = []
    found = False
    for stage in stages:
        if stage["name"] == outcome.name:
            found = True
            stage = dict(stage)
            stage.update(status=status, reason=outcome.reason, error=outcome.error)
            if status != "running":
                stage["seconds"] = round(float(outcome.seconds), 4)
                stage["figures"] = dict(outcome.figures)
                stage["progress"] = 1.0 if status in ("ran", "cached") else stage["progress"]
        out.append(stage)
    if not found:
        out.append(
            {
                "name": outcome.name,
                "status": status,
                "reason": outcome.reason,
                "seconds": round(float(outcome.seconds), 4),
                "progress": 1.0 if status in ("ran", "cached") else 0.0,
                "message": "",
                "error": outcome.error,
                "figures": dict(outcome.figures),
            }
        )
    return out


def progress_update(
    stages: list[dict[str, Any]], progress: Mapping[str, tuple[float, str]]
) -> list[dict[str, Any]]:
    out = []
    for stage in stages:
        if stage["name"] in progress and stage["status"] == "running":
            fraction, message = progress[stage["name"]]
            stage = {**stage, "progress": round(fraction, 4), "message": message[:200]}
        out.append(stage)
    return out


def touch(row: Job | Render) -> None:
    row.version += 1
    if isinstance(row, Job):
        row.updated_at = utcnow()


def failure_error(stages: list[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The job error from its stage outcomes: what failed and where."""
    failed = [s for s in stages if s.get("status") == "failed"]
    if not failed:
        return None
    first = failed[0]
    name = first.get("stage") or first.get("name")
    problems = [
        {"where": f"stage {s.get('stage') or s.get('name')}", "message": s.get("error") or "failed"}
        for s in failed
    ]
    return {
        "detail": f"stage {name} failed: {first.get('error') or 'failed'}",
        "problems": problems,
    }


def error_dict(detail: str, problems: list[tuple[str, str]] | None = None) -> dict[str, Any]:
    return {"detail": detail, "problems": [{"where": w, "message": m} for w, m in problems or []]}


def _claimed(session: Session, model: type[Job] | type[Render], row_id: str, instance: str) -> bool:
    """Mark a queued row running on ``instance``; False when another instance took it first."""
    now = utcnow()
    values: dict[str, Any] = {
        "state": "running",
        "instance": instance,
        "heartbeat_at": now,
        "started_at": func.coalesce(model.started_at, now),
        "attempts": model.attempts + 1,
        "version": model.version + 1,
    }
    if model is Job:
        values["updated_at"] = now
    result = session.execute(
        update(model).where(model.id == row_id, model.state == "queued").values(**values)
    )
    return cast(CursorResult[Any], result).rowcount == 1


def claim_job(session: Session, instance: str) -> str | None:
    """Take the oldest queued job for this instance; None when there is none."""
    job_id = session.execute(
        select(Job.id)
        .where(Job.state == "queued", Job.deleted_at.is_(None))
        .order_by(Job.created_at)
        .limit(1)
    ).scalar()
    if job_id is None:
        return None
    return job_id if _claimed(session, Job, job_id, instance) else None


def claim_render(session: Session, instance: str, busy_jobs: set[str]) -> tuple[str, str] | None:
    """Take the oldest queued render of a succeeded job that has no render running:
    (render id, job id), or None."""
    running = select(Render.job_id).where(Render.state == "running")
    query = (
        select(Render.id, Render.job_id)
        .join(Job, Job.id == Render.job_id)
        .where(Render.state == "queued", Job.state == "succeeded", Job.deleted_at.is_(None))
        .where(Render.job_id.not_in(running))
        .order_by(Render.created_at)
        .limit(10)
    )
    for render_id, job_id in session.execute(query).all():
        if job_id in busy_jobs:
            continue
        if _claimed(session, Render, render_id, instance):
            return render_id, job_id
    return None


def webhook_data(job: Job) -> dict[str, Any]:
    return {"job_id": job.id, "state": job.state, "error": public_error(job.error)}


def finish_job(
    session: Session,
    settings: Settings,
    job: Job,
    state: str,
    error: dict[str, Any] | None,
    stages: list[dict[str, Any]] | None = None,
    artifacts: list[dict[str, Any]] | None = None,
) -> None:
    """Set a terminal state and queue the webhook, in the caller's transaction."""
    now = utcnow()
    job.state = state
    job.error = error
    job.finished_at = now
    job.expires_at = now + dt.timedelta(days=job.retention_days)
    job.instance = None
    if stages is not None:
        job.stages = stages
    if artifacts is not None:
        job.artifacts = artifacts
    touch(job)
    webhooks.enqueue(
        session, job.id, job.webhook_url, job.webhook_secret, f"job.{state}", webhook_data(job)
    )


def finish_render(
    session: Session, render: Render, job: Job | None, state: str, **values: Any
) -> None:
    render.state = state
    render.finished_at = utcnow()
    render.instance = None
    for key, value in values.items():
        setattr(render, key, value)
    touch(render)
    if job is not None:
        webhooks.enqueue(
            session,
            job.id,
            job.webhook_url,
            job.webhook_secret,
            f"render.{state}",
            {
                "job_id": job.id,
                "render_id": render.id,
                "state": state,
                "error": public_error(render.error),
            },
        )


def resume_unfinished(
    session: Session, settings: Settings, stale_before: dt.datetime, own: bool
) -> list[str]:
    """Put running jobs and renders of dead runners back in the queue.

    ``own``: also those this instance (by name) was running before it restarted. A job
    cancelled meanwhile becomes cancelled; one resumed ``max_resumes`` times fails."""
    stale = or_(Job.heartbeat_at.is_(None), Job.heartbeat_at < stale_before)
    condition = or_(stale, Job.instance == settings.instance) if own else stale
    jobs = session.execute(select(Job).where(Job.state == "running", condition)).scalars().all()
    resumed = []
    for job in jobs:
        if job.cancel_requested:
            finish_job(session, settings, job, "cancelled", None)
        elif job.resumes >= settings.max_resumes:
            detail = f"interrupted by {job.resumes} server restarts; not resumed again"
            finish_job(session, settings, job, "failed", error_dict(detail, [("runner", detail)]))
        else:
            job.state = "queued"
            job.instance = None
            job.resumes += 1
            touch(job)
            resumed.append(job.id)
    rstale = or_(Render.heartbeat_at.is_(None), Render.heartbeat_at < stale_before)
    rcondition = or_(rstale, Render.instance == settings.instance) if own else rstale
    renders = session.execute(select(Render).where(Render.state == "running", rcondition))
    for render in renders.scalars().all():
        render.state = "queued"
        render.instance = None
        touch(render)
    return resumed
