"""Object insertion: the Pixel Data Array, the pixel-shaft hierarchy, and differential
rendering of inserted objects (issue 5; paper sections 3 and 4)."""

from __future__ import annotations

from pydantic import Field

from pipeline.stage import SceneFacts, StageContext, StageParams, stage


def _needs_render(facts: SceneFacts) -> str | None:
    return None if "render.view" in facts.provided else "no render in the bundle"


class PixelDataParams(StageParams):
    shadow_rays: int = Field(64, ge=1, le=1024, description="shadow rays per pixel, first pass")
    block_size: int = Field(
        8, ge=1, le=64, description="leaf pixel-block size of the shaft hierarchy"
    )


@stage(
    name="pixel_data",
    version="1",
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
    raise NotImplementedError("Pixel Data Array (issue 5)")


class InsertParams(StageParams):
    adaptive: bool = Field(False, description="choose shadow rays per pixel from the variance")


@stage(
    name="insert_objects",
    version="1",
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
    raise NotImplementedError("object insertion (issue 5)")
