"""Stage ``light_position``: annotated shadow pixels -> the light's position (section 2.4).

Annotated shadow pixels become 3D shadow lines and planes through the geometry
(:mod:`relight.light.shadow_annotations`), the least-squares light position nearest them and
its maximum-likelihood polish in the image (:mod:`relight.light.annotation_fit`), then the
photometric refinement from the photographs' shadows (:mod:`relight.light.refine`).

=======================  ======================================================================
``loss``                 robust loss of the 3D fit: ``huber``, ``cauchy`` or ``linear``
``annotation_noise_px``  expected annotation noise, pixels (the fits' weights)
``photometric``          refine the position from the photographs' shadows
``seed``                 random seed of the photometric refinement
=======================  ======================================================================

``light_position.json`` (:mod:`relight.core.artifacts.light`): ``position``, ``std_m`` and
``covariance_m2`` of the final answer, ``extent``, ``source`` (``fit`` or
``fit+photometric``), and the blocks ``fit`` (3D), ``image_fit`` (None if it failed:
``image_fit_error`` says why) and ``refinement``.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING, Literal

from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    from relight.light.annotation_fit import AnnotationFit
    from relight.light.refine import LightRefinement
    from relight.light.shadow_annotations import AnnotationScene

logger = logging.getLogger(__name__)


class LightPositionParams(StageParams):
    loss: Literal["huber", "cauchy", "linear"] = Field("huber", description="robust loss")
    annotation_noise_px: float = Field(0.5, gt=0, description="expected annotation noise, pixels")
    photometric: bool = Field(True, description="refine the position from the photos' shadows")
    seed: int = Field(0, description="random seed of the photometric refinement")
    tile_px: int = Field(8, ge=2, le=256, description="refinement group size, pixels")
    coarse_tile_px: int = Field(32, ge=2, le=512, description="coarse grid search group size, px")
    window_px: int = Field(8, ge=1, le=256, description="half-size of annotated-pixel windows, px")
    dilate_px: int = Field(3, ge=0, le=64, description="dilation of the light-change region, px")
    region_samples: int = Field(
        32, ge=1, le=4096, description="light positions sampled to find that region"
    )
    search_sigma: float = Field(
        4.0, gt=0, le=100, description="search radius, in initial standard deviations"
    )
    diff_step_m: float = Field(
        0.003, gt=0, le=1, description="Fisher information's central-difference step, metres"
    )
    edge_chi2: float = Field(
        25.0, ge=0, description="chi^2 drop a group needs to count as a shadow edge"
    )
    bootstrap: int = Field(200, ge=0, le=10000, description="bootstrap replicates (0: none)")
    max_pixels: int = Field(100_000, ge=100, description="cap on the pixels used")
    max_evaluations: int = Field(
        600, ge=10, le=100_000, description="Nelder-Mead's objective evaluations per run"
    )


@stage(
    name="light_position",
    version="5",  # non-convergence of the fit is in its warnings (v4: image-space ML fit prior)
    inputs={
        "annotations": "light.annotations",
        "cameras": "cameras",
        "geometry": "geometry",
        "hdr": "hdr",
    },
    outputs=("light.position",),
    params=LightPositionParams,
    libraries=("embreex", "numpy", "scipy"),
)
def light_position(ctx: StageContext) -> None:
    """Least-squares point nearest all shadow lines and planes, with its covariance."""
    from relight.core.artifacts.cameras import load_camera_model
    from relight.core.artifacts.geometry import load_geometry
    from relight.core.artifacts.json_files import read_json
    from relight.core.artifacts.light import write_light_position
    from relight.light.annotation_fit import fit_annotations
    from relight.light.shadow_annotations import (
        AnnotationError,
        AnnotationScene,
        constraint_candidates,
    )
    from relight.light.shadow_constraints import LightFitError

    prm = ctx.params
    annotations = read_json(
        ctx.input("annotations") / "light_annotations.json", "light.annotations"
    )
    scene = AnnotationScene(
        load_geometry(ctx.input("geometry")), load_camera_model(ctx.input("cameras"))
    )
    try:
        line_options, plane_options = constraint_candidates(
            annotations, scene, prm.annotation_noise_px
        )
        found = fit_annotations(line_options, plane_options, prm.loss, prm.annotation_noise_px)
    except AnnotationError as exc:
        raise StageFailure(str(exc)) from None
    except LightFitError as exc:
        raise StageFailure(f"light: {exc}") from None
    for warning in found.fit.warnings:  # the chosen fit's (the combinations tried log at info)
        logger.warning("light position fit: %s", warning)
    refined = _refine(ctx, scene, annotations, found) if prm.photometric else None
    if refined is not None:
        ctx.figures.update(_refinement_figures(refined))
    write_light_position(
        ctx.output("light.position"), _document(found, annotations.get("extent"), refined)
    )
    ctx.figures.update(_fit_figures(found))


def _refine(
    ctx: StageContext, scene: AnnotationScene, annotations: dict, found: AnnotationFit
) -> LightRefinement:
    """Photometric refinement: the position whose predicted shadows match the photos'."""
    import numpy as np

    from relight.core.artifacts.hdr import read_view_photo
    from relight.light.refine import RefineOptions, refine_light_position
    from relight.light.shadow_annotations import annotation_windows

    names = list(scene.cameras)
    views = [
        (scene.cameras[n], read_view_photo(ctx.input("hdr"), n, scene.cameras[n])) for n in names
    ]
    return refine_light_position(
        found.position,
        found.covariance,
        views,
        scene.caster,
        scene.mesh,
        light_extent=annotations.get("extent"),
        annotations=annotation_windows(annotations, names),
        rng=np.random.default_rng(ctx.params.seed),
        options=RefineOptions(
            **{f.name: getattr(ctx.params, f.name) for f in dataclasses.fields(RefineOptions)}
        ),
    )


