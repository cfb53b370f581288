"""``/v1/jobs/{id}/renders``: new object insertions into a finished job's photograph.

The request is the bundle's ``render`` section, as JSON, or as a multipart form whose
``placement`` field holds that JSON and whose ``meshes`` files are the object meshes (a
file matches an object when its filename is the object's ``mesh`` path or its last part).
A mesh not sent is taken from the job's bundle. The answer is 202 and a render to poll; the
render runs ``render_run`` on the job's run directory, so every upstream stage is a cache
hit and only the insertion runs.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError
from sqlalchemy import select
from starlette.datastructures import UploadFile

from relight.pipeline.manifest import Manifest
from relight.pipeline.manifest import Render as Placement
from relight.service import idempotency
from relight.service import jobs as ops
from relight.service.db import Render
from relight.service.deps import IdempotencyKey, JobId, RenderId, ServiceState, StateDep, TenantDep
from relight.service.errors import BINARY, ApiError, responses, validation_problems
from relight.service.intake import file_problems, place_problems, view_sizes
from relight.service.limits import check_json_depth
from relight.service.routers.artifacts import serve_file
from relight.service.routers.jobs import load_job
from relight.service.schemas import RenderPublic, RendersPublic
from relight.service.settings import Limits
from relight.service.views import render_public

router = APIRouter(prefix="/v1/jobs/{job_id}/renders", tags=["renders"])

_PLACEMENT_REF = {"$ref": "#/components/schemas/Render"}
_MULTIPART = {
    "type": "object",
    "additionalProperties": False,
    "required": ["placement"],
    "properties": {
        "placement": {"type": "string", "description": "the render section as JSON text"},
        "meshes": {
            "type": "array",
            "items": BINARY,
            "description": "object meshes; filename = the object's mesh path",
        },
    },
}


def _placement(raw: str | bytes, limits: Limits, where: str) -> Placement:
    """The placement from JSON text: depth checked, parsed, the object count checked, then
    validated (422 naming the field). Called in a worker thread: parsing and validating up
    to ``max_json_bytes`` must not hold the event loop."""
    data: Any = check_json_depth(raw, limits.max_json_depth, where)
    objects = data.get("objects") if isinstance(data, dict) else None
    if isinstance(objects, list) and len(objects) > limits.max_render_objects:
        raise ApiError(
            422,
            f"{len(objects)} objects; limit {limits.max_render_objects}",
            [("render.objects", f"at most {limits.max_render_objects}")],
        )
    try:
        return Placement.model_validate(data)
    except ValidationError as exc:
        problems = [(f"render.{w}", m) for w, m in validation_problems(list(exc.errors()))]
        summary = "; ".join(f"{w}: {m}" for w, m in problems[:5])
        raise ApiError(422, f"invalid placement: {summary}", problems) from None


def _save_uploads(files: list[UploadFile], folder: Path) -> dict[str, Path]:
    """Spool uploaded meshes (named by index, never by the client's filename)."""
    saved = {}
    folder.mkdir(parents=True, exist_ok=True)
    for i, upload in enumerate(files):
        target = folder / f"upload-{i}"
        with open(target, "wb") as out:
            shutil.copyfileobj(upload.file, out, 1 << 20)
        saved[upload.filename or f"upload-{i}"] = target
    return saved


def _check_job(state: ServiceState, tenant: str, job_id: str, placement: Placement) -> None:
    """The placement fits the limits and names a view of a succeeded job whose files are
    kept (404, 409, 410 or 422 otherwise)."""
    limits = state.settings.limits
    if len(placement.objects) > limits.max_render_objects:
        raise ApiError(422, f"{len(placement.objects)} objects; limit {limits.max_render_objects}")
    with state.db.reader() as session:
        job = load_job(session, tenant, job_id)
        if job.files_deleted:
            raise ApiError(410, "the job's files were deleted (retention period over)")
        if job.state != "succeeded":
            raise ApiError(409, f"job is {job.state}; renders need a succeeded job")
        views = list(job.bundle.get("views", []))
    if placement.view not in views:
        raise ApiError(
            422, f"unknown view {placement.view!r}", [("render.view", f"views: {views}")]
        )


def _check_place(bundle: Path, placement: Placement) -> None:
    """Every ``place.on`` pixel inside its view's photograph (422 naming the object)."""
    if not any(obj.place is not None for obj in placement.objects):
        return
    manifest = Manifest.model_validate_json((bundle / "scene.json").read_bytes())
    problems = place_problems(placement, view_sizes(manifest, bundle))
    if problems:
        raise ApiError(
            422,
            f"invalid placement: {problems[0]}",
            [(p.where, p.message) for p in problems],
        )


def _mesh_sources(bundle: Path, placement: Placement, uploads: dict[str, Path]) -> dict[str, Path]:
    """Each object's mesh file: the upload named by its mesh path (or that path's last
    part), else the file at that path inside the job's bundle (422 when neither)."""
    sources: dict[str, Path] = {}
    for i, obj in enumerate(placement.objects):
        given = uploads.get(obj.mesh) or uploads.get(PurePosixPath(obj.mesh).name)
        if given is None:
            candidate = (bundle / obj.mesh).resolve()
            if candidate.is_relative_to(bundle) and candidate.is_file():
                given = candidate
        if given is None:
            raise ApiError(
                422,
                f"mesh {obj.mesh!r} of object {obj.name!r} is neither sent nor in the job's bundle",
                [(f"render.objects[{i}].mesh", "not found")],
            )
        sources[obj.mesh] = given
    return sources


def _request_sha(placement: Placement, sources: dict[str, Path]) -> str:
    """The request's fingerprint for its idempotency key: the placement and the meshes' bytes."""
    digest = hashlib.sha256(placement.model_dump_json().encode())
    for rel in sorted(sources):
        digest.update(rel.encode())
        with open(sources[rel], "rb") as f:
            while chunk := f.read(1 << 20):
                digest.update(chunk)
    return digest.hexdigest()


def _write_request(
    target: Path, placement: Placement, sources: dict[str, Path], limits: Limits
) -> None:
    """The render's folder: its meshes (checked against the limits, 422) and placement.json."""
    target.mkdir(parents=True)
    for rel, source in sources.items():
        dest = target / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, dest)
    problems = file_problems(target, limits)
    if problems:
        shutil.rmtree(target, ignore_errors=True)
        raise ApiError(
            422, f"invalid mesh: {problems[0]}", [(p.where, p.message) for p in problems]
        )
    tmp = target / ".placement.json.tmp"
    tmp.write_text(placement.model_dump_json(indent=1, exclude_none=True))
    os.replace(tmp, target / "placement.json")


