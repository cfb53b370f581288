"""Object insertion's indirect light: the objects join the radiosity system, solved
incrementally.

Grosch, Müller, Kresse 2003, section 3 (:mod:`relight.insertion.differential` composes it
with the direct light and the objects' own pixels): the objects' triangles join the cached
radiosity system as patches (:mod:`relight.insertion.object_patches`; form factors by rays
from them, the real patches' hidden share by the rays' continuations), the real patches in
their light shadow lose direct light, and the changed system is re-solved from the cached
solution (:func:`relight.transport.radiosity_solver.update_radiosity`). Each pixel's change
is then interpolated from the patches, or final-gathered where an object is close
(:mod:`relight.insertion.pixel_indirect`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse

from relight.core.sampling import cosine_directions_about, stratified_triangle_points
from relight.insertion.direct_visibility import direct_one_sample, direct_visibility
from relight.insertion.inserted_object import InsertionError
from relight.insertion.object_patches import (
    ObjectPatches,
    group_mean,
    object_patches,
    vertex_average,
)
from relight.insertion.request import InsertionScene, InsertionSettings
from relight.insertion.shadow_rays import direct_change
from relight.transport.raycast import CompositeCaster

if TYPE_CHECKING:
    from relight.transport.ray_batches import Hits

logger = logging.getLogger(__name__)

MAX_SYSTEM_BYTES = 2 << 30
"""Largest dense joint radiosity system (real + object patches, float64) insertion builds."""


@dataclass(frozen=True)
class SceneRadiosity:
    """The cached radiosity solution of the real scene that insertion updates.

    Attributes
    ----------
    solution : :class:`relight.transport.indirect.PatchSolution` (patches, B, E_indirect = F B,
        reflectance, vertex averages, Embree BVH over the patches)
    F : float (P, P), the form factors it was solved with
    E_direct : float (P, 3), the patches' direct irradiance it was solved with
    """

    solution: object
    F: np.ndarray
    E_direct: np.ndarray

    def __post_init__(self) -> None:
        p = len(self.solution.patches)
        if np.shape(self.F) != (p, p) or np.shape(self.E_direct) != (p, 3):
            raise InsertionError(
                f"radiosity cache: F must be ({p}, {p}) and E_direct ({p}, 3) for {p} patches, "
                f"got {np.shape(self.F)}, {np.shape(self.E_direct)}"
            )


@dataclass(frozen=True)
class IndirectChange:
    """The change of indirect light the objects make, from the incrementally solved system.

    Attributes
    ----------
    B_object : float64 (G, 3), radiosity of the object patches
    dB : float64 (P, 3), change of the real patches' radiosity
    S_vertex, O_vertex : float64 (P_v, 3) at the real patches' vertices: the change of
        indirect irradiance from the changed radiosity seen as before (``F dB``) and from the
        objects themselves (what they reflect minus what they hide)
    O_stderr : float64 (P, 3), standard error of the patches' object term
    E_indirect_new_vertex : float64 (P_v, 3), the real patches' indirect irradiance with the
        objects, at the vertices
    E_object_indirect : list of float64 (V_m, 3): each object's indirect irradiance at its
        vertices (gathered), and ``E_object_stderr`` per patch (K, 3)
    E_object_direct : float64 (K, 3), mean direct irradiance of the object patches, and
        ``E_object_direct_corner`` (K, 3 corners, 3) near each corner (for interpolation)
    object_patches : the objects' triangles and patches the system was built with
    figures : dict (rays, patches shadowed, solver iterations and error bound, seconds)
    """

    B_object: np.ndarray
    dB: np.ndarray
    S_vertex: np.ndarray
    O_vertex: np.ndarray
    O_stderr: np.ndarray
    E_indirect_new_vertex: np.ndarray
    E_object_indirect: list
    E_object_stderr: np.ndarray
    E_object_direct: np.ndarray
    E_object_direct_corner: np.ndarray
    object_patches: ObjectPatches
    figures: dict


@dataclass(frozen=True)
class _ObjectRays:
    """Step 1's rays: ``nh`` = m x m from every object triangle (stratified points and
    cosine directions), cast at the real patches and the objects.

    Attributes
    ----------
    y, o, d : float64 (K nh, 3): the points, the offset origins, unit directions
    owner : int64 (K nh,), the triangle each ray leaves; hits : their nearest hits
    real : rays reaching the front of a real patch, ``i_real`` (patch) and ``k_real``
        (triangle) of each; j : the patch the ray's continuation through the object meets
        (-1 none), ``seen`` where it meets its front
    onto, onto_k : rays reaching the front of an object triangle, and that triangle
    """

    nh: int
    y: np.ndarray
    o: np.ndarray
    d: np.ndarray
    owner: np.ndarray
    hits: Hits
    real: np.ndarray
    i_real: np.ndarray
    k_real: np.ndarray
    j: np.ndarray
    seen: np.ndarray
    onto: np.ndarray
    onto_k: np.ndarray


def _object_rays(
    sol, op: ObjectPatches, scene: InsertionScene, object_rays: int, rng: np.random.Generator
) -> _ObjectRays:
    """1. Rays from the object patches: what each sees, and what it hides from the real ones."""

    K = len(op)
    m = max(1, math.isqrt(int(object_rays)))
    nh = m * m
    eps = scene.ray_offset_m
    pn = np.asarray(sol.patches.normals, dtype=np.float64)
    y = stratified_triangle_points(op.triangles, m, rng).reshape(-1, 3)
    owner = np.repeat(np.arange(K), nh)
    ny = op.normals[owner]
    d = cosine_directions_about(ny, np.tile(np.arange(nh), K), m, rng)
    o = y + eps * ny
    hits = CompositeCaster(sol.caster, scene.instances).intersect(o, d)
    geom, prim = hits.geom_id, hits.prim_id
    real = np.flatnonzero((geom == 0) & (prim >= 0))
    real = real[np.einsum("ij,ij->i", d[real], pn[prim[real]]) < 0]
    onto = np.flatnonzero(geom > 0)
    onto_k = op.start[geom[onto] - 1] + prim[onto]
    front = np.einsum("ij,ij->i", d[onto], op.normals[onto_k]) < 0
    onto, onto_k = onto[front], onto_k[front]
    behind = sol.caster.intersect(y[real] - eps * ny[real], -d[real])
    j = behind.prim_id
    seen = j >= 0
    seen[seen] = np.einsum("ij,ij->i", -d[real][seen], pn[j[seen]]) < 0
    return _ObjectRays(
        nh, y, o, d, owner, hits, real, prim[real], owner[real], j, seen, onto, onto_k
    )


def _joint_form_factors(
    radiosity: SceneRadiosity, op: ObjectPatches, rays: _ObjectRays
) -> tuple[np.ndarray, scipy.sparse.csr_matrix]:
    """The changed form factors F' of the joint system (real patches first, then the object
    patches) and the hidden share G (P, P) of the real ones. Each ray from triangle f of
    patch g weighs A_f / (nh A_g)."""
    P, G_obj = radiosity.F.shape[0], op.groups
    A_real = np.asarray(radiosity.solution.patches.areas, dtype=np.float64)
    i_real, k_real, j, seen = rays.i_real, rays.k_real, rays.j, rays.seen
    onto, onto_k, owner = rays.onto, rays.onto_k, rays.owner
    w_ray = op.areas / (rays.nh * op.group_area[op.group])
    F_new = np.zeros((P + G_obj, P + G_obj))
    F_new[:P, :P] = radiosity.F
    np.add.at(F_new, (P + op.group[k_real], i_real), w_ray[k_real])
    np.add.at(F_new, (P + op.group[owner[onto]], P + op.group[onto_k]), w_ray[owner[onto]])
    F_new[:P, P:] = F_new[P:, :P].T * op.group_area[None, :] / A_real[:, None]
    g_w = op.areas[k_real[seen]] / (rays.nh * A_real[i_real[seen]])
    G = scipy.sparse.coo_matrix((g_w, (i_real[seen], j[seen])), shape=(P, P)).tocsr().tocoo()
    F_new[G.row, G.col] = np.maximum(F_new[G.row, G.col] - G.data, 0.0)
    G = G.tocsr()
    rows = F_new.sum(axis=1)
    over = rows > 1.0
    F_new[over] /= rows[over, None]
    return F_new, G


def _shadowed_patches(
    patches, scene: InsertionScene, settings: InsertionSettings, rng: np.random.Generator
) -> tuple[np.ndarray, int]:
    """2a. The real patches in the objects' light shadow (their shaft to the light box meets
    an object's box) lose direct light: :func:`direct_change` at ``patch_points`` points
    each. Returns dE per patch (P, 3) and how many were shadowed."""
    from relight.insertion.shafts import boxes_outside, make_shafts

    eps, light = scene.ray_offset_m, scene.light
    tri_real = patches.vertices[patches.triangles]
    lo_obj = np.array([o_.world_box[0] for o_ in scene.objects])
    hi_obj = np.array([o_.world_box[1] for o_ in scene.objects])
    ext = light.drawn().extent / 2
    centre = light.drawn().position
    shafts = make_shafts(
        tri_real.min(axis=1) - 2 * eps,
        tri_real.max(axis=1) + 2 * eps,
        centre - ext - 2 * eps,
        centre + ext + 2 * eps,
    )
    shadowed = np.flatnonzero(~boxes_outside(shafts, lo_obj, hi_obj).all(axis=1))
    dE_patch = np.zeros((len(patches), 3))
    mp = max(1, math.isqrt(int(settings.patch_points)))
    if shadowed.size:
        x = stratified_triangle_points(tri_real[shadowed], mp, rng).reshape(-1, 3)
        xn = np.repeat(np.asarray(patches.normals, np.float64)[shadowed], mp * mp, axis=0)
        keys = (1 << 40) + np.arange(x.shape[0])
        dc = direct_change(
            x, xn, keys, settings.shadow_rays, light, scene.instances, scene.scene, eps
        )
        dE_patch[shadowed] = dc.dE.reshape(shadowed.size, mp * mp, 3).mean(axis=1)
    return dE_patch, int(shadowed.size)


def _objects_direct(
    op: ObjectPatches, scene: InsertionScene, shadow_rays: int
) -> tuple[np.ndarray, np.ndarray]:
    """2b. The object patches' direct light with shadows from everything, at points near each
    corner (to interpolate over the face): (K, 3 corners, 3) and their mean per patch (G, 3)."""
    K = len(op)
    near_corner = np.full((3, 3), 0.05) + 0.85 * np.eye(3)
    yo = np.einsum("ab,kbc->kac", near_corner, op.triangles).reshape(-1, 3)
    keys = (1 << 41) + np.arange(yo.shape[0])
    E_corner = direct_visibility(
        yo,
        np.repeat(op.normals, 3, axis=0),
        keys,
        shadow_rays,
        scene.light,
        scene.everything,
        scene.ray_offset_m,
    )[0].reshape(K, 3, 3)
    return E_corner, group_mean(op, E_corner.mean(axis=1))


def _real_change(
    radiosity: SceneRadiosity, op: ObjectPatches, rays: _ObjectRays, F_new, G, B_new
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The change of the real patches' indirect irradiance, F dB + (objects' light - hidden),
    at the vertices (S, O), and the object term's variance per patch from its per-line
    spread (its Monte Carlo error)."""
    from relight.transport.patch_interpolation import vertex_radiosity

    sol = radiosity.solution
    P = len(sol.patches)
    A_real = np.asarray(sol.patches.areas, dtype=np.float64)
    B_obj = B_new[P:]
    S = np.asarray(radiosity.F, np.float64) @ (B_new[:P] - sol.B)
    O = F_new[:P, P:] @ B_obj - G @ B_new[:P]
    i_real, j, seen = rays.i_real, rays.j, rays.seen
    line_dB = B_obj[op.group[rays.k_real]] - np.where(seen[:, None], B_new[j.clip(0)], 0.0)
    w_line = op.areas[rays.k_real] / (rays.nh * A_real[i_real])
    O_var = np.zeros((P, 3))
    for c in range(3):
        O_var[:, c] = np.bincount(i_real, weights=(w_line * line_dB[:, c]) ** 2, minlength=P)
    return vertex_radiosity(sol.patches, S), vertex_radiosity(sol.patches, O), O_var


