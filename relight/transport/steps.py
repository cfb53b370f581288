"""Forward light transport with the recovered light and materials: the radiosity solution
and the check by re-rendering every view (issues 3 and 4)."""

from __future__ import annotations

from pydantic import Field

from relight.pipeline.stage import StageContext, StageParams, stage


class RadiosityParams(StageParams):
    tolerance: float = Field(1e-5, gt=0, lt=0.1, description="relative error bound of the solve")
    direct_solve_max_patches: int = Field(
        6000, ge=1, description="LU up to this size, GMRES beyond"
    )
    patch_strata: int = Field(4, ge=2, le=16, description="points per patch for its direct light")
    shadow_rays: int = Field(4, ge=2, le=256, description="shadow rays per patch point")
    seed: int = Field(0, description="random seed")


@stage(
    name="radiosity",
    version="2",  # first implementation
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
    from relight.transport.steps_impl import run_radiosity

    run_radiosity(ctx)


class RerenderParams(StageParams):
    shadow_rays: int = Field(16, ge=1, le=1024, description="shadow rays per pixel")
    supersample: int = Field(1, ge=1, le=8, description="sub-pixels per pixel side")
    gather_strata: int = Field(6, ge=1, le=32, description="m: m x m final-gather rays per pixel")
    seed: int = Field(0, description="random seed")


@stage(
    name="rerender_check",
    version="2",  # first implementation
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
    libraries=("embreex", "OpenImageIO", "pycolmap", "numpy"),
    exports={"rerender/": "check/"},
)
def rerender_check(ctx: StageContext) -> None:
    """Re-render every view with the recovered light and materials; per-pixel relative error."""
    from relight.transport.steps_impl import run_rerender_check

    run_rerender_check(ctx)