def _create(
    state: ServiceState,
    tenant: str,
    job_id: str,
    placement: Placement,
    uploads: dict[str, Path],
    key: str | None,
) -> tuple[str, bool]:
    """Check, fingerprint and commit a render request; returns (render id, replayed)."""
    _check_job(state, tenant, job_id, placement)
    folder = ops.job_dir(state.settings, job_id)
    _check_place(folder / "bundle", placement)
    sources = _mesh_sources((folder / "bundle").resolve(), placement, uploads)
    request_sha = _request_sha(placement, sources)
    scope = {"job_id": job_id}
    replay = idempotency.replayed(state, Render, scope, key, request_sha, "render")
    if replay is not None:
        return replay.id, True
    render_id = str(uuid.uuid4())
    target = folder / "renders" / render_id
    _write_request(target, placement, sources, state.settings.limits)
    row = Render(
        id=render_id,
        job_id=job_id,
        tenant_id=tenant,
        placement=placement.model_dump(mode="json", exclude_none=True),
        stages=ops.initial_stages(state.settings.plugins),
        idempotency_key=key,
        request_sha256=request_sha,
    )
    return idempotency.insert_or_replay(
        state, row, scope, "render", lambda: shutil.rmtree(target, ignore_errors=True)
    )


def _get(state: ServiceState, tenant: str, job_id: str, render_id: str) -> Render:
    with state.db.reader() as session:
        load_job(session, tenant, job_id)
        render = session.get(Render, render_id)
        if render is None or render.job_id != job_id:
            raise ApiError(404, "render not found")
        return render