def lit_real_points(
    radiosity: SceneRadiosity,
    scene: InsertionScene,
    points: np.ndarray,
    patch: np.ndarray,
    bary: tuple[np.ndarray, np.ndarray],
    keys: np.ndarray,
    E_indirect_vertex: np.ndarray,
) -> np.ndarray:
    """Radiosity (N, 3) of real points a ray hits (patch (N,) and the barycentrics (u, v) in
    it, float32 as cast) with the objects present: rho (one jittered shadow ray's direct
    light + the new indirect light interpolated from ``E_indirect_vertex``)."""
    from relight.transport.patch_interpolation import interpolate_at

    sol = radiosity.solution
    E_dir = direct_one_sample(
        points,
        sol.patches.normals[patch],
        keys,
        scene.light,
        scene.everything,
        scene.ray_offset_m,
    )
    E_ind = interpolate_at(
        sol.patches,
        patch,
        bary[0].astype(np.float64),
        bary[1].astype(np.float64),
        E_indirect_vertex,
    )
    return sol.reflectance[patch] * (E_dir + np.maximum(E_ind, 0.0))


def _gather_objects(
    radiosity: SceneRadiosity,
    scene: InsertionScene,
    op: ObjectPatches,
    rays: _ObjectRays,
    B_obj: np.ndarray,
    E_indirect_vertex: np.ndarray,
) -> tuple[list[np.ndarray], np.ndarray]:
    """4. The objects' indirect irradiance gathered along the rays of step 1 (a real hit's
    light: its direct light by shadow rays plus its new indirect light, interpolated), at
    each object's vertices, and its standard error per triangle."""
    K, nh, real = len(op), rays.nh, rays.real
    value = np.zeros((rays.owner.size, 3))
    if real.size:
        yh = rays.o[real] + rays.hits.t[real, None].astype(np.float64) * rays.d[real]
        value[real] = lit_real_points(
            radiosity,
            scene,
            yh,
            rays.i_real,
            (rays.hits.u[real], rays.hits.v[real]),
            (1 << 42) + np.arange(real.size),
            E_indirect_vertex,
        )
    value[rays.onto] = B_obj[op.group[rays.onto_k]]
    per = value.reshape(K, nh, 3)
    E_obj_ind = per.mean(axis=1)
    E_obj_se = per.std(axis=1, ddof=1) / math.sqrt(nh) if nh > 1 else np.abs(E_obj_ind)
    E_vertex = [
        vertex_average(
            obj.faces,
            op.areas[op.start[k] : op.start[k + 1]],
            E_obj_ind[op.start[k] : op.start[k + 1]],
            len(obj.vertices),
        )
        for k, obj in enumerate(scene.objects)
    ]
    return E_vertex, E_obj_se


