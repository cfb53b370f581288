"""Stage ``patch_radiosity``: every patch's measured radiosity from the HDR photographs.

Grosch, Müller, Kresse 2003, section 2.2: the radiosity ``B = pi L`` of every patch a view
shows, the mean HDR radiance over its pixels (primary rays, unoccluded, away from other
polygons' edges and grazing views), with its standard error and the pixel footprints the
inversion traces the light over (:mod:`relight.inverse.patch_measurement`).

==================  ===========================================================================
``min_pixels``      pixels a view must show of a patch to count
``edge_margin_px``  pixels dropped near other polygons
``min_view_cos``    grazing views dropped below this cosine
``max_points``      pixel footprints kept per patch
==================  ===========================================================================

``patch_radiosity/`` is :func:`relight.inverse.patch_measurement.save_patch_radiosity`.
"""

from __future__ import annotations

from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage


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
    from relight.core.artifacts.cameras import load_camera_model
    from relight.core.artifacts.hdr import read_view_photo
    from relight.core.artifacts.json_files import read_json
    from relight.core.artifacts.patches import load_patches
    from relight.inverse.patch_measurement import (
        PatchRadiosityError,
        ViewImage,
        measure_patch_radiosity,
        save_patch_radiosity,
    )

    prm = ctx.params
    patches = load_patches(ctx.input("patches"))
    cameras = load_camera_model(ctx.input("cameras"))
    listed = read_json(ctx.input("views") / "views.json", "scene.views")["views"]
    view_names = [v["name"] for v in listed]
    views = []
    for i, name in enumerate(view_names):
        if name not in cameras:
            raise StageFailure(f"views[{i}]: view {name!r} is not in the camera model")
        radiance = read_view_photo(ctx.input("hdr"), name, cameras[name])
        views.append(ViewImage(name, cameras[name], radiance))
        ctx.progress((i + 0.5) / (len(view_names) + 1), f"read {name}")
    try:
        result = measure_patch_radiosity(
            patches,
            views,
            min_pixels=prm.min_pixels,
            edge_margin_px=prm.edge_margin_px,
            min_view_cos=prm.min_view_cos,
            max_points=prm.max_points,
        )
    except PatchRadiosityError as exc:
        raise StageFailure(f"patch_radiosity: {exc}") from None
    save_patch_radiosity(result, ctx.output("patch_radiosity"))
    fig = dict(result.figures)
    for key in ("seen_polygons", "unseen_polygons"):
        fig[key] = list(fig[key])
    ctx.figures.update(fig)