def _document(found: AnnotationFit, extent, refined: LightRefinement | None) -> dict:
    """``light_position.json``: the refinement's answer when it converged, else the fit's."""
    import numpy as np

    fit = found.fit
    position, covariance = found.position, found.covariance
    result = {
        "position": [float(x) for x in position],
        "extent": extent,
        "fit": fit.to_json(),
        "image_fit": None if found.image is None else found.image.to_json(),
        "source": "fit",
    }
    if found.image_error:
        result["image_fit_error"] = found.image_error
    if refined is not None:
        position, covariance = refined.position, refined.covariance
        result["refinement"] = refined.to_json()
        result["source"] = "fit+photometric" if refined.converged else "fit"
    result["position"] = [float(c) for c in position]
    result["covariance_m2"] = [[float(c) for c in row] for row in covariance]
    result["std_m"] = [float(s) for s in np.sqrt(np.clip(np.diag(covariance), 0, None))]
    return result


def _refinement_figures(refined: LightRefinement) -> dict:
    return dict(
        refinement_converged=bool(refined.converged),
        determined_directions=int(refined.determined_directions),
        information_ratio=[float(v) for v in refined.information_ratio],
        refined_std_m=[float(s) for s in refined.std_m],
        refinement_why=refined.why,
    )


def _fit_figures(found: AnnotationFit) -> dict:
    fit, image = found.fit, found.image
    return dict(
        rms_distance_m=fit.rms_distance_m,
        condition_number=fit.condition_number,
        std_m=[float(s) for s in fit.std_m],
        lines=fit.lines,
        planes=fit.planes,
        constraints_behind_occluder=int(found.behind),
        combinations_tried=found.tried,
        outliers=int((~fit.inlier).sum()),
        image_fit_rms_px=None if image is None else image.rms_px,
        image_fit_std_m=None if image is None else [float(s) for s in image.std_m],
    )
