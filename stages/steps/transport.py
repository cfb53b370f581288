"""Forward light transport with the recovered light and materials: the radiosity solution
and the check by re-rendering every view (issues 3 and 4)."""

from __future__ import annotations

from pydantic import Field

from pipeline.stage import StageContext, StageParams, stage


class RadiosityParams(StageParams):
    tolerance: float = Field(1e-5, gt=0, lt=0.1, description="relative error bound of the solve")
    direct_solve_max_patches: int = Field(
        6000, ge=1, description="LU up to this size, GMRES beyond"
    )


@stage(
    name="radiosity",
    version="1",
    inputs={
        "patches": "patches",
        "form_factors": "form_factors",
        "light": "light",
        "materials": "materials",
        "light_position": "light.position",
        "geometry": "geometry",
    },
    outputs=("radiosity",),
    params=RadiosityParams,
    libraries=("embreex", "numpy", "scipy"),
)
def radiosity(ctx: StageContext) -> None:
    """Solve B = rho (E + F B) with the recovered light and reflectances."""
    raise NotImplementedError("radiosity stage body (issue 3)")


class RerenderParams(StageParams):
    shadow_rays: int = Field(16, ge=1, le=1024, description="shadow rays per pixel")


@stage(
    name="rerender_check",
    version="1",
    inputs={
        "radiosity": "radiosity",
        "patches": "patches",
        "geometry": "geometry",
        "cameras": "cameras",
        "hdr": "hdr",
        "light": "light",
        "materials": "materials",
        "light_position": "light.position",
        "views": "scene.views",
    },
    outputs=("rerender",),
    params=RerenderParams,
    libraries=("embreex", "OpenImageIO", "numpy"),
    exports={"rerender/": "check/"},
)
def rerender_check(ctx: StageContext) -> None:
    """Re-render every view with the recovered light and materials; per-pixel relative error."""
    raise NotImplementedError("re-render check (issue 4)")
