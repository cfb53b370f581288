"""Object insertion: the Pixel Data Array, the pixel-shaft hierarchy, and differential
rendering of inserted objects (issue 5; paper sections 3 and 4)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relight.pipeline.stage import SceneFacts, StageContext, StageParams, stage


def _needs_render(facts: SceneFacts) -> str | None:
    return None if "render.view" in facts.provided else "no render in the bundle"


class PixelDataParams(StageParams):
    shadow_rays: int = Field(64, ge=1, le=1024, description="shadow rays per pixel, first pass")
    block_size: int = Field(
        8, ge=1, le=64, description="leaf pixel-block size of the shaft hierarchy"
    )
    indirect: Literal["gather", "vertex", "constant"] = Field(
        "gather", description="indirect light: final gathering, or the paper's vertex interpolation"
    )
    gather_strata: int = Field(6, ge=1, le=32, description="m: m x m final-gather rays per pixel")
    seed: int = Field(0, description="random seed")


@stage(
    name="pixel_data",
    version="4",  # light_intensity: the light's intensity toward each pixel
    inputs={
        "view": "render.view",
        "cameras": "cameras",
        "geometry": "geometry",
        "patches": "patches",
        "radiosity": "radiosity",
        "light": "light",
        "materials": "materials",
        "light_position": "light.position",
    },
    outputs=("pixel_data",),
    params=PixelDataParams,
    needed=_needs_render,
    libraries=("embreex", "numpy"),
)
def pixel_data(ctx: StageContext) -> None:
    """Per pixel: position, normal, polygon, reflectance, direct and indirect light."""
    from relight.insertion.steps_impl import run_pixel_data

    run_pixel_data(ctx)


class InsertParams(StageParams):
    adaptive: bool = Field(False, description="choose shadow rays per pixel from the variance")
    adaptive_min_rays: int = Field(4, ge=1, le=1024, description="rays per pixel before the oracle")
    oracle_rel_stderr: float = Field(
        0.02, gt=0, lt=1, description="the oracle stops at this relative standard error"
    )
    object_rays: int = Field(
        64, ge=1, le=4096, description="rays per object triangle for its form factors"
    )
    gather_rays: int = Field(16, ge=1, le=1024, description="gather rays for changed indirect")
    change_threshold: float = Field(
        3e-3, ge=0, lt=1, description="relative change below which a pixel stays the photo"
    )
    seed: int = Field(0, description="random seed")


@stage(
    name="insert_objects",
    version="4",  # the light's intensity from the Pixel Data Array (float32)
    inputs={
        "request": "render.request",
        "pixel_data": "pixel_data",
        "hdr": "hdr",
        "geometry": "geometry",
        "patches": "patches",
        "form_factors": "form_factors",
        "radiosity": "radiosity",
        "light": "light",
        "materials": "materials",
        "light_position": "light.position",
        "cameras": "cameras",
    },
    outputs=("render",),
    params=InsertParams,
    needed=_needs_render,
    libraries=("embreex", "OpenImageIO", "numpy"),
    exports={
        "render/render.exr": "render_{render_index}.exr",
        "render/render.png": "render_{render_index}.png",
    },
)
def insert_objects(ctx: StageContext) -> None:
    """Differential rendering of the inserted objects into the photograph."""
    from relight.insertion.steps_impl import run_insert_objects

    run_insert_objects(ctx)
