"""``/v1/jobs/{id}/artifacts``: what a job made, and each file alone, with a strong ETag
(its SHA-256), ``If-None-Match`` (304) and byte ``Range`` requests (206)."""

from __future__ import annotations

from pathlib import Path as FsPath
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from fastapi.responses import FileResponse
from starlette.types import Receive, Scope, Send

from relight.service.artifacts import MEDIA_TYPES
from relight.service.db import Render
from relight.service.deps import JobId, ServiceState, StateDep, TenantDep
from relight.service.errors import BINARY, ApiError, responses
from relight.service.routers.jobs import load_job
from relight.service.schemas import ArtifactsPublic
from relight.service.views import artifacts_public

router = APIRouter(prefix="/v1/jobs/{job_id}/artifacts", tags=["artifacts"])
MAX_RANGES = 100
DOWNLOAD_CONTENT: dict[str, Any] = {
    "application/octet-stream": {"schema": BINARY},
    **{
        kind: {"schema": {} if kind == "application/json" else BINARY}
        for kind in sorted(set(MEDIA_TYPES.values()) - {"application/octet-stream"})
    },
}
"""Every media type an artifact is sent as, each on its own (a generated client needs to
know a download is bytes); ``application/octet-stream`` first, the type of any other file."""


def job_files(state: ServiceState, tenant: str, job_id: str) -> list[dict[str, Any]]:
    """Every artifact of a job and of its finished renders (410 once retention deleted them)."""
    with state.db.reader() as session:
        job = load_job(session, tenant, job_id)
        if job.files_deleted:
            raise ApiError(410, f"the job's files were deleted at {job.expires_at}")
        files = list(job.artifacts)
        renders = session.query(Render).filter(Render.job_id == job.id, Render.state == "succeeded")
        for render in renders.order_by(Render.created_at):
            known = {f["name"] for f in files}
            files += [f for f in render.artifacts if f["name"] not in known]
    return files


@router.get(
    "",
    response_model=ArtifactsPublic,
    responses=responses(401, 404, 410, 422),
    summary="List a job's artifacts (name, stage, size, SHA-256, media type)",
)
def list_artifacts(job_id: JobId, state: StateDep, tenant: TenantDep) -> ArtifactsPublic:
    data = artifacts_public(job_files(state, tenant, str(job_id)))
    return ArtifactsPublic(data=data, count=len(data))


def _valid_part(part: str) -> bool:
    """One ``first-last``, ``first-`` or ``-suffix`` of digits with last >= first."""
    start, dash, end = (x.strip() for x in part.partition("-"))
    if not dash or (start and not start.isdigit()) or (end and not end.isdigit()):
        return False
    if not start:
        return bool(end)
    return not end or int(end) >= int(start)


def check_range(header: str, size: int) -> bool:
    """Whether to honour ``header`` (RFC 9110 section 14.2): False (ignore it, send the whole
    file with 200) for a unit other than ``bytes`` or an invalid range set (``bytes=zz``,
    ``bytes=5-2``); 416 when it is valid but no range starts inside the file, or it asks for
    more than ``MAX_RANGES`` ranges."""
    units, sep, spec = header.partition("=")
    parts = [p.strip() for p in spec.split(",")]
    if units.strip().lower() != "bytes" or not sep or not all(map(_valid_part, parts)):
        return False
    unsatisfiable = ApiError(
        416, f"Range {header[:100]!r} not satisfiable", headers={"Content-Range": f"bytes */{size}"}
    )
    if size == 0 or len(parts) > MAX_RANGES:
        raise unsatisfiable
    for part in parts:
        start, _, end = (x.strip() for x in part.partition("-"))
        if (not start and int(end) == 0) or (start and int(start) >= size):
            raise unsatisfiable
    return True


class _FileResponse(FileResponse):
    """A FileResponse that can be told to ignore the request's ``Range`` header."""

    def __init__(self, *args: Any, ignore_range: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.ignore_range = ignore_range

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.ignore_range:
            headers = [(k, v) for k, v in scope["headers"] if k.lower() != b"range"]
            scope = {**scope, "headers": headers}
        await super().__call__(scope, receive, send)


@router.head("/{name:path}", include_in_schema=False)
@router.get(
    "/{name:path}",
    response_class=FileResponse,
    responses={
        200: {"description": "the file; ETag is its SHA-256", "content": DOWNLOAD_CONTENT},
        206: {
            "description": "the requested byte range(s)",
            "content": {**DOWNLOAD_CONTENT, "multipart/byteranges": {"schema": BINARY}},
        },
        304: {"description": "not modified (If-None-Match matched)"},
        **responses(401, 404, 410, 416, 422),
    },
    summary="Download one artifact (ETag, If-None-Match, Range)",
)
def download_artifact(
    job_id: JobId,
    name: Annotated[str, Path(max_length=1000, description="an artifact name from the list")],
    request: Request,
    state: StateDep,
    tenant: TenantDep,
) -> Response:
    entry = next((f for f in job_files(state, tenant, str(job_id)) if f["name"] == name), None)
    if entry is None:
        raise ApiError(404, f"artifact {name[:200]!r} not found", [("name", name[:200])])
    return serve_file(entry, request)


def serve_file(entry: dict[str, Any], request: Request) -> Response:
    path = FsPath(entry["path"])
    if not path.is_file():
        raise ApiError(410, f"artifact {entry['name']!r} is no longer stored")
    etag = f'"{entry["sha256"]}"'
    if_none_match = request.headers.get("if-none-match")
    if if_none_match is not None:
        tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
        if etag in tags or "*" in tags:
            return Response(status_code=304, headers={"ETag": etag})
    size = path.stat().st_size
    range_header = request.headers.get("range")
    honour = range_header is not None and check_range(range_header, size)
    return _FileResponse(
        path,
        media_type=entry["media_type"],
        filename=path.name,
        headers={"ETag": etag, "Cache-Control": "private, no-cache"},
        ignore_range=range_header is not None and not honour,
    )
