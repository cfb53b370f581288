"""``/v1/jobs``: create from a one-request upload, list, status, server-sent events,
cancel, restart with changed parameters, delete."""

from __future__ import annotations

import asyncio
import hashlib
import json
import shutil
import uuid
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, File, Form, Header, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from relight.service import jobs as ops
from relight.service import submit
from relight.service.db import Job, Render, utcnow
from relight.service.deps import IdempotencyKey, JobId, ServiceState, StateDep, TenantDep
from relight.service.errors import ApiError, not_found, responses
from relight.service.limits import check_json_depth
from relight.service.schemas import JobCreate, JobPublic, JobRestart, JobsPublic, JobState
from relight.service.views import job_public

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


class EventStream(StreamingResponse):
    media_type = "text/event-stream"


SSE_EVENT = {
    "type": "object",
    "description": "one server-sent event: `status` (data: a JobPublic as JSON) or `end`",
    "required": ["event", "data"],
    "properties": {
        "event": {"type": "string", "enum": ["status", "end"]},
        "data": {"type": "string"},
        "id": {"type": "string", "pattern": "^[0-9]+$"},
    },
}


def load_job(session: Session, tenant: str, job_id: uuid.UUID | str) -> Job:
    """The tenant's job, or 404 (another tenant's id is 404 too)."""
    job = session.get(Job, str(job_id))
    if job is None or job.tenant_id != tenant or job.deleted_at is not None:
        raise not_found("job")
    return job


def public_job(state: ServiceState, tenant: str, job_id: uuid.UUID | str) -> JobPublic:
    with state.db.reader() as session:
        return job_public(session, load_job(session, tenant, job_id))


def _spool(upload: UploadFile, state: ServiceState) -> tuple[Path, str]:
    """Copy an uploaded file to the incoming folder; returns (path, sha256)."""
    incoming = state.settings.data / "incoming"
    incoming.mkdir(parents=True, exist_ok=True)
    path = incoming / f"{uuid.uuid4()}.upload"
    h = hashlib.sha256()
    with open(path, "wb") as out:
        while chunk := upload.file.read(1 << 20):
            h.update(chunk)
            out.write(chunk)
    return path, h.hexdigest()


@router.post(
    "",
    status_code=202,
    response_model=JobPublic,
    responses=responses(400, 401, 409, 413, 422),
    form_limits={"max_files": 1, "max_fields": 210, "max_part_size": 1 << 20},
    summary="Create a job from a bundle archive (multipart upload)",
)
def create_job(
    response: Response,
    state: StateDep,
    tenant: TenantDep,
    bundle: Annotated[UploadFile, File(description="a .zip (or .tar) of a bundle folder")],
    name: Annotated[str | None, Form(max_length=200)] = None,
    params: Annotated[
        str | None, Form(max_length=65536, description='JSON {"stage": {"param": value}}')
    ] = None,
    overrides: Annotated[
        list[str] | None, Form(alias="set", description="STAGE.PARAM=VALUE, repeatable")
    ] = None,
    webhook_url: Annotated[str | None, Form(max_length=2000)] = None,
    webhook_secret: Annotated[str | None, Form(min_length=16, max_length=256)] = None,
    idempotency_key: IdempotencyKey = None,
) -> JobPublic:
    parsed = (
        {}
        if not params
        else check_json_depth(params, state.settings.limits.max_json_depth, "params")
    )
    try:
        spec = JobCreate(
            name=name,
            params=parsed,
            set=overrides or [],
            webhook_url=webhook_url,
            webhook_secret=webhook_secret,
        )
    except ValueError as exc:
        raise ApiError(422, f"invalid job options: {exc}", [("params", str(exc))]) from None
    path, sha = _spool(bundle, state)
    job_id, replayed = submit.create_job(state, tenant, path, sha, spec, idempotency_key)
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    if replayed:
        response.headers["Idempotent-Replayed"] = "true"
    return public_job(state, tenant, job_id)


