"""``/v1/options`` (every stage parameter, the limits, the retention) and ``/healthz``."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import text

from relight.pipeline.executor import plugin_stages
from relight.pipeline.params import describe_params
from relight.pipeline.runner import topological_order
from relight.service.deps import StateDep, TenantDep
from relight.service.errors import ApiError, responses
from relight.service.schemas import HealthPublic, OptionsPublic, ParamPublic, StageInfoPublic

router = APIRouter(tags=["options"])


@router.get(
    "/v1/options",
    response_model=OptionsPublic,
    responses=responses(401),
    summary="Every stage and stage parameter (name, type, default, range, help)",
)
def get_options(state: StateDep, tenant: TenantDep) -> OptionsPublic:
    specs = plugin_stages(state.settings.plugins)
    stages = [
        StageInfoPublic(
            name=spec.name,
            version=spec.version,
            description=spec.description,
            inputs=sorted(spec.all_inputs.values()),
            outputs=list(spec.outputs),
        )
        for spec in topological_order(specs)
    ]
    params = []
    for row in describe_params(specs):
        kind = row.get("type")
        params.append(
            ParamPublic(
                stage=row["stage"],
                name=row["name"],
                type=kind if isinstance(kind, str) else None,
                default=row.get("default"),
                minimum=row.get("minimum"),
                maximum=row.get("maximum"),
                enum=row.get("enum"),
                help=row.get("help") or "",
            )
        )
    return OptionsPublic(
        stages=stages,
        params=params,
        limits=state.settings.limits.model_dump(),
        retention_days=state.settings.retention_days,
        executor=state.settings.executor.split("://")[0],
    )


health_router = APIRouter(tags=["health"])


@health_router.get(
    "/healthz",
    response_model=HealthPublic,
    responses=responses(503),
    summary="Liveness and database reachability",
)
def healthz(state: StateDep) -> HealthPublic:
    try:
        with state.db.reader() as session:
            session.execute(text("SELECT 1"))
    except Exception as exc:
        raise ApiError(503, f"database unreachable ({type(exc).__name__})") from None
    return HealthPublic(
        status="ok",
        database=state.db.engine.dialect.name,
        executor=state.settings.executor.split("://")[0],
        instance=state.settings.instance,
    )
