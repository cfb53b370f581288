"""Indirect irradiance at surface points, taken from a radiosity solution.

The view renderer of Grosch, Müller, Kresse 2003 (section 4, after Lischinski and Loscos)
recomputes direct light per pixel and takes the indirect light "from the radiosity simulation,
interpolated between the vertex radiosities". This module holds the solution as the renderer
reads it (:class:`PatchSolution`) and that interpolation; the final gather, the renderer's
default, is :mod:`relight.transport.final_gather`.

``interpolate_indirect`` (the paper's)
    E_ind(x) = the patches' indirect irradiance ``E_indirect = F B`` averaged to the patch
    vertices and interpolated linearly over the patch that contains x (``"vertex"``), or that
    patch's own value (``"constant"``). No rays; it inherits the mesh's discretisation: a
    patch that straddles a contact (a box standing on the floor) averages the lit and the
    hidden side, and vertex averages are biased at polygon borders.

=====================  ===============================================================
``E_indirect``         float (N, 3) irradiance, photo radiance units (L = rho/pi (E_dir + E_ind))
``B``                  radiosity = pi x radiance, per RGB channel
=====================  ===============================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from relight.core.artifacts.patches import Patches
from relight.transport.patch_interpolation import interpolate_at, vertex_radiosity
from relight.transport.raycast import RayCaster

NEGATIVE_TOLERANCE = 1e-9
"""Radiosities below -this x max|B| are rejected as a solver or input error."""

Interpolation = Literal["vertex", "constant"]
Secondary = Literal["light", "radiosity"]


class IndirectError(ValueError):
    """Bad input to indirect lighting (shapes, NaN, a solution of other patches)."""


@dataclass(frozen=True)
class PatchSolution:
    """A radiosity solution on patches, ready to be interpolated or gathered from.

    Attributes
    ----------
    patches : Patches
    B : float64 (P, 3)
        Radiosity per patch and RGB channel (pi x radiance), photo radiance units.
    E_indirect : float64 (P, 3)
        Indirect irradiance per patch, ``F @ B`` (what the patch receives from the others).
    reflectance : float64 (P, 3)
        Diffuse albedo of each patch, in [0, 1].
    B_vertex, E_indirect_vertex : float64 (P_v, 3)
        Area-weighted averages at the patch vertices
        (:func:`relight.transport.patch_split.vertex_radiosity`).
    caster : RayCaster
        Embree BVH over the patch triangles (``prim_id`` = patch index).
    """

    patches: Patches
    B: np.ndarray
    E_indirect: np.ndarray
    reflectance: np.ndarray
    B_vertex: np.ndarray = field(init=False, repr=False)
    E_indirect_vertex: np.ndarray = field(init=False, repr=False)
    caster: RayCaster = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = len(self.patches)
        for name in ("B", "E_indirect", "reflectance"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (p, 3):
                raise IndirectError(
                    f"{name} must have shape ({p}, 3) for {p} patches, got {arr.shape}"
                )
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                raise IndirectError(f"{name} is NaN or inf at patch {int(np.argmax(bad))}")
            floor = -NEGATIVE_TOLERANCE * max(float(np.abs(arr).max()), 1e-300)
            if (arr < floor).any():
                i = int(np.argwhere(arr < floor)[0][0])
                raise IndirectError(f"{name} is negative at patch {i}: {arr[i]}")
            object.__setattr__(self, name, np.maximum(arr, 0.0))
        if (self.reflectance > 1).any():
            i = int(np.argwhere(self.reflectance > 1)[0][0])
            raise IndirectError(f"reflectance > 1 at patch {i}: {self.reflectance[i]}")
        object.__setattr__(self, "B_vertex", vertex_radiosity(self.patches, self.B))
        object.__setattr__(
            self, "E_indirect_vertex", vertex_radiosity(self.patches, self.E_indirect)
        )
        object.__setattr__(self, "caster", RayCaster(self.patches.vertices, self.patches.triangles))


def patch_solution(
    patches: Patches, B: np.ndarray, F: np.ndarray, reflectance: np.ndarray
) -> PatchSolution:
    """A :class:`PatchSolution` from radiosities and the form factors they were solved with.

    Parameters
    ----------
    patches : Patches (P patches)
    B : float (P, 3), radiosity; F : float (P, P), form factors; reflectance : (P, 3) or (P,)

    Returns
    -------
    PatchSolution with ``E_indirect = F @ B`` computed in float64.
    """
    F = np.asarray(F)
    p = len(patches)
    if F.shape != (p, p):
        raise IndirectError(f"F must have shape ({p}, {p}) for {p} patches, got {F.shape}")
    B = np.asarray(B, dtype=np.float64)
    if B.shape != (p, 3):
        raise IndirectError(f"B must have shape ({p}, 3), got {B.shape}")
    rho = np.asarray(reflectance, dtype=np.float64)
    if rho.ndim == 1:
        rho = np.repeat(rho[:, None], 3, axis=1)
    return PatchSolution(patches, B, F.astype(np.float64) @ B, rho)


@dataclass(frozen=True)
class IndirectLight:
    """Indirect irradiance at points.

    Attributes
    ----------
    E : float64 (..., 3), photo radiance units
    stderr : float64 (..., 3)
        Standard error of ``E``: Monte Carlo (i.i.d. formula, conservative for strata) for a
        gather; for interpolation the spread between the vertex-interpolated and the patch's
        constant value, an indicator of discretisation error.
    rays : int64 (...)
        Gather rays cast from each point (0 for interpolation).
    """

    E: np.ndarray
    stderr: np.ndarray
    rays: np.ndarray


def interpolate_indirect(
    solution: PatchSolution,
    patch: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    interpolation: Interpolation = "vertex",
) -> IndirectLight:
    """The paper's indirect light: ``E_indirect`` of the patch containing each point.

    Parameters
    ----------
    solution : PatchSolution
    patch : int (N,), patch index of each point, ``-1`` for points on no patch (get 0)
    u, v : float (N,), barycentrics of the point in its patch triangle (Embree's convention)
    interpolation : ``"vertex"`` linear between the vertex averages, or ``"constant"``

    Returns
    -------
    IndirectLight (N,); ``stderr`` = |vertex-interpolated - constant| (a discretisation indicator).
    """
    patch = np.asarray(patch)
    if patch.ndim != 1 or not np.issubdtype(patch.dtype, np.integer):
        raise IndirectError(f"patch must be a 1-D integer array, got {patch.dtype} {patch.shape}")
    if interpolation not in ("vertex", "constant"):
        raise IndirectError(f"interpolation must be 'vertex' or 'constant', got {interpolation!r}")
    on = np.flatnonzero(patch >= 0)
    E = np.zeros((patch.shape[0], 3))
    spread = np.zeros((patch.shape[0], 3))
    if on.size:
        constant = solution.E_indirect[patch[on]]
        linear = interpolate_at(
            solution.patches,
            patch[on],
            np.asarray(u, dtype=np.float64)[on],
            np.asarray(v, dtype=np.float64)[on],
            solution.E_indirect_vertex,
        )
        E[on] = linear if interpolation == "vertex" else constant
        spread[on] = np.abs(linear - constant)
    return IndirectLight(E=E, stderr=spread, rays=np.zeros(patch.shape[0], np.int64))
