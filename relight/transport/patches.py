"""Stage ``patches``: every polygon of the scene cut into radiosity patches.

The radiosity equation of Grosch, Müller, Kresse 2003 (section 2.1) is solved over small
patches of constant radiosity; :func:`relight.transport.patch_split.make_patches` cuts each
polygon into triangles with no edge longer than ``target_size_m``, and the artifact
(:mod:`relight.core.artifacts.patches`) is what the form factors, the patch radiosity, the
inversion and the renders read.

==================  ======================================================================
``target_size_m``   longest patch edge, metres
``max_patches``     refuse to make more patches than this (a memory guard)
==================  ======================================================================
"""

from __future__ import annotations

from pydantic import Field

from relight.core.artifacts.geometry import load_geometry
from relight.core.artifacts.patches import save_patches
from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage


class PatchParams(StageParams):
    target_size_m: float = Field(0.35, gt=0.005, le=10.0, description="patch edge length, metres")
    max_patches: int = Field(
        2_000_000, ge=1, description="refuse to make more patches than this (memory guard)"
    )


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
    from relight.core.artifacts.patches import PatchError
    from relight.transport.patch_split import make_patches

    mesh = load_geometry(ctx.input("geometry"))
    try:
        result = make_patches(mesh, ctx.params.target_size_m, ctx.params.max_patches)
    except PatchError as exc:
        raise StageFailure(f"patches: {exc}") from None
    save_patches(result, ctx.output("patches"))
    ctx.figures.update(patches=int(len(result.areas)), area_m2=float(result.areas.sum()))
