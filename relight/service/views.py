"""Database rows to API models (what a tenant may see of them; never secrets or paths)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from relight.service import artifacts as artifacts_mod
from relight.service.db import Job, Render, Upload, WebhookDelivery
from relight.service.errors import public_error, relative_paths
from relight.service.schemas import (
    ArtifactPublic,
    BundlePublic,
    DeliveryPublic,
    ErrorPublic,
    JobLinks,
    JobPublic,
    RenderPublic,
    RetentionPublic,
    StagePublic,
    UploadPublic,
    WebhookPublic,
)

_DONE = ("ran", "cached", "skipped", "failed", "not run")


def _stages(rows: list[dict[str, Any]]) -> list[StagePublic]:
    out = []
    for row in rows:
        out.append(
            StagePublic(
                name=row["name"],
                status=row.get("status", "pending"),
                reason=row.get("reason") or "",
                seconds=float(row.get("seconds") or 0.0),
                progress=min(max(float(row.get("progress") or 0.0), 0.0), 1.0),
                message=relative_paths(row.get("message") or ""),
                error=relative_paths(row["error"]) if row.get("error") else row.get("error"),
                figures=row.get("figures") or {},
            )
        )
    return out


def _error(data: dict[str, Any] | None) -> ErrorPublic | None:
    public = public_error(data)
    return None if public is None else ErrorPublic.model_validate(public)


def job_public(session: Session, job: Job) -> JobPublic:
    stages = _stages(list(job.stages))
    done = sum(1 for s in stages if s.status in _DONE)
    webhook = None
    if job.webhook_url:
        rows = session.execute(
            select(WebhookDelivery)
            .where(WebhookDelivery.job_id == job.id)
            .order_by(WebhookDelivery.created_at)
        ).scalars()
        webhook = WebhookPublic(
            url=job.webhook_url,
            deliveries=[
                DeliveryPublic(
                    id=d.id,
                    event=d.event,
                    state=d.state,
                    attempts=d.attempts,
                    last_error=d.last_error,
                    next_attempt_at=d.next_attempt_at if d.state == "pending" else None,
                    delivered_at=d.delivered_at,
                )
                for d in rows
            ],
        )
    base = f"/v1/jobs/{job.id}"
    bundle = job.bundle or {}
    return JobPublic(
        id=job.id,
        name=job.name,
        state=job.state,
        created_at=job.created_at,
        updated_at=job.updated_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        params=job.params or {},
        progress=round(done / len(stages), 4) if stages else 0.0,
        stages=stages,
        error=_error(job.error),
        cancel_requested=job.cancel_requested,
        attempts=job.attempts,
        resumes=job.resumes,
        retention=RetentionPublic(
            days=job.retention_days, expires_at=job.expires_at, files_deleted=job.files_deleted
        ),
        bundle=BundlePublic(
            sha256=bundle.get("sha256", ""),
            bytes=bundle.get("bytes", 0),
            files=bundle.get("files", 0),
            views=bundle.get("views", []),
        ),
        webhook=webhook,
        links=JobLinks(
            self=base,
            events=f"{base}/events",
            artifacts=f"{base}/artifacts",
            renders=f"{base}/renders",
        ),
    )


def artifacts_public(files: list[dict[str, Any]]) -> list[ArtifactPublic]:
    return [ArtifactPublic.model_validate(f) for f in artifacts_mod.public(files)]


def render_public(render: Render) -> RenderPublic:
    return RenderPublic(
        id=render.id,
        job_id=render.job_id,
        state=render.state,
        index=render.index,
        created_at=render.created_at,
        started_at=render.started_at,
        finished_at=render.finished_at,
        placement=render.placement or {},
        stages=_stages(list(render.stages)),
        figures=render.figures or {},
        run_seconds=render.run_seconds,
        error=_error(render.error),
        artifacts=artifacts_public(list(render.artifacts)),
    )


def upload_public(upload: Upload) -> UploadPublic:
    return UploadPublic(
        id=upload.id,
        filename=upload.filename,
        size=upload.size,
        sha256=upload.sha256,
        received=upload.received,
        parts=upload.parts,
        state=upload.state,
        created_at=upload.created_at,
        expires_at=upload.expires_at,
        job_id=upload.job_id,
    )
