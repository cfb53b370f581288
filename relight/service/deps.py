"""FastAPI dependencies as ``Annotated`` aliases: the service state, the tenant behind the
``X-API-Key`` header, the ``Idempotency-Key`` header, and path ids."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any
from uuid import UUID

from fastapi import Depends, Header, Path, Request, Security
from fastapi.security import APIKeyHeader

from relight.service.auth import KeyVerifier
from relight.service.db import Database
from relight.service.errors import ApiError
from relight.service.logs import note_tenant
from relight.service.settings import Settings


@dataclass
class ServiceState:
    """What the endpoints share, built once by the app's lifespan."""

    settings: Settings
    db: Database
    verifier: KeyVerifier
    runner: Any = None
    deliverer: Any = None

    def notify(self) -> None:
        if self.runner is not None:
            self.runner.notify()


def get_state(request: Request) -> ServiceState:
    state: ServiceState | None = getattr(request.app.state, "relight", None)
    if state is None:
        raise ApiError(503, "the service is starting")
    return state


StateDep = Annotated[ServiceState, Depends(get_state)]

api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="The tenant's API key (`relight serve --create-key TENANT` prints one).",
)


def get_tenant(state: StateDep, key: Annotated[str | None, Security(api_key_header)] = None) -> str:
    if not key:
        raise ApiError(401, "missing X-API-Key header", headers={"WWW-Authenticate": "ApiKey"})
    tenant = state.verifier.tenant_of(key)
    if tenant is None:
        raise ApiError(401, "invalid or revoked API key", headers={"WWW-Authenticate": "ApiKey"})
    note_tenant(tenant)
    return tenant


TenantDep = Annotated[str, Depends(get_tenant)]

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=200,
        pattern=r"^[A-Za-z0-9._:\-]+$",
        description="Retrying a request with the same key returns the first result "
        "instead of creating a second resource.",
    ),
]

JobId = Annotated[UUID, Path(description="a job id (as returned by POST /v1/jobs)")]
UploadId = Annotated[UUID, Path(description="an upload id (as returned by POST /v1/uploads)")]
RenderId = Annotated[UUID, Path(description="a render id")]
