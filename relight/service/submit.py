"""Creating a job from an uploaded archive (one request, or a committed chunked upload):
check the options, honour the idempotency key, validate the bundle, commit the row, and only
then answer 202. A retried request with the same ``Idempotency-Key`` gets the first job back;
the same key with a different request is a 409."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import uuid
from pathlib import Path
from typing import Any

from relight.pipeline.bundle import BundleError
from relight.pipeline.executor import plugin_stages
from relight.pipeline.params import ParamError, merge, parse_overrides, resolve_params
from relight.service import idempotency
from relight.service import jobs as ops
from relight.service.db import Job
from relight.service.deps import ServiceState
from relight.service.errors import ApiError, bundle_error, param_error
from relight.service.intake import accept_archive
from relight.service.schemas import JobCreate, JobRestart
from relight.service.webhooks import WebhookUrlError, check_url

log = logging.getLogger(__name__)


def resolve_overrides(
    state: ServiceState, params: dict[str, dict[str, Any]], items: list[str]
) -> dict[str, dict[str, Any]]:
    """The overrides of a request, validated against every stage's parameters (422)."""
    try:
        overrides = merge(params, parse_overrides(items))
        resolve_params(plugin_stages(state.settings.plugins), overrides)
    except ParamError as exc:
        raise param_error(exc) from None
    return overrides


def check_webhook(state: ServiceState, spec: JobCreate) -> None:
    if spec.webhook_url is None:
        if spec.webhook_secret is not None:
            raise ApiError(422, "webhook_secret given without webhook_url", [("webhook_url", "")])
        return
    if spec.webhook_secret is None:
        raise ApiError(
            422,
            "webhook_url needs webhook_secret (16+ characters) to sign deliveries",
            [("webhook_secret", "required with webhook_url")],
        )
    try:
        check_url(spec.webhook_url, state.settings.webhook_allow_private)
    except WebhookUrlError as exc:
        raise ApiError(422, f"webhook_url: {exc}", [("webhook_url", str(exc))]) from None


def fingerprint(archive_sha256: str, spec: JobCreate) -> str:
    """What makes two requests 'the same' for an idempotency key."""
    payload = json.dumps({"bundle": archive_sha256, "spec": spec.model_dump()}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def find_replay(state: ServiceState, tenant: str, key: str | None, request_sha: str) -> Job | None:
    """The job an earlier request with this key created (409 if it was another request)."""
    return idempotency.replayed(state, Job, {"tenant_id": tenant}, key, request_sha, "job")


def create_job(
    state: ServiceState,
    tenant: str,
    archive: Path,
    archive_sha256: str,
    spec: JobCreate,
    key: str | None,
) -> tuple[str, bool]:
    """Validate and commit a job; returns (job id, replayed). ``archive`` is consumed."""
    try:
        request_sha = fingerprint(archive_sha256, spec)
        replay = find_replay(state, tenant, key, request_sha)
        if replay is not None:
            return replay.id, True
        check_webhook(state, spec)
        overrides = resolve_overrides(state, spec.params, spec.set)
        job_id = str(uuid.uuid4())
        folder = ops.job_dir(state.settings, job_id)
        try:
            accepted = accept_archive(
                archive, folder / "bundle", state.settings.limits, state.settings.plugins
            )
        except BundleError as exc:
            raise bundle_error(exc) from None
    finally:
        archive.unlink(missing_ok=True)
    job = Job(
        id=job_id,
        tenant_id=tenant,
        name=spec.name,
        params=overrides,
        stages=ops.initial_stages(state.settings.plugins),
        bundle={
            "sha256": accepted.sha256,
            "bytes": accepted.bytes,
            "files": accepted.files,
            "views": [v.name for v in accepted.manifest.views],
        },
        retention_days=state.settings.retention_days,
        idempotency_key=key,
        request_sha256=request_sha,
        webhook_url=spec.webhook_url,
        webhook_secret=spec.webhook_secret,
    )
    return idempotency.insert_or_replay(
        state, job, {"tenant_id": tenant}, "job", lambda: shutil.rmtree(folder, ignore_errors=True)
    )


def restart_overrides(
    state: ServiceState, current: dict[str, dict[str, Any]], body: JobRestart
) -> dict[str, dict[str, Any]]:
    given = resolve_overrides(state, body.params, body.set)
    merged = given if body.replace else merge(current, given)
    return resolve_overrides(state, merged, [])