def indirect_change(
    radiosity: SceneRadiosity,
    scene: InsertionScene,
    settings: InsertionSettings,
    rng: np.random.Generator,
) -> IndirectChange:
    """Join the objects' patches to the cached radiosity system and solve the change.

    1. From every object patch k, ``object_rays`` cosine-distributed rays (stratified points,
       stratified directions) are cast at the real patches and the objects. A ray reaching
       the front of real patch i gives F_ki (and F_ik = A_k F_ki / A_i by reciprocity); its
       continuation through the object, cast at the real patches alone, names the patch j that
       i saw along that line before: that share of F_ij is now hidden (G_ij, symmetric in
       line space). F'_ij = F_ij - G_ij.
    2. The real patches in the objects' light shadow (their shaft to the light box meets an
       object's box) lose direct light: :func:`direct_change` at ``patch_points`` points each.
       The object patches get their direct light with shadows from everything.
    3. ``B' = rho' (E' + F' B')`` is solved by
       :func:`relight.transport.radiosity_solver.update_radiosity` from the cached solution.
    4. The objects' indirect irradiance is gathered along the rays of step 1 (the light at a
       real hit: its direct light by shadow rays plus its new indirect light, interpolated).

    Settings read: ``object_rays``, ``patch_points``, ``shadow_rays``, ``radiosity_tol``,
    ``max_object_patches``.
    """
    from relight.transport.radiosity_solver import update_radiosity

    t0 = time.perf_counter()
    sol = radiosity.solution
    P = len(sol.patches)
    op = object_patches(scene.objects, settings.max_object_patches)
    if (P + op.groups) ** 2 * 8 > MAX_SYSTEM_BYTES:
        raise InsertionError(
            f"the joint radiosity system of {P} patches and {op.groups} object patches needs "
            f"{(P + op.groups) ** 2 * 8 / 2**30:.1f} GB: use larger patches or fewer object "
            "patches"
        )
    rays = _object_rays(sol, op, scene, settings.object_rays, rng)
    F_new, G = _joint_form_factors(radiosity, op, rays)
    # 2. Direct light: the real patches in the objects' light shadow, and the objects
    dE_patch, n_shadowed = _shadowed_patches(sol.patches, scene, settings, rng)
    E_corner, E_obj = _objects_direct(op, scene, settings.shadow_rays)
    # 3. Solve the joint system from the cached solution
    rho_new = np.concatenate([sol.reflectance, op.group_albedo], axis=0)
    E_new = np.concatenate([np.asarray(radiosity.E_direct, np.float64) + dE_patch, E_obj])
    upd = update_radiosity(sol.B, F_new, rho_new, E_new, tol=settings.radiosity_tol)
    B_new = upd.solution.B
    S_vertex, O_vertex, O_var = _real_change(radiosity, op, rays, F_new, G, B_new)
    E_ind_new_vertex = sol.E_indirect_vertex + S_vertex + O_vertex
    # 4. Gather the objects' indirect light along the rays of step 1
    E_obj_ind, E_obj_se = _gather_objects(radiosity, scene, op, rays, B_new[P:], E_ind_new_vertex)
    figures = {
        "object_triangles": len(op),
        "object_patches": op.groups,
        "object_rays": int(rays.owner.size + rays.real.size),
        "patches_shadowed": n_shadowed,
        "radiosity_iterations": int(upd.solution.iterations.max()),
        "radiosity_error_bound": float(upd.solution.relative_error_bound.max()),
        "seconds": time.perf_counter() - t0,
    }
    logger.info("indirect change: %s", figures)
    return IndirectChange(
        B_object=B_new[P:],
        dB=B_new[:P] - sol.B,
        S_vertex=S_vertex,
        O_vertex=O_vertex,
        O_stderr=np.sqrt(O_var),
        E_indirect_new_vertex=E_ind_new_vertex,
        E_object_indirect=E_obj_ind,
        E_object_stderr=E_obj_se,
        E_object_direct=E_obj,
        E_object_direct_corner=E_corner,
        object_patches=op,
        figures=figures,
    )
