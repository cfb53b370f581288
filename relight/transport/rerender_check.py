"""Stage ``rerender_check``: every view re-rendered with the recovered light and materials and
compared with its photograph pixel by pixel, the check of the whole reconstruction.

Grosch, Müller, Kresse 2003, section 2.1 (and the display of section 4): the forward radiosity
solution (the ``radiosity`` artifact) rendered per view by
:func:`relight.transport.render_view.render_view`, its error against the photograph by
:func:`relight.transport.image_errors.image_errors`.

Artifacts written
-----------------
==================================  ========================================================
``rerender/<view>.exr``             the re-rendered view, linear, photo units (float32)
``rerender/<view>_error.exr``       per-pixel relative error against the photo (0 = not compared)
``rerender/<view>.png``             tone-mapped preview of the re-render
``rerender/errors.json``            per view: pixel / block errors, seconds
==================================  ========================================================

Read: the inputs of :func:`relight.transport.forward_inputs.forward_inputs`, ``radiosity``,
``cameras`` (a COLMAP model), ``hdr`` (``<view><ext>``), ``scene.views`` (``views.json``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage
from relight.transport.forward_inputs import FORWARD_INPUTS, ForwardInputs, forward_inputs

if TYPE_CHECKING:
    from relight.core.cameras import ViewCamera
    from relight.transport.indirect import PatchSolution

logger = logging.getLogger(__name__)


class RerenderParams(StageParams):
    shadow_rays: int = Field(16, ge=1, le=1024, description="shadow rays per pixel")
    supersample: int = Field(1, ge=1, le=8, description="sub-pixels per pixel side")
    gather_strata: int = Field(6, ge=1, le=32, description="m: m x m final-gather rays per pixel")
    seed: int = Field(0, description="random seed")


@stage(
    name="rerender_check",
    version="2",  # first implementation
    inputs={
        **FORWARD_INPUTS,
        "radiosity": "radiosity",
        "cameras": "cameras",
        "hdr": "hdr",
        "views": "scene.views",
    },
    outputs=("rerender",),
    params=RerenderParams,
    libraries=("embreex", "OpenImageIO", "pycolmap", "numpy"),
    exports={"rerender/": "check/"},
)
def rerender_check(ctx: StageContext) -> None:
    """Re-render every view with the recovered light and materials; per-pixel relative error."""
    import json

    from relight.core.artifacts.cameras import load_camera_model
    from relight.core.artifacts.json_files import read_json
    from relight.core.artifacts.radiosity import load_radiosity

    scene = forward_inputs(ctx)
    solution = load_radiosity(ctx.input("radiosity"), scene.patches)
    cameras = load_camera_model(ctx.input("cameras"))
    views = read_json(ctx.input("views") / "views.json", "scene.views")["views"]
    out = ctx.output("rerender")
    rng = np.random.default_rng(ctx.params.seed)
    report = {}
    for i, view in enumerate(views):
        name = view["name"]
        if name not in cameras:
            raise StageFailure(f"views[{i}]: {name!r} is not an image of the camera model")
        ctx.progress(i / len(views), f"re-rendering {name}")
        report[name] = _check_view(ctx, scene, solution, cameras[name], out, rng)
    (out / "errors.json").write_text(json.dumps(report, indent=1))
    ctx.figures.update(
        views=len(report),
        pixel_relative_error={k: round(v["pixel_relative_error"], 5) for k, v in report.items()},
        block_relative_error={k: round(v["block_relative_error"], 5) for k, v in report.items()},
    )


def _check_view(
    ctx: StageContext,
    scene: ForwardInputs,
    solution: PatchSolution,
    camera: ViewCamera,
    out: Path,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Re-render one view, write its image, error map and preview; its entry of errors.json."""
    from relight.core.artifacts.hdr import read_view_photo
    from relight.core.imageio import tonemap_preview, write_exr, write_png
    from relight.transport.image_errors import image_errors
    from relight.transport.render_view import render_view

    prm = ctx.params
    name = camera.name
    photo = read_view_photo(ctx.input("hdr"), name, camera)
    try:
        r = render_view(
            camera,
            scene.mesh,
            scene.caster,
            scene.reflectance,
            scene.light,
            solution,
            rng=rng,
            shadow_rays=prm.shadow_rays,
            supersample=prm.supersample,
            gather_strata=prm.gather_strata,
        )
        e = image_errors(r.radiance, photo, valid=r.covered)
    except ValueError as exc:  # RenderError, IndirectError, DirectLightError, ImageCompareError
        raise StageFailure(f"rerender_check: view {name!r}: {exc}") from None
    write_exr(out / f"{name}.exr", r.radiance)
    write_exr(out / f"{name}_error.exr", e.pixel_map)
    write_png(out / f"{name}.png", tonemap_preview(r.radiance))
    logger.info(
        "re-rendered %s: per-pixel relative error %.4f, blocks %.4f", name, e.pixel, e.block
    )
    return {
        "pixel_relative_error": e.pixel,
        "block_relative_error": e.block,
        "block_signed": e.block_signed,
        "block_p90": e.block_p90,
        "block_max": e.block_max,
        "floor": e.floor,
        "pixels_compared": e.pixels,
        "median_relative_stderr": float(
            np.median(r.radiance_stderr / np.maximum(r.radiance, e.floor))
        ),
        "indirect": r.indirect_method,
        "seconds": r.seconds["total"],
    }
