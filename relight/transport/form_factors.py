"""Stage ``form_factors``: patch-to-patch form factors with visibility, and their errors.

The form factors F_ij of the radiosity equation of Grosch, Müller, Kresse 2003 (section 2.1),
estimated by Monte Carlo with Embree shadow rays and each row normalised to its measured sum
(:func:`relight.transport.form_factor_sampling.form_factors`); written as the
``form_factors`` artifact (:mod:`relight.core.artifacts.form_factors`).

=====================  ================================================================
``samples_far``        Monte Carlo point pairs per far patch pair
``samples_near``       point pairs per near patch pair (analytic point-to-triangle terms)
``near_factor``        a pair is near when its centres are closer than this many times the
                       larger patch diameter
``hemisphere_strata``  m: m x m cosine rays per patch measure its row sum
``ray_offset_m``       shadow rays start and end this far off their patches, metres
``max_patches``        dense form factors up to this many patches (P^2 float32)
``seed``               random seed of the sample points
=====================  ================================================================
"""

from __future__ import annotations

from pydantic import Field

from relight.core.artifacts.form_factors import write_form_factors
from relight.core.artifacts.patches import load_patches
from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage


class FormFactorParams(StageParams):
    samples_far: int = Field(4, ge=2, le=4096, description="MC point pairs per far patch pair")
    samples_near: int = Field(64, ge=2, le=4096, description="MC point pairs per near patch pair")
    near_factor: float = Field(
        2.0,
        gt=0,
        le=100.0,
        description="a pair is near when its centre distance < this x the larger patch diameter",
    )
    hemisphere_strata: int = Field(
        24, ge=1, le=256, description="m: m x m cosine rays per patch measure its row sum"
    )
    ray_offset_m: float = Field(
        1e-4, gt=0, le=0.1, description="shadow rays start and end this far off patches, metres"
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
    import numpy as np

    from relight.transport.form_factor_sampling import FormFactorError
    from relight.transport.form_factor_sampling import form_factors as estimate_form_factors
    from relight.transport.raycast import RayCaster

    p = ctx.params
    patches = load_patches(ctx.input("patches"))
    triangles = np.asarray(patches.vertices)[np.asarray(patches.triangles)]
    caster = RayCaster(patches.vertices, patches.triangles)
    try:
        result = estimate_form_factors(
            triangles,
            caster,
            rng=np.random.default_rng(p.seed),
            normals=np.asarray(patches.normals),
            samples_far=p.samples_far,
            samples_near=p.samples_near,
            near_factor=p.near_factor,
            hemisphere_strata=p.hemisphere_strata,
            ray_offset_m=p.ray_offset_m,
            max_patches=p.max_patches,
        )
    except FormFactorError as exc:
        raise StageFailure(f"form_factors: {exc}") from None
    write_form_factors(ctx.output("form_factors"), result.F, result.row_stderr, result.row_sum)
    ctx.figures.update(
        patches=int(result.F.shape[0]),
        rays=int(result.rays),
        near_pairs=int(result.near_pairs),
        far_pairs=int(result.far_pairs),
        memory_bytes=int(result.memory_bytes),
        row_sum_max=float(result.row_sum.max()),
        row_stderr_max=float(result.row_stderr.max()),
        degenerate_patches=int(result.degenerate.sum()),
    )
