"""``/v1/uploads``: resumable upload of a large bundle archive.

1. ``POST /v1/uploads`` with the file's name, size and SHA-256 → an upload id;
2. ``PUT /v1/uploads/{id}/parts?offset=N`` with ``X-Part-SHA256`` and the raw bytes, any
   number of times; ``received`` in the answer (and ``GET``) is where to continue after an
   interruption, and resending a part already stored is harmless;
3. ``POST /v1/uploads/{id}/commit`` with the job's options → the job (202). Committing
   twice returns the same job.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import threading
import uuid
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from relight.service import submit
from relight.service.db import Upload, utcnow
from relight.service.deps import IdempotencyKey, ServiceState, StateDep, TenantDep, UploadId
from relight.service.errors import BINARY, ApiError, not_found, responses
from relight.service.intake import sha256_of
from relight.service.routers.jobs import public_job
from relight.service.schemas import JobCreate, JobPublic, UploadCreate, UploadPublic
from relight.service.views import upload_public

router = APIRouter(prefix="/v1/uploads", tags=["uploads"])
_locks: dict[str, threading.Lock] = {}
_locks_guard = threading.Lock()


def _lock(upload_id: str) -> threading.Lock:
    with _locks_guard:
        if len(_locks) > 10_000:
            _locks.clear()
        return _locks.setdefault(upload_id, threading.Lock())


def _part_path(state: ServiceState, upload_id: str) -> Path:
    return state.settings.data / "uploads" / f"{upload_id}.part"


def _load(session: Session, tenant: str, upload_id: str) -> Upload:
    upload = session.get(Upload, upload_id)
    if upload is None or upload.tenant_id != tenant:
        raise not_found("upload")
    return upload


@router.post(
    "",
    status_code=201,
    response_model=UploadPublic,
    responses=responses(400, 401, 409, 413, 422),
    summary="Start a resumable upload",
)
def create_upload(
    body: UploadCreate,
    response: Response,
    state: StateDep,
    tenant: TenantDep,
    idempotency_key: IdempotencyKey = None,
) -> UploadPublic:
    limit = state.settings.limits.max_chunked_upload_bytes
    if body.size > limit:
        raise ApiError(413, f"size {body.size} is larger than the limit of {limit} bytes")
    if idempotency_key is not None:
        with state.db.reader() as session:
            existing = session.execute(
                select(Upload).where(
                    Upload.tenant_id == tenant, Upload.idempotency_key == idempotency_key
                )
            ).scalar_one_or_none()
            if existing is not None:
                same = (existing.filename, existing.size, existing.sha256) == (
                    body.filename,
                    body.size,
                    body.sha256,
                )
                if not same:
                    raise ApiError(409, "Idempotency-Key already used for a different upload")
                response.headers["Idempotent-Replayed"] = "true"
                return upload_public(existing)
    upload_id = str(uuid.uuid4())
    path = _part_path(state, upload_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch()
    expires = utcnow() + dt.timedelta(hours=state.settings.upload_expiry_hours)
    upload = Upload(
        id=upload_id,
        tenant_id=tenant,
        filename=body.filename,
        size=body.size,
        sha256=body.sha256,
        expires_at=expires,
        idempotency_key=idempotency_key,
    )
    try:
        with state.db.session() as session:
            session.add(upload)
    except IntegrityError:
        path.unlink(missing_ok=True)
        raise ApiError(409, "Idempotency-Key used by a concurrent request; retry") from None
    response.headers["Location"] = f"/v1/uploads/{upload_id}"
    return upload_public(upload)


@router.get(
    "/{upload_id}",
    response_model=UploadPublic,
    responses=responses(401, 404, 422),
    summary="Upload status (received = the offset to continue from)",
)
def get_upload(upload_id: UploadId, state: StateDep, tenant: TenantDep) -> UploadPublic:
    with state.db.reader() as session:
        return upload_public(_load(session, tenant, str(upload_id)))


def _write_part(
    state: ServiceState, tenant: str, upload_id: str, offset: int, digest: str, data: bytes
) -> UploadPublic:
    actual = hashlib.sha256(data).hexdigest()
    if actual != digest:
        why = f"the header says {digest}; the part's {len(data)} bytes hash to {actual}"
        raise ApiError(
            422, "X-Part-SHA256 does not match the part's bytes", [("X-Part-SHA256", why)]
        )
    with _lock(upload_id):
        with state.db.reader() as session:
            upload = _load(session, tenant, upload_id)
        if upload.state != "open":
            raise ApiError(409, f"upload is {upload.state}")
        if offset > upload.received:
            raise ApiError(
                409,
                f"offset {offset} leaves a gap: continue at {upload.received}",
                [("offset", f"expected <= {upload.received}")],
            )
        end = offset + len(data)
        if end > upload.size:
            raise ApiError(422, f"part ends at {end}, beyond the declared size {upload.size}")
        path = _part_path(state, upload_id)
        fd = os.open(path, os.O_RDWR)
        try:
            overlap = min(end, upload.received) - offset
            if overlap > 0 and os.pread(fd, overlap, offset) != data[:overlap]:
                raise ApiError(409, f"bytes at offset {offset} differ from those already received")
            if end > upload.received:
                os.pwrite(fd, data[overlap:], offset + overlap)
                os.fsync(fd)
        finally:
            os.close(fd)
        with state.db.session() as session:
            upload = _load(session, tenant, upload_id)
            if end > upload.received:
                upload.received = end
                upload.parts += 1
            return upload_public(upload)


@router.put(
    "/{upload_id}/parts",
    response_model=UploadPublic,
    responses=responses(400, 401, 404, 409, 413, 422),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/octet-stream": {"schema": BINARY}},
        }
    },
    summary="Store one part of an upload at an offset",
)
async def put_part(
    upload_id: UploadId,
    request: Request,
    state: StateDep,
    tenant: TenantDep,
    offset: Annotated[int, Query(ge=0, le=1 << 50, description="byte offset of this part")],
    part_sha256: Annotated[
        str, Header(alias="X-Part-SHA256", pattern=r"^[0-9a-f]{64}$", description="of the part")
    ],
) -> UploadPublic:
    data = await request.body()
    if not data:
        raise ApiError(422, "empty part", [("body", "no bytes")])
    return await run_in_threadpool(
        _write_part, state, tenant, str(upload_id), offset, part_sha256, data
    )


def _commit(state: ServiceState, tenant: str, upload_id: str, spec: JobCreate) -> tuple[str, bool]:
    with _lock(upload_id):
        with state.db.reader() as session:
            upload = _load(session, tenant, upload_id)
        key = f"upload:{upload_id}"
        if upload.state == "committed" and upload.job_id:
            replay = submit.find_replay(state, tenant, key, submit.fingerprint(upload.sha256, spec))
            if replay is not None:
                return replay.id, True
        if upload.state == "committed":
            raise ApiError(409, "upload already committed (its job was deleted)")
        if upload.received != upload.size:
            raise ApiError(
                409, f"upload incomplete: {upload.received} of {upload.size} bytes received"
            )
        path = _part_path(state, upload_id)
        if sha256_of(path) != upload.sha256:
            raise ApiError(422, "the uploaded bytes do not match the declared SHA-256")
        link = state.settings.data / "incoming" / f"{uuid.uuid4()}.upload"
        link.parent.mkdir(parents=True, exist_ok=True)
        os.link(path, link)
        job_id, replayed = submit.create_job(state, tenant, link, upload.sha256, spec, key)
        with state.db.session() as session:
            upload = _load(session, tenant, upload_id)
            upload.state = "committed"
            upload.job_id = job_id
        path.unlink(missing_ok=True)
        return job_id, replayed


@router.post(
    "/{upload_id}/commit",
    status_code=202,
    response_model=JobPublic,
    responses=responses(401, 404, 409, 422),
    summary="Create the job from a complete upload",
)
def commit_upload(
    upload_id: UploadId, body: JobCreate, response: Response, state: StateDep, tenant: TenantDep
) -> JobPublic:
    job_id, replayed = _commit(state, tenant, str(upload_id), body)
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    if replayed:
        response.headers["Idempotent-Replayed"] = "true"
    return public_job(state, tenant, job_id)


@router.delete(
    "/{upload_id}",
    status_code=204,
    response_class=Response,
    responses=responses(401, 404, 422),
    summary="Abandon an upload",
)
def delete_upload(upload_id: UploadId, state: StateDep, tenant: TenantDep) -> Response:
    with _lock(str(upload_id)), state.db.session() as session:
        upload = _load(session, tenant, str(upload_id))
        session.delete(upload)
    _part_path(state, str(upload_id)).unlink(missing_ok=True)
    return Response(status_code=204)
