"""Stage ``radiosity``: the forward radiosity solution with the recovered light and reflectances.

Grosch, Müller, Kresse 2003, section 2.1: B = rho (E + F B), the direct light ``E`` of every
patch by shadow rays to the light's jittered grid
(:func:`relight.transport.forward_solution.solve_forward`), the system solved to a true error
bound (:mod:`relight.transport.radiosity_solver`). The result is the ``radiosity`` artifact
(:mod:`relight.core.artifacts.radiosity`) that the re-render check and the object insertion
read.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage
from relight.transport.forward_inputs import FORWARD_INPUTS, forward_inputs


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
    inputs={**FORWARD_INPUTS, "form_factors": "form_factors"},
    outputs=("radiosity",),
    params=RadiosityParams,
    libraries=("embreex", "numpy", "scipy"),
)
def radiosity(ctx: StageContext) -> None:
    """Solve B = rho (E + F B) with the recovered light and reflectances."""
    from relight.core.artifacts.form_factors import load_form_factors
    from relight.core.artifacts.radiosity import save_radiosity
    from relight.transport.forward_solution import reflectance_per_patch, solve_forward
    from relight.transport.radiosity_solver import RadiosityInputError, RadiositySolverError

    prm = ctx.params
    scene = forward_inputs(ctx)
    patches = scene.patches
    F, _ = load_form_factors(ctx.input("form_factors"))
    if F.shape != (len(patches), len(patches)):
        raise StageFailure(
            f"form_factors {F.shape} and patches ({len(patches)}) disagree: were they made "
            "from the same patches?"
        )
    try:
        rho_patch = reflectance_per_patch(patches, scene.mesh.polygon_names, scene.reflectance)
        fs = solve_forward(
            patches,
            np.asarray(F),
            rho_patch,
            scene.light,
            scene.caster,
            rng=np.random.default_rng(prm.seed),
            tol=prm.tolerance,
            direct_max_patches=prm.direct_solve_max_patches,
            strata=prm.patch_strata,
            shadow_rays=prm.shadow_rays,
        )
    except (RadiosityInputError, RadiositySolverError, ValueError) as exc:
        # (ValueError: the direct light's errors, a polygon without reflectance)
        raise StageFailure(f"radiosity: {exc}") from None
    save_radiosity(fs, ctx.output("radiosity"))
    rep = fs.report
    ctx.figures.update(
        patches=len(patches),
        method=rep.method,
        relative_error_bound=float(rep.relative_error_bound.max()),
        iterations=int(rep.iterations.max()),
        q=float(rep.q.max()),
        seconds=fs.seconds,
    )
