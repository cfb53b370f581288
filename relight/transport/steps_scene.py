"""The scene's geometry as the light transport sees it: polygons, patches, patch radiosities
from the photographs, and patch-to-patch form factors (issues 3 and 4)."""

from __future__ import annotations

from pydantic import Field

from relight.pipeline.stage import StageContext, StageParams, stage


class GeometryParams(StageParams):
    max_faces: int = Field(2_000_000, ge=1, description="largest mesh accepted, triangles")


@stage(
    name="geometry",
    version="1",
    inputs={"source": "geometry.source"},
    outputs=("geometry",),
    params=GeometryParams,
    libraries=("trimesh", "numpy"),
    exports={"geometry/geometry.ply": "geometry.ply"},
)
def geometry(ctx: StageContext) -> None:
    """Load the mesh with its named polygons and write it as PLY with a `polygon` face attribute."""
    from relight.transport.steps_scene_impl import run_geometry

    run_geometry(ctx)


class PatchParams(StageParams):
    target_size_m: float = Field(0.35, gt=0.005, le=10.0, description="patch edge length, metres")


@stage(
    name="patches",
    version="1",
    inputs={"geometry": "geometry"},
    outputs=("patches",),
    params=PatchParams,
    libraries=("trimesh", "numpy"),
)
def patches(ctx: StageContext) -> None:
    """Split every polygon into radiosity patches of the target size."""
    from relight.transport.steps_scene_impl import run_patches

    run_patches(ctx)


class PatchRadiosityParams(StageParams):
    min_pixels: int = Field(4, ge=1, description="pixels a view must show of a patch to count")
    edge_margin_px: int = Field(1, ge=0, le=10, description="pixels dropped near other polygons")
    min_view_cos: float = Field(0.05, ge=0, lt=1, description="grazing views dropped below this")
    max_points: int = Field(64, ge=1, le=4096, description="pixel footprints kept per patch")


@stage(
    name="patch_radiosity",
    version="2",  # first implementation
    inputs={
        "patches": "patches",
        "geometry": "geometry",
        "hdr": "hdr",
        "cameras": "cameras",
        "views": "scene.views",
    },
    outputs=("patch_radiosity",),
    params=PatchRadiosityParams,
    libraries=("embreex", "OpenImageIO", "pycolmap", "numpy"),
)
def patch_radiosity(ctx: StageContext) -> None:
    """Mean HDR radiance of every patch over every view that sees it unoccluded."""
    from relight.inverse.steps_impl import run_patch_radiosity

    run_patch_radiosity(ctx)


class FormFactorParams(StageParams):
    samples_far: int = Field(4, ge=2, le=4096, description="MC point pairs per far patch pair")
    samples_near: int = Field(64, ge=2, le=4096, description="MC point pairs per near patch pair")
    hemisphere_strata: int = Field(
        24, ge=1, le=256, description="m: m x m cosine rays per patch measure its row sum"
    )
    max_patches: int = Field(12_000, ge=1, description="dense form factors up to this many patches")
    seed: int = Field(0, description="random seed of the sample points")


@stage(
    name="form_factors",
    version="2",  # first implementation
    inputs={"patches": "patches", "geometry": "geometry"},
    outputs=("form_factors",),
    params=FormFactorParams,
    libraries=("embreex", "numpy", "scipy"),
)
def form_factors(ctx: StageContext) -> None:
    """Patch-to-patch form factors with Embree visibility, and their standard errors."""
    from relight.transport.steps_scene_impl import run_form_factors

    run_form_factors(ctx)
