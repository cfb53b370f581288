"""Service settings: read once at start-up (command line, then ``RELIGHT_*`` environment
variables) and passed to :func:`relight.service.app.create_app`; nothing reads the
environment later.

Every limit that protects the service from hostile or accidental input lives in
:class:`Limits`, so a test can shrink them and ``/v1/options`` can show them.

Environment variables (all optional)::

    RELIGHT_DATABASE          SQLAlchemy URL (default: SQLite in the data folder)
    RELIGHT_EXECUTOR          local | dask://HOST:PORT
    RELIGHT_WORKERS           local worker processes (default 2)
    RELIGHT_MAX_JOBS          jobs run at once by this instance (default 2)
    RELIGHT_RETENTION_DAYS    how long a finished job's files are kept (default 7)
    RELIGHT_BOOTSTRAP_KEYS    "tenant=key,tenant2=key2": API keys created at start-up
    RELIGHT_INSTANCE          this instance's name (default: the host name)
    RELIGHT_WEBHOOK_ALLOW_PRIVATE  1 to allow webhooks to loopback/private addresses
    RELIGHT_STORE_CAP_BYTES   artifact store size cap for the stage cache (default 50 GiB)
    RELIGHT_STORE_GRACE_SECONDS  nothing used this recently is collected (default 3600)
    RELIGHT_LIMIT_<NAME>      any field of Limits, e.g. RELIGHT_LIMIT_MAX_IMAGE_PIXELS=1000000
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from relight.pipeline.executor import DEFAULT_PLUGINS


class Limits(BaseModel):
    """Limits on what a request may carry (bytes unless named otherwise)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_upload_bytes: int = Field(1 << 30, gt=0, description="one-request bundle upload")
    max_chunked_upload_bytes: int = Field(8 << 30, gt=0, description="declared size, chunked")
    max_part_bytes: int = Field(64 << 20, gt=0, description="one part of a chunked upload")
    max_json_bytes: int = Field(1 << 20, gt=0, description="a JSON request body")
    max_json_depth: int = Field(32, gt=0, description="nesting of a JSON request body")
    max_unpacked_bytes: int = Field(4 << 30, gt=0, description="a bundle once unpacked")
    max_zip_entries: int = Field(2000, gt=0, description="entries of an archive")
    max_bundle_files: int = Field(1000, gt=0, description="files in a bundle")
    max_compression_ratio: float = Field(200.0, gt=1, description="per archive entry")
    max_image_pixels: int = Field(64_000_000, gt=0, description="width x height of an image")
    max_mesh_bytes: int = Field(256 << 20, gt=0, description="one mesh file")
    max_mesh_elements: int = Field(20_000_000, gt=0, description="vertices + faces of a mesh")
    max_render_objects: int = Field(64, gt=0, description="objects in one render request")
    max_render_request_bytes: int = Field(512 << 20, gt=0, description="a render request")