@router.post(
    "",
    status_code=202,
    response_model=RenderPublic,
    responses=responses(400, 401, 404, 409, 410, 413, 415, 422),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": _PLACEMENT_REF},
                "multipart/form-data": {"schema": _MULTIPART},
            },
        }
    },
    summary="Render new object placements into a finished job's photograph",
)
async def create_render(
    job_id: JobId,
    request: Request,
    response: Response,
    state: StateDep,
    tenant: TenantDep,
    idempotency_key: IdempotencyKey = None,
) -> RenderPublic:
    limits = state.settings.limits
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    scratch = state.settings.data / "incoming" / f"render-{uuid.uuid4()}"
    try:
        if content_type == "application/json":
            raw: str | bytes = await request.body()
            where = "body"
            uploads: dict[str, Path] = {}
        elif content_type == "multipart/form-data":
            form = await request.form(
                max_files=limits.max_render_objects,
                max_fields=4,
                max_part_size=limits.max_json_bytes,
            )
            text = form.get("placement")
            if not isinstance(text, str):
                raise ApiError(422, "multipart field 'placement' (JSON text) is required")
            raw, where = text, "placement"
            files = [f for f in form.getlist("meshes") if not isinstance(f, str)]
            if len(files) != len(form.getlist("meshes")):
                raise ApiError(422, "'meshes' must be files", [("meshes", "not a file")])
            uploads = await run_in_threadpool(_save_uploads, files, scratch)
        else:
            raise ApiError(415, "send application/json or multipart/form-data")
        placement = await run_in_threadpool(_placement, raw, limits, where)
        render_id, replayed = await run_in_threadpool(
            _create, state, tenant, str(job_id), placement, uploads, idempotency_key
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    response.headers["Location"] = f"/v1/jobs/{job_id}/renders/{render_id}"
    if replayed:
        response.headers["Idempotent-Replayed"] = "true"
    render = await run_in_threadpool(_get, state, tenant, str(job_id), render_id)
    return render_public(render)


@router.get(
    "",
    response_model=RendersPublic,
    responses=responses(401, 404, 422),
    summary="List a job's renders",
)
def list_renders(job_id: JobId, state: StateDep, tenant: TenantDep) -> RendersPublic:
    with state.db.reader() as session:
        load_job(session, tenant, str(job_id))
        rows = session.execute(
            select(Render).where(Render.job_id == str(job_id)).order_by(Render.created_at)
        ).scalars()
        data = [render_public(r) for r in rows]
    return RendersPublic(data=data, count=len(data))


@router.get(
    "/{render_id}",
    response_model=RenderPublic,
    responses=responses(401, 404, 422),
    summary="Render status, figures and files",
)
def get_render(
    job_id: JobId, render_id: RenderId, state: StateDep, tenant: TenantDep
) -> RenderPublic:
    return render_public(_get(state, tenant, str(job_id), str(render_id)))


@router.head("/{render_id}/image", include_in_schema=False)
@router.get(
    "/{render_id}/image",
    response_class=Response,
    responses={
        200: {
            "description": "the composite: linear HDR (exr) or tone-mapped preview (png)",
            "content": {
                "image/png": {"schema": BINARY},
                "image/x-exr": {"schema": BINARY},
            },
        },
        304: {"description": "not modified (If-None-Match matched)"},
        **responses(401, 404, 409, 410, 416, 422),
    },
    summary="The rendered composite image",
)
def render_image(
    job_id: JobId,
    render_id: RenderId,
    request: Request,
    state: StateDep,
    tenant: TenantDep,
    format: Annotated[Literal["png", "exr"], Query()] = "png",
) -> Response:
    render = _get(state, tenant, str(job_id), str(render_id))
    if render.state == "failed":
        raise ApiError(409, "render failed; it made no image", [("state", render.state)])
    if render.state != "succeeded" or render.index is None:
        raise ApiError(404, f"render is {render.state}; no image yet")
    name = f"render_{render.index}.{format}"
    entry = next((f for f in render.artifacts if f["name"] == name), None)
    if entry is None:
        raise ApiError(404, f"this render made no {format} image ({name})")
    return serve_file(entry, request)