@router.get("", response_model=JobsPublic, responses=responses(401, 422), summary="List jobs")
def list_jobs(
    state: StateDep,
    tenant: TenantDep,
    job_state: Annotated[JobState | None, Query(alias="state")] = None,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> JobsPublic:
    with state.db.reader() as session:
        query = select(Job).where(Job.tenant_id == tenant, Job.deleted_at.is_(None))
        if job_state is not None:
            query = query.where(Job.state == job_state)
        count = session.execute(select(func.count()).select_from(query.subquery())).scalar_one()
        rows = session.execute(
            query.order_by(Job.created_at.desc(), Job.id).offset(offset).limit(limit)
        ).scalars()
        return JobsPublic(data=[job_public(session, j) for j in rows], count=count)


@router.get(
    "/{job_id}", response_model=JobPublic, responses=responses(401, 404, 422), summary="Job status"
)
def get_job(job_id: JobId, state: StateDep, tenant: TenantDep) -> JobPublic:
    return public_job(state, tenant, job_id)


def _sse(event: str, data: str, event_id: int | None = None) -> bytes:
    lines = [f"event: {event}"]
    if event_id is not None:
        lines.append(f"id: {event_id}")
    lines += [f"data: {line}" for line in data.splitlines() or [""]]
    return ("\n".join(lines) + "\n\n").encode()


@router.get(
    "/{job_id}/events",
    response_class=EventStream,
    responses={
        200: {
            "description": "`status` events (data: a JobPublic) until the job finishes, then `end`",
            "content": {"text/event-stream": {"schema": SSE_EVENT}},
        },
        **responses(401, 404, 422),
    },
    summary="Server-sent events of a job's status",
)
async def job_events(
    job_id: JobId,
    request: Request,
    state: StateDep,
    tenant: TenantDep,
    timeout: Annotated[float, Query(ge=1, le=3600, description="seconds to stream")] = 600,
    last_event_id: Annotated[
        str | None, Header(alias="Last-Event-ID", pattern=r"^[0-9]{1,15}$")
    ] = None,
) -> EventStream:
    first = await run_in_threadpool(public_job, state, tenant, job_id)

    async def stream() -> AsyncIterator[bytes]:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        seen = int(last_event_id or 0)
        job = first
        idle = 0.0
        while True:
            version = await run_in_threadpool(_version, state, str(job_id))
            if version is None:
                yield _sse("end", json.dumps({"reason": "job deleted"}))
                return
            if version > seen:
                job = await run_in_threadpool(public_job, state, tenant, job_id)
                seen = version
                idle = 0.0
                yield _sse("status", job.model_dump_json(), version)
                if job.state in ops.TERMINAL:
                    yield _sse("end", json.dumps({"state": job.state}))
                    return
            if loop.time() > deadline or await request.is_disconnected():
                return
            await asyncio.sleep(0.25)
            idle += 0.25
            if idle >= 15:
                idle = 0.0
                yield b": keep-alive\n\n"

    return EventStream(stream(), headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


def _version(state: ServiceState, job_id: str) -> int | None:
    with state.db.reader() as session:
        row = session.execute(
            select(Job.version).where(Job.id == job_id, Job.deleted_at.is_(None))
        ).scalar_one_or_none()
        return row


@router.post(
    "/{job_id}/cancel",
    status_code=202,
    response_model=JobPublic,
    responses=responses(401, 404, 409, 422),
    summary="Cancel a queued or running job",
)
def cancel_job(job_id: JobId, state: StateDep, tenant: TenantDep) -> JobPublic:
    with state.db.session() as session:
        job = load_job(session, tenant, job_id)
        if job.state in ops.TERMINAL:
            raise ApiError(409, f"job already {job.state}", [("state", job.state)])
        job.cancel_requested = True
        ops.touch(job)
        if job.state == "queued":
            ops.finish_job(session, state.settings, job, "cancelled", None)
    if state.runner is not None:
        state.runner.cancel(str(job_id))
    return public_job(state, tenant, job_id)


@router.post(
    "/{job_id}/restart",
    status_code=202,
    response_model=JobPublic,
    responses=responses(401, 404, 409, 410, 422),
    summary="Run a finished job again, with changed parameters",
)
def restart_job(job_id: JobId, body: JobRestart, state: StateDep, tenant: TenantDep) -> JobPublic:
    with state.db.reader() as session:
        job = load_job(session, tenant, job_id)
        current = dict(job.params)
    overrides = submit.restart_overrides(state, current, body)
    with state.db.session() as session:
        job = load_job(session, tenant, job_id)
        if job.state not in ops.TERMINAL:
            raise ApiError(409, f"job is {job.state}; cancel it first", [("state", job.state)])
        if job.files_deleted:
            raise ApiError(410, "the job's files were deleted (retention period over)")
        busy = session.execute(
            select(func.count())
            .select_from(Render)
            .where(Render.job_id == job.id, Render.state.in_(("queued", "running")))
        ).scalar_one()
        if busy:
            raise ApiError(409, f"{busy} render(s) of this job are not finished yet")
        if state.runner is not None and state.runner.is_active(job.id):
            raise ApiError(409, "the job is still being written; try again shortly")
        for sub in ("run", "renders"):
            shutil.rmtree(ops.job_dir(state.settings, job.id) / sub, ignore_errors=True)
        session.execute(delete(Render).where(Render.job_id == job.id))
        job.params = overrides
        job.state = "queued"
        job.error = None
        job.cancel_requested = False
        job.finished_at = None
        job.expires_at = None
        job.artifacts = []
        job.stages = ops.initial_stages(state.settings.plugins)
        ops.touch(job)
    state.notify()
    return public_job(state, tenant, job_id)


@router.delete(
    "/{job_id}",
    status_code=204,
    response_class=Response,
    responses=responses(401, 404, 422),
    summary="Delete a job and its files (cancelling it if it runs)",
)
def delete_job(job_id: JobId, state: StateDep, tenant: TenantDep) -> Response:
    with state.db.session() as session:
        job = load_job(session, tenant, job_id)
        job.deleted_at = utcnow()
        job.cancel_requested = job.state not in ops.TERMINAL
        job.idempotency_key = None
        ops.touch(job)
        running = job.state == "running"
        if job.state == "queued":
            job.state = "cancelled"
    if running and state.runner is not None:
        state.runner.cancel(str(job_id))
    if not running and (state.runner is None or not state.runner.is_active(str(job_id))):
        with state.db.session() as session:
            row = session.get(Job, str(job_id))
            if row is not None:
                session.execute(delete(Render).where(Render.job_id == row.id))
                session.delete(row)
        ops.remove_job_files(state.settings, str(job_id))
    return Response(status_code=204)