class Settings(BaseModel):
    """Everything the service needs to know, fixed at start-up."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    data: Path = Field(description="data folder: database, uploads, job files, artifact store")
    database: str | None = Field(None, description="SQLAlchemy URL; None: SQLite in data")
    executor: str = Field("local", description="local or dask://HOST:PORT")
    workers: int = Field(2, ge=1, description="local worker processes running stages")
    max_jobs: int = Field(2, ge=1, description="jobs run at once by this instance")
    max_renders: int = Field(2, ge=1, description="renders run at once by this instance")
    max_worker_crashes: int = Field(3, ge=1, description="worker deaths before a stage fails")
    max_resumes: int = Field(50, ge=1, description="server restarts a job survives")
    retention_days: float = Field(7.0, gt=0, description="finished job's files are kept")
    upload_expiry_hours: float = Field(24.0, gt=0, description="uncommitted uploads are kept")
    plugins: tuple[str, ...] = DEFAULT_PLUGINS
    bootstrap_keys: dict[str, str] = Field(default_factory=dict, description="tenant -> key")
    instance: str = Field(default_factory=socket.gethostname)
    run_jobs: bool = Field(True, description="False: an API-only instance")
    poll_seconds: float = Field(0.5, gt=0, description="how often idle runners look for work")
    heartbeat_seconds: float = Field(2.0, gt=0)
    stale_seconds: float = Field(30.0, gt=0, description="a silent instance's jobs are taken")
    janitor_seconds: float = Field(60.0, gt=0)
    store_cap_bytes: int = Field(
        50 << 30, ge=0, description="artifact store size above which cache entries are evicted"
    )
    store_grace_seconds: float = Field(
        3600.0, ge=0, description="trees and cache entries used this recently are never collected"
    )
    webhook_allow_private: bool = False
    webhook_timeout_seconds: float = 5.0
    webhook_backoff_seconds: float = Field(2.0, gt=0, description="first retry delay")
    webhook_max_backoff_seconds: float = 600.0
    webhook_max_attempts: int = Field(10, ge=1)
    limits: Limits = Field(default_factory=Limits)

    @property
    def database_url(self) -> str:
        """The SQLAlchemy URL (``postgresql://`` means psycopg 3)."""
        url = self.database or f"sqlite:///{(self.data / 'relight.db').resolve()}"
        for prefix in ("postgresql://", "postgres://"):
            if url.startswith(prefix):
                return "postgresql+psycopg://" + url[len(prefix) :]
        return url

    @property
    def store_root(self) -> Path:
        return (self.data / "store").resolve()


def _parse_keys(text: str) -> dict[str, str]:
    keys = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        tenant, sep, key = item.partition("=")
        if not sep or not tenant or len(key) < 16:
            raise ValueError(
                "RELIGHT_BOOTSTRAP_KEYS: expected 'tenant=key' items, keys of 16+ characters"
            )
        keys[tenant.strip()] = key.strip()
    return keys


def settings_from(
    args: Any | None = None, env: Mapping[str, str] | None = None, **overrides: Any
) -> Settings:
    """Settings from parsed command-line ``args`` (``host, port, data, database, executor``),
    then the environment, then keyword ``overrides``."""
    env = os.environ if env is None else env
    values: dict[str, Any] = {}
    simple = {
        "RELIGHT_DATABASE": "database",
        "RELIGHT_EXECUTOR": "executor",
        "RELIGHT_WORKERS": "workers",
        "RELIGHT_MAX_JOBS": "max_jobs",
        "RELIGHT_MAX_RENDERS": "max_renders",
        "RELIGHT_RETENTION_DAYS": "retention_days",
        "RELIGHT_INSTANCE": "instance",
        "RELIGHT_POLL_SECONDS": "poll_seconds",
        "RELIGHT_HEARTBEAT_SECONDS": "heartbeat_seconds",
        "RELIGHT_JANITOR_SECONDS": "janitor_seconds",
        "RELIGHT_STORE_CAP_BYTES": "store_cap_bytes",
        "RELIGHT_STORE_GRACE_SECONDS": "store_grace_seconds",
        "RELIGHT_WEBHOOK_BACKOFF_SECONDS": "webhook_backoff_seconds",
        "RELIGHT_WEBHOOK_MAX_ATTEMPTS": "webhook_max_attempts",
    }
    for var, field in simple.items():
        if env.get(var):
            values[field] = env[var]
    if env.get("RELIGHT_WEBHOOK_ALLOW_PRIVATE"):
        values["webhook_allow_private"] = env["RELIGHT_WEBHOOK_ALLOW_PRIVATE"] in ("1", "true")
    if env.get("RELIGHT_BOOTSTRAP_KEYS"):
        values["bootstrap_keys"] = _parse_keys(env["RELIGHT_BOOTSTRAP_KEYS"])
    limits = {
        name: env[f"RELIGHT_LIMIT_{name.upper()}"]
        for name in Limits.model_fields
        if env.get(f"RELIGHT_LIMIT_{name.upper()}")
    }
    if limits:
        values["limits"] = Limits(**limits)
    if args is not None:
        values["data"] = Path(args.data)
        if getattr(args, "database", None):
            values["database"] = args.database
        if getattr(args, "executor", None) and not (
            args.executor == "local" and "executor" in values
        ):
            values["executor"] = args.executor
        if getattr(args, "workers", None):
            values["workers"] = args.workers
    values.update(overrides)
    return Settings(**values)
