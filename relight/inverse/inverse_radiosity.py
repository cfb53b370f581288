"""Stage ``inverse_radiosity``: the light's goniometric and every polygon's reflectance from
one known reflectance (Grosch, Müller, Kresse 2003, sections 2.2-2.3; EQ1 and EQ2).

The light's geometric term is traced over every patch's pixel footprints at the position the
``light_position`` stage found (:mod:`relight.inverse.light_geometry`), then
:func:`relight.inverse.inversion.reconstruct` recovers the intensity samples, the goniometric
and the reflectances from the measured patch radiosities and the form factors.

======================  =========================================================================
``joint_refinement``    refine intensities and reflectances jointly (step 3 of the inversion)
``max_reflectance``     recovered reflectances clamp here
``min_lit_fraction``    share of a patch's footprints that must see the light for EQ1/EQ2
``outer_iterations``    passes re-estimating the unseen patches' radiosity
``unseen_reflectance``  reflectance assumed for polygons no view shows (a number, ``known``
                        or ``mean``)
``extrapolation``       the goniometric's prior beyond the samples (``symmetry``,
                        ``symmetry_taper``, ``taper``) and its ``_taper_deg`` and
                        ``_error_growth_deg``
``seed``                random seed of the light-box samples
======================  =========================================================================

The ``light`` and ``materials`` artifacts are written by :mod:`relight.core.artifacts.light`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    from relight.core.mesh_io import PolygonMesh
    from relight.inverse.definitions import Reconstruction


class InverseRadiosityParams(StageParams):
    joint_refinement: bool = Field(True, description="refine intensities and reflectances jointly")
    max_reflectance: float = Field(
        0.98, gt=0, lt=1, description="recovered reflectances clamp here"
    )
    min_lit_fraction: float = Field(
        0.5, gt=0, le=1, description="share of a polygon's patches lit for EQ2 to use it"
    )
    outer_iterations: int = Field(4, ge=1, le=20, description="passes re-estimating unseen patches")
    unseen_reflectance: Annotated[float, Field(ge=0, le=1)] | Literal["known", "mean"] = Field(
        0.7,
        description="reflectance assumed for polygons no view shows (or 'known', 'mean')",
    )
    full_lit_fraction: float = Field(
        0.9, gt=0, le=1, description="lit fraction of a patch whose intensity samples are preferred"
    )
    min_sample_share: float = Field(
        0.05,
        ge=0,
        lt=1,
        description="direct share of a lit patch's radiosity for it to give a sample",
    )
    min_direct_share: float = Field(
        0.1, ge=0, lt=1, description="median direct share below which a polygon is flagged"
    )
    joint_neighbours: int = Field(
        8, ge=2, le=64, description="neighbours of the joint refinement's local linear fits"
    )
    extrapolation: Literal["symmetry", "symmetry_taper", "taper"] = Field(
        "taper",
        description="prior beyond the samples: fill from the detected symmetry and hold the "
        "level ('symmetry'), fill and fade ('symmetry_taper'), or fade only ('taper')",
    )
    extrapolation_taper_deg: float = Field(
        20.0,
        gt=0,
        le=180,
        description="the *taper priors fade the goniometric to 0 over this beyond coverage, deg",
    )
    extrapolation_error_growth_deg: float = Field(
        30.0,
        gt=0,
        le=180,
        description="an assumed direction's error reaches its value this far beyond, deg",
    )
    fill_uncertainty: float = Field(
        0.3, ge=0, le=10, description="relative error assumed for forward-filled radiosities"
    )
    seed: int = Field(0, description="random seed of the light-box samples")


@stage(
    name="inverse_radiosity",
    version="4",  # the extrapolation prior: symmetry detection, labels, per-direction errors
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
    import math

    import numpy as np

    from relight.core.artifacts.form_factors import load_form_factors
    from relight.core.artifacts.geometry import load_geometry
    from relight.core.artifacts.json_files import read_json
    from relight.core.artifacts.light import load_light_position, write_light, write_materials
    from relight.core.artifacts.patches import load_patches
    from relight.core.light import Light
    from relight.inverse.definitions import InverseOptions, InverseRadiosityError
    from relight.inverse.inversion import reconstruct
    from relight.inverse.light_geometry import light_geometry
    from relight.inverse.patch_measurement import load_patch_radiosity
    from relight.transport.raycast import RayCaster

    prm = ctx.params
    t0 = time.perf_counter()
    patches = load_patches(ctx.input("patches"))
    measured = load_patch_radiosity(ctx.input("patch_radiosity"))
    F, row_err = load_form_factors(ctx.input("form_factors"))
    if measured.B.shape[0] != len(patches) or F.shape != (len(patches), len(patches)):
        raise StageFailure(
            f"patches ({len(patches)}), patch_radiosity ({measured.B.shape[0]}) and "
            f"form_factors {F.shape} disagree: were they made from the same patches?"
        )
    estimate = load_light_position(ctx.input("light_position"))
    known = read_json(ctx.input("known") / "known_reflectance.json", "known_reflectance")
    mesh = load_geometry(ctx.input("geometry"))
    cameras = ctx.input("cameras") if ctx.has_input("cameras") else None
    k_known = _known_polygon(known, mesh, cameras)

    # Trace the light's geometric term over every patch's pixel footprints
    caster = RayCaster(patches.vertices, patches.triangles)
    geo = light_geometry(
        patches, caster, estimate.position_in_world, measured.point_offsets, measured.points,
        rng=np.random.default_rng(prm.seed), extent_m=estimate.extent_m,
    )  # fmt: skip
    ctx.progress(0.3, "light geometry")
    options = InverseOptions(
        min_lit_fraction=prm.min_lit_fraction,
        max_reflectance=prm.max_reflectance,
        joint=prm.joint_refinement,
        outer_iterations=prm.outer_iterations,
        unseen_reflectance=prm.unseen_reflectance,
        full_lit_fraction=prm.full_lit_fraction,
        min_sample_share=prm.min_sample_share,
        min_direct_share=prm.min_direct_share,
        joint_neighbours=prm.joint_neighbours,
        extrapolation=prm.extrapolation,
        extrapolation_taper_deg=prm.extrapolation_taper_deg,
        extrapolation_error_growth_deg=prm.extrapolation_error_growth_deg,
        fill_uncertainty=prm.fill_uncertainty,
    )
    try:
        rec = reconstruct(
            patches, measured.B, math.pi * measured.L_stderr, measured.seen, np.asarray(F), geo,
            k_known, np.asarray(known["rgb"], dtype=np.float64), options, F_row_stderr=row_err,
        )  # fmt: skip
    except InverseRadiosityError as exc:
        raise StageFailure(f"inverse_radiosity: {exc}") from None
    ctx.progress(0.9, "write light and materials")
    light = Light.make(
        estimate.position_in_world, estimate.extent_m, rec.goniometric, rec.luminaire_from_world
    )
    write_light(ctx.output("light"), light, rec, patches, estimate)
    write_materials(ctx.output("materials"), rec, patches.polygon_names)
    ctx.figures.update(
        _figures(rec, patches.polygon_names), seconds_inverse=time.perf_counter() - t0
    )


def _known_polygon(known: dict, mesh: PolygonMesh, cameras_tree: Path | None) -> int:
    """Index of the polygon of known reflectance: named, or the one most pixels inside the
    given image polygon see."""
    from relight.core.artifacts.cameras import load_camera_model
    from relight.inverse.definitions import InverseRadiosityError
    from relight.inverse.known_polygon import outlined_polygon

    if known.get("polygon") is not None:
        try:
            return mesh.polygon_index(known["polygon"])
        except KeyError as exc:
            raise StageFailure(f"known_reflectance.polygon: {exc.args[0]}") from None
    if cameras_tree is None:
        raise StageFailure("known_reflectance.pixels needs the cameras artifact")
    cam = load_camera_model(cameras_tree).get(known["view"])
    if cam is None:
        raise StageFailure(f"known_reflectance.view: no view {known['view']!r} in the cameras")
    try:
        return outlined_polygon(mesh, cam, known["pixels"])
    except InverseRadiosityError as exc:
        raise StageFailure(str(exc)) from None


def _figures(rec: Reconstruction, names: list[str]) -> dict:
    """The report's figures of a reconstruction."""
    import numpy as np

    return dict(
        samples=int(len(rec.sample_patch)),
        polygons_direct=[names[k] for k, s in enumerate(rec.status) if s in ("known", "direct")],
        polygons_indirect=[names[k] for k, s in enumerate(rec.status) if s == "indirect"],
        polygons_unseen=[names[k] for k, s in enumerate(rec.status) if s == "unseen"],
        propagation_order=list(rec.order),
        clamped=rec.clamped,
        joint_roughness=rec.roughness,
        outer_iterations=rec.iterations,
        last_reflectance_change=rec.rho_change,
        goniometric_fit_rms_relative=float(rec.goniometric.fit.rms_relative),
        covered_solid_angle_sr=float(rec.goniometric.fit.covered_solid_angle_sr),
        median_sample_relative_stderr=float(
            np.median(rec.sample_stderr / np.maximum(rec.sample_intensity, 1e-30))
        ),
    )
