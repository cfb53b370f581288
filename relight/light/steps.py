"""Reconstruction of the light: its position from shadows, then inverse radiosity to a
goniometric and every polygon's reflectance (issue 4; paper sections 2.2-2.4)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relight.pipeline.stage import StageContext, StageParams, stage


class LightPositionParams(StageParams):
    loss: Literal["huber", "cauchy", "linear"] = Field("huber", description="robust loss")
    annotation_noise_px: float = Field(0.5, gt=0, description="expected annotation noise, pixels")
    photometric: bool = Field(True, description="refine the position from the photos' shadows")
    seed: int = Field(0, description="random seed of the photometric refinement")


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
    from relight.light.steps_position import run_light_position

    run_light_position(ctx)


class InverseRadiosityParams(StageParams):
    joint_refinement: bool = Field(True, description="refine intensities and reflectances jointly")
    max_reflectance: float = Field(
        0.98, gt=0, lt=1, description="recovered reflectances clamp here"
    )
    min_lit_fraction: float = Field(
        0.5, gt=0, le=1, description="share of a polygon's patches lit for EQ2 to use it"
    )
    outer_iterations: int = Field(4, ge=1, le=20, description="passes re-estimating unseen patches")
    unseen_reflectance: float | Literal["known", "mean"] = Field(
        0.7, description="reflectance assumed for polygons no view shows"
    )
    seed: int = Field(0, description="random seed of the light-box samples")


@stage(
    name="inverse_radiosity",
    version="3",  # light.json carries the final position's uncertainty
    inputs={
        "patches": "patches",
        "patch_radiosity": "patch_radiosity",
        "form_factors": "form_factors",
        "light_position": "light.position",
        "known": "known_reflectance",
        "geometry": "geometry",
    },
    optional_inputs={"cameras": "cameras"},
    outputs=("light", "materials"),
    params=InverseRadiosityParams,
    libraries=("embreex", "numpy", "scipy"),
    exports={
        "light/light.json": "light.json",
        "light/light.ies": "light.ies",
        "materials/materials.json": "materials.json",
    },
)
def inverse_radiosity(ctx: StageContext) -> None:
    """The goniometric and every polygon's reflectance from one known reflectance (EQ1/EQ2)."""
    from relight.inverse.steps_impl import run_inverse_radiosity

    run_inverse_radiosity(ctx)
