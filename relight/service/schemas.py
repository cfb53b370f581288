"""The REST API's request and response models (schema families ``XCreate`` in,
``XPublic`` out, ``XsPublic{data, count}`` for lists). Every model forbids unknown keys, so a
typo in a request is a 422 naming it, never a silent default."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal
from uuid import UUID

from pydantic import BaseModel, ConfigDict, Field

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
RenderState = Literal["queued", "running", "succeeded", "failed"]
StageStatus = Literal["pending", "running", "ran", "cached", "skipped", "failed", "not run"]
ParamValue = bool | int | float | str | list[bool | int | float | str] | None
StageParamsIn = dict[
    str, dict[str, ParamValue]
]  # {stage: {param: value}}, like ``--set stage.param=value``


class _In(BaseModel):
    """Requests: unknown keys and type coercions ("1" for 1, 0 for false) are errors."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ProblemPublic(_Out):
    where: str = Field(description="the key, file or stage the problem is in")
    message: str


class ErrorPublic(_Out):
    """Every 4xx/5xx answer: what is wrong, and each problem with where it is."""

    detail: str
    problems: list[ProblemPublic] = []


class JobCreate(_In):
    """Options of a new job (the form fields of ``POST /v1/jobs``, the body of a commit)."""

    name: str | None = Field(None, max_length=200, description="a label for people")
    params: StageParamsIn = Field(
        default_factory=dict, description="stage parameter overrides {stage: {param: value}}"
    )
    set: list[str] = Field(
        default_factory=list, max_length=200, description="overrides as STAGE.PARAM=VALUE"
    )
    webhook_url: str | None = Field(
        None, max_length=2000, description="POSTed (HMAC-signed) when the job finishes"
    )
    webhook_secret: str | None = Field(
        None, min_length=16, max_length=256, description="the HMAC-SHA256 key for the webhook"
    )


class JobRestart(_In):
    """Run a finished job again; ``params`` are merged into the job's overrides."""

    params: StageParamsIn = Field(default_factory=dict)
    set: list[str] = Field(default_factory=list, max_length=200)
    replace: bool = Field(False, description="replace the job's overrides instead of merging")


class StagePublic(_Out):
    name: str
    status: StageStatus
    reason: str = ""
    seconds: float = 0.0
    progress: float = Field(0.0, ge=0, le=1)
    message: str = ""
    error: str | None = None
    figures: dict[str, Any] = {}


class RetentionPublic(_Out):
    days: float = Field(description="a finished job's files are kept this long")
    expires_at: dt.datetime | None = Field(description="when they will be deleted")
    files_deleted: bool


class BundlePublic(_Out):
    sha256: str
    bytes: int
    files: int
    views: list[str]


class DeliveryPublic(_Out):
    id: str
    event: str
    state: Literal["pending", "delivered", "failed"]
    attempts: int
    last_error: str | None
    next_attempt_at: dt.datetime | None
    delivered_at: dt.datetime | None


class WebhookPublic(_Out):
    url: str
    deliveries: list[DeliveryPublic]


class JobLinks(_Out):
    self: str
    events: str
    artifacts: str
    renders: str


class JobPublic(_Out):
    id: UUID
    name: str | None
    state: JobState
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    params: dict[str, dict[str, Any]]
    progress: float = Field(ge=0, le=1, description="fraction of stages finished")
    stages: list[StagePublic]
    error: ErrorPublic | None = Field(description="what failed and where, when failed")
    cancel_requested: bool
    attempts: int = Field(description="times a runner started this job")
    resumes: int = Field(description="times it was resumed after a server restart")
    retention: RetentionPublic
    bundle: BundlePublic
    webhook: WebhookPublic | None
    links: JobLinks


class JobsPublic(_Out):
    data: list[JobPublic]
    count: int = Field(description="jobs matching the filter (all pages)")


class UploadCreate(_In):
    """Start a resumable upload of a bundle archive of ``size`` bytes."""

    filename: str = Field(min_length=1, max_length=255)
    size: int = Field(gt=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="of the whole file, lowercase hex")


class UploadPublic(_Out):
    id: UUID
    filename: str
    size: int
    sha256: str
    received: int = Field(description="bytes stored: the offset of the next part")
    parts: int
    state: Literal["open", "committed"]
    created_at: dt.datetime
    expires_at: dt.datetime
    job_id: UUID | None


class ArtifactPublic(_Out):
    name: str = Field(description="download path under /artifacts/")
    stage: str = Field(description="the stage that made it ('run' for the report)")
    size: int
    sha256: str
    media_type: str
    render: int | None = Field(None, description="render index, for a render's files")


class ArtifactsPublic(_Out):
    data: list[ArtifactPublic]
    count: int


class RenderPublic(_Out):
    id: UUID
    job_id: UUID
    state: RenderState
    index: int | None = Field(description="N of render_N.exr / render_N.png")
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    placement: dict[str, Any]
    stages: list[StagePublic]
    figures: dict[str, Any] = Field(description="time, pixels recomputed, error estimate, ...")
    run_seconds: float | None = Field(description="wall time of the insertion run")
    error: ErrorPublic | None
    artifacts: list[ArtifactPublic]


class RendersPublic(_Out):
    data: list[RenderPublic]
    count: int


class ParamPublic(_Out):
    stage: str
    name: str
    type: str | None
    default: Any = None
    minimum: float | None = None
    maximum: float | None = None
    enum: list[Any] | None = None
    help: str = ""


class StageInfoPublic(_Out):
    name: str
    version: str
    description: str
    inputs: list[str]
    outputs: list[str]


class OptionsPublic(_Out):
    stages: list[StageInfoPublic]
    params: list[ParamPublic]
    limits: dict[str, int | float] = Field(
        description="byte, count and pixel limits as integers (a ratio may be fractional)"
    )
    retention_days: float
    executor: str


class HealthPublic(_Out):
    status: Literal["ok"]
    database: str
    executor: str
    instance: str
