"""The FastAPI application: ``create_app(settings)`` builds it; its lifespan migrates the
database, stores the bootstrap keys, and starts the runner and the webhook deliverer.

Endpoints (all under ``/v1`` need ``X-API-Key``)::

    POST   /v1/jobs                          multipart bundle upload -> 202 job
    GET    /v1/jobs, /v1/jobs/{id}           list, status (stages, error, retention)
    GET    /v1/jobs/{id}/events              server-sent events of the status
    POST   /v1/jobs/{id}/cancel|restart      cancel; run again with changed parameters
    DELETE /v1/jobs/{id}
    POST   /v1/uploads, PUT .../parts, POST .../commit   resumable upload -> 202 job
    GET    /v1/jobs/{id}/artifacts[/{name}]  list; download (ETag, Range)
    POST   /v1/jobs/{id}/renders             new placements -> 202 render
    GET    /v1/jobs/{id}/renders[/{rid}[/image]]
    GET    /v1/options, /healthz, /openapi.json
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.routing import APIRoute
from sqlalchemy.exc import IntegrityError
from starlette.types import ASGIApp

from relight.pipeline.checked_bundle import shutdown_checker, start_checker
from relight.pipeline.manifest import Render as Placement
from relight.service import errors
from relight.service.access import AccessLogMiddleware
from relight.service.auth import KeyVerifier, store_key
from relight.service.db import Database, migrate
from relight.service.deps import ServiceState
from relight.service.limits import LimitsMiddleware
from relight.service.routers import artifacts, jobs, options, renders, uploads, webapp
from relight.service.runner import Runner
from relight.service.schemas import ErrorPublic
from relight.service.settings import Settings
from relight.service.webhooks import Deliverer

log = logging.getLogger(__name__)
API_VERSION = "1.0.0"


def _operation_id(route: APIRoute) -> str:
    return f"{route.tags[0]}-{route.name}"


def start_service(settings: Settings) -> ServiceState:
    """Folders, schema, bootstrap keys, and the background threads."""
    for sub in ("jobs", "incoming", "uploads", "store"):
        (settings.data / sub).mkdir(parents=True, exist_ok=True)
    migrate(settings.database_url)
    db = Database(settings.database_url)
    for tenant, key in settings.bootstrap_keys.items():
        for attempt in range(3):  # another instance may insert the same tenant meanwhile
            try:
                with db.session() as session:
                    store_key(session, tenant, key)
                break
            except IntegrityError:
                if attempt == 2:
                    raise
    start_checker(settings.plugins)  # ready before /healthz answers: no cold first upload
    state = ServiceState(settings=settings, db=db, verifier=KeyVerifier(db))
    state.deliverer = Deliverer(settings, db)
    state.deliverer.start()
    if settings.run_jobs:
        state.runner = Runner(settings, db)
        state.runner.on_finish = state.deliverer.wake
        state.runner.start()
    return state


def stop_service(state: ServiceState) -> None:
    if state.runner is not None:
        state.runner.stop()
    if state.deliverer is not None:
        state.deliverer.stop()
    shutdown_checker()
    state.db.dispose()


def _openapi(app: FastAPI) -> Any:
    """The generated schema plus the placement models the render endpoint reads by hand."""

    def build() -> dict[str, Any]:
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            schema = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model, name in ((Placement, "Render"), (ErrorPublic, "ErrorPublic")):
                extra = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for sub, definition in extra.pop("$defs", {}).items():
                    components.setdefault(sub, definition)
                components.setdefault(name, extra)
            app.openapi_schema = schema
        return app.openapi_schema

    return build


def create_app(settings: Settings) -> FastAPI:
    """The application for these settings (nothing starts until its lifespan runs)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state = await run_in_threadpool(start_service, settings)
        app.state.relight = state
        try:
            yield
        finally:
            app.state.relight = None
            await run_in_threadpool(stop_service, state)

    app = FastAPI(
        title="relight",
        version=API_VERSION,
        description="Upload photo sets, poll jobs, fetch cached artifacts, request re-renders.",
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
        docs_url=None,  # /docs and /redoc come from routers/webapp.py, served locally
        redoc_url=None,
    )
    errors.install(app)
    app.include_router(options.health_router)
    app.include_router(jobs.router)
    app.include_router(uploads.router)
    app.include_router(artifacts.router)
    app.include_router(renders.router)
    app.include_router(options.router)
    app.include_router(webapp.router)
    app.add_middleware(LimitsMiddleware, limits=settings.limits)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    build_stack = app.build_middleware_stack

    def build_with_access_log() -> ASGIApp:
        """Starlette's stack (its 500 handler outermost) inside the access log."""
        return AccessLogMiddleware(build_stack())

    app.build_middleware_stack = build_with_access_log  # type: ignore[method-assign]
    return app
