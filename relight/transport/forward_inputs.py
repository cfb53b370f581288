"""What every stage that renders with the forward model reads: the scene mesh and its ray
caster, the patches, the one :class:`relight.core.light.Light` and the reflectance of every
polygon (``radiosity``, ``rerender_check``, ``pixel_data``, ``insert_objects``).

Read: ``geometry`` (the mesh as PLY), ``patches``, ``light`` (written by
``inverse_radiosity``: position, extent, goniometric and luminaire frame in one artifact) and
``materials``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.pipeline.stage import StageContext, StageFailure

if TYPE_CHECKING:
    from relight.core.artifacts.patches import Patches
    from relight.core.light import Light
    from relight.core.mesh_io import PolygonMesh
    from relight.transport.raycast import RayCaster

FORWARD_INPUTS = {
    "geometry": "geometry",
    "patches": "patches",
    "light": "light",
    "materials": "materials",
}
"""The stage inputs :func:`forward_inputs` reads (local name: artifact), for a stage's
declaration: ``inputs={**FORWARD_INPUTS, ...}``."""


@dataclass(frozen=True)
class ForwardInputs:
    """The scene as the forward model sees it.

    Attributes
    ----------
    mesh : PolygonMesh, the scene
    caster : RayCaster over ``mesh`` (occluders, primary rays)
    patches : Patches of the radiosity solution
    light : Light (no sampler yet)
    reflectance : float64 (n_polygons, 3), albedo of each of ``mesh.polygon_names``
    """

    mesh: PolygonMesh
    caster: RayCaster
    patches: Patches
    light: Light
    reflectance: np.ndarray


def forward_inputs(ctx: StageContext) -> ForwardInputs:
    """Mesh, caster, patches, light and per-polygon reflectance of a stage's inputs
    ``geometry``, ``patches``, ``light`` and ``materials``."""
    from relight.core.artifacts.geometry import load_geometry
    from relight.core.artifacts.light import load_light, load_materials
    from relight.core.artifacts.patches import PatchError, load_patches
    from relight.transport.raycast import RayCaster

    mesh = load_geometry(ctx.input("geometry"))
    try:
        patches = load_patches(ctx.input("patches"), mmap=False)
    except PatchError as exc:
        raise StageFailure(f"patches: {exc}") from None
    light = load_light(ctx.input("light"))
    rho = load_materials(ctx.input("materials"), mesh.polygon_names)
    return ForwardInputs(mesh, RayCaster(mesh.vertices, mesh.faces), patches, light, rho)
