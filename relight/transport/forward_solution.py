"""The forward radiosity of a scene with a known light and known reflectances.

Grosch, Müller, Kresse 2003, section 2.1: the direct light ``E`` of every patch (averaged over
stratified points of the patch, shadow rays to the light's jittered grid), then
B = rho (E + F B) by :func:`relight.transport.radiosity_solver.solve_radiosity`. The
``radiosity`` stage, the tests against Mitsuba and the benchmarks all solve it this way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from relight.core.artifacts.patches import Patches
    from relight.core.light import Light
    from relight.transport.indirect import PatchSolution
    from relight.transport.radiosity_solver import RadiositySolution
    from relight.transport.raycast import RayCaster

PATCH_STRATA = 4
"""m: m x m stratified points per patch average its direct irradiance."""


@dataclass(frozen=True)
class ForwardSolution:
    """The forward radiosity of a scene.

    Attributes
    ----------
    solution : PatchSolution (B, E_indirect, reflectance per patch)
    E_direct, E_direct_stderr : float64 (P, 3), patch-averaged direct irradiance
    report : RadiositySolution (residual, error bound, iterations)
    seconds : float, wall time
    """

    solution: PatchSolution
    E_direct: np.ndarray
    E_direct_stderr: np.ndarray
    report: RadiositySolution
    seconds: float


def reflectance_per_patch(
    patches: Patches, polygon_names: Sequence[str], reflectance_per_polygon: np.ndarray
) -> np.ndarray:
    """(P, 3) albedo of each patch from per-polygon values of a mesh's ``polygon_names``."""
    rho = np.asarray(reflectance_per_polygon, dtype=np.float64)
    index = {name: k for k, name in enumerate(polygon_names)}
    missing = [n for n in patches.polygon_names if n not in index]
    if missing:
        raise ValueError(f"no reflectance for the patches' polygons {missing}")
    per_polygon = rho[[index[n] for n in patches.polygon_names]]
    return per_polygon[patches.polygon]


def patch_direct_irradiance(
    patches: Patches,
    light: Light,
    caster: RayCaster,
    *,
    rng: np.random.Generator,
    strata: int = PATCH_STRATA,
    shadow_rays: int = 4,
    ray_offset_m: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Direct irradiance averaged over each patch, the ``E`` of B = rho (E + F B).

    Parameters
    ----------
    patches : Patches (P patches)
    light : the light; its jittered grid is drawn here for ``shadow_rays`` (after the points)
    caster : the scene's ray caster (occluders)
    rng : numpy Generator (points on the patches, the light's precomputed points)
    strata : m >= 2, m x m stratified points per patch
    shadow_rays : shadow rays per point for an extended light (a point light takes one)
    ray_offset_m : metres

    Returns
    -------
    E float64 (P, 3), and its standard error (P, 3) over the points (the spread of the
    direct light over the patch, i.i.d. formula: conservative for strata).
    """
    from relight.core.sampling import stratified_triangle_points
    from relight.transport.direct_light import light_direct_model

    m = int(strata)
    if m < 2:
        raise ValueError(f"strata must be >= 2 to estimate an error, got {strata}")
    n = m * m
    tri = patches.vertices[patches.triangles]
    points = stratified_triangle_points(tri, m, rng).reshape(-1, 3)
    normals = np.repeat(patches.normals, n, axis=0)
    direct = light_direct_model(light, caster, shadow_rays, rng, ray_offset_m)
    E = direct.shade(points, normals, max(int(shadow_rays), 2), np.arange(len(points))).E
    per_point = E.reshape(len(patches), n, 3)
    return per_point.mean(axis=1), per_point.std(axis=1, ddof=1) / np.sqrt(n)


def solve_forward(
    patches: Patches,
    F: np.ndarray,
    rho_patch: np.ndarray,
    light: Light,
    caster: RayCaster,
    *,
    rng: np.random.Generator,
    tol: float = 1e-6,
    direct_max_patches: int | None = None,
    strata: int = PATCH_STRATA,
    shadow_rays: int = 4,
    raise_on_failure: bool = True,
) -> ForwardSolution:
    """Direct light per patch, then B = rho (E + F B) by
    :func:`relight.transport.radiosity_solver.solve_radiosity`.

    Parameters
    ----------
    patches : Patches (P); F : (P, P) form factors; rho_patch : (P, 3) albedo in [0, 1)
    light, caster : the light and the occluders
    rng : numpy Generator
    tol : relative error bound of the solve
    direct_max_patches : LU up to this size, GMRES beyond (None: the solver's default)
    strata, shadow_rays : see :func:`patch_direct_irradiance`
    raise_on_failure : raise :class:`relight.transport.radiosity_solver.RadiositySolverError` if
        not converged

    Returns
    -------
    ForwardSolution
    """
    from relight.transport.indirect import patch_solution
    from relight.transport.radiosity_solver import solve_radiosity

    t0 = time.perf_counter()
    E, E_se = patch_direct_irradiance(
        patches, light, caster, rng=rng, strata=strata, shadow_rays=shadow_rays
    )
    kw = {} if direct_max_patches is None else {"direct_max_patches": int(direct_max_patches)}
    report = solve_radiosity(
        F,
        rho_patch,
        E,
        tol=tol,
        polygon_of_patch=patches.polygon,
        polygon_names=patches.polygon_names,
        raise_on_failure=raise_on_failure,
        **kw,
    )
    solution = patch_solution(patches, report.B, F, rho_patch)
    return ForwardSolution(solution, E, E_se, report, time.perf_counter() - t0)
