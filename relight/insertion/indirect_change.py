"""Object insertion's indirect light: the objects join the radiosity system, solved
incrementally, and each pixel's change of indirect light.

Grosch, Müller, Kresse 2003, section 3 (:mod:`relight.insertion.differential` composes it with the
direct
light and the objects' own pixels): the objects' triangles join the cached radiosity system
as patches (form factors by rays from them, the real patches' hidden share by the rays'
continuations), the real patches in their light shadow lose direct light, the changed system
is re-solved from the cached solution
(:func:`relight.transport.radiosity_solver.update_radiosity`), and each
pixel's change is interpolated from the patches, or final-gathered where an object is close.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse

from relight.core.sampling import cosine_directions_about, tangent_frames
from relight.insertion.antialias import interpolate_faces
from relight.insertion.inserted_object import InsertedObject, InsertionError, bounding_spheres
from relight.insertion.shadow_rays import (
    LightModel,
    check_points,
    direct_change,
    direct_one_sample,
    direct_visibility,
)
from relight.transport.raycast import CompositeCaster, ObjectInstance, RayCaster

logger = logging.getLogger(__name__)

GATHER_RAYS_PER_CHUNK = 1 << 20
"""Final-gather rays traced (and lit) per batch near the objects."""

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
class ObjectPatches:
    """The inserted objects' triangles (world frame) and the radiosity patches they form.

    Every triangle is its own patch unless the objects have more than ``max_patches``
    triangles: then each object's triangles are grouped, in Morton order of their centroids,
    into patches of neighbouring triangles (one radiosity per group).

    Attributes
    ----------
    triangles : float64 (K, 3, 3) metres; normals : float64 (K, 3) unit, outward
    areas : float64 (K,) m^2; albedo : float64 (K, 3)
    start : int64 (M + 1,): object m owns triangles start[m]:start[m+1] (its faces in order)
    group : int64 (K,): the patch of each triangle; ``group_area`` (G,) m^2 and
        ``group_albedo`` (G, 3) per patch
    """

    triangles: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    albedo: np.ndarray
    start: np.ndarray
    group: np.ndarray
    group_area: np.ndarray
    group_albedo: np.ndarray

    def __len__(self) -> int:
        return int(self.areas.shape[0])

    @property
    def groups(self) -> int:
        return int(self.group_area.shape[0])


def _morton_groups(centroids: np.ndarray, n_groups: int) -> np.ndarray:
    """Group labels (K,) in [0, n_groups): runs of the Morton order of the centroids."""
    lo, hi = centroids.min(axis=0), centroids.max(axis=0)
    q = ((centroids - lo) / np.maximum(hi - lo, 1e-12) * 1023).astype(np.uint64)
    code = np.zeros(len(centroids), np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    label = np.empty(len(centroids), np.int64)
    for g, chunk in enumerate(np.array_split(np.argsort(code, kind="stable"), n_groups)):
        label[chunk] = g
    return label


def object_patches(objects: list[InsertedObject], max_patches: int = 4000) -> ObjectPatches:
    """The objects' triangles and patches (zero-area triangles are kept with area 0)."""
    tri = np.concatenate([o.world_triangles for o in objects], axis=0)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, length[:, None], out=np.zeros_like(cross), where=length[:, None] > 0)
    albedo = np.concatenate([np.repeat(o.albedo[None], len(o.faces), 0) for o in objects])
    counts = [len(o.faces) for o in objects]
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    areas = 0.5 * length
    K = int(start[-1])
    group = np.arange(K)
    if K > max_patches:
        # Group each object's triangles, as many groups as its share of the budget
        group = np.empty(K, np.int64)
        offset = 0
        for m, n in enumerate(counts):
            n_groups = max(1, min(n, int(max_patches * n / K)))
            sl = slice(start[m], start[m + 1])
            group[sl] = offset + _morton_groups(tri[sl].mean(axis=1), n_groups)
            offset += n_groups
    n_groups = int(group.max()) + 1
    group_area = np.bincount(group, weights=areas, minlength=n_groups)
    first = np.unique(group, return_index=True)[1]
    return ObjectPatches(tri, normals, areas, albedo, start, group, group_area, albedo[first])


def _group_mean(op: ObjectPatches, values: np.ndarray) -> np.ndarray:
    """Area-weighted mean (G, C) over each object patch of per-triangle values (K, C)."""
    w = op.areas[:, None] * values
    out = np.stack(
        [
            np.bincount(op.group, weights=w[:, c], minlength=op.groups)
            for c in range(values.shape[1])
        ],
        axis=1,
    )
    return out / np.maximum(op.group_area, 1e-300)[:, None]


def vertex_average(faces: np.ndarray, areas: np.ndarray, values: np.ndarray, n_vertices: int):
    """Area-weighted average of per-face values (F, C) at the vertices, float64 (V, C)."""
    w = np.repeat(np.asarray(areas, dtype=np.float64), 3)
    idx = np.asarray(faces).ravel()
    total = np.bincount(idx, weights=w, minlength=n_vertices)
    vals = np.repeat(np.asarray(values, dtype=np.float64), 3, axis=0)
    out = np.stack(
        [
            np.bincount(idx, weights=w * vals[:, c], minlength=n_vertices)
            for c in range(vals.shape[1])
        ],
        axis=1,
    )
    return np.divide(out, total[:, None], out=np.zeros_like(out), where=total[:, None] > 0)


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
    figures: dict


def indirect_change(
    radiosity: SceneRadiosity,
    objects: list[InsertedObject],
    instances: list[ObjectInstance],
    light: LightModel,
    scene: RayCaster,
    *,
    rng: np.random.Generator,
    object_rays: int = 64,
    patch_points: int = 16,
    shadow_rays: int = 16,
    ray_offset_m: float = 1e-4,
    tol: float = 1e-5,
    max_object_patches: int = 4000,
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
    :func:`relight.transport.radiosity_solver.update_radiosity`
       started from the cached solution.
    4. The objects' indirect irradiance is gathered along the rays of step 1 (the light at a
       real hit: its direct light by shadow rays plus its new indirect light, interpolated).

    Returns
    -------
    IndirectChange
    """
    from relight.insertion.shafts import boxes_outside, make_shafts
    from relight.transport.form_factor_sampling import stratified_triangle_points
    from relight.transport.patch_split import interpolate_at, vertex_radiosity
    from relight.transport.radiosity_solver import update_radiosity

    t0 = time.perf_counter()
    sol = radiosity.solution
    patches = sol.patches
    P = len(patches)
    op = object_patches(objects, max_object_patches)
    K, G_obj = len(op), op.groups
    if (P + G_obj) ** 2 * 8 > MAX_SYSTEM_BYTES:
        raise InsertionError(
            f"the joint radiosity system of {P} patches and {G_obj} object patches needs "
            f"{(P + G_obj) ** 2 * 8 / 2**30:.1f} GB: use larger patches or fewer object patches"
        )
    m = max(1, math.isqrt(int(object_rays)))
    nh = m * m
    eps = float(ray_offset_m)
    pn = np.asarray(patches.normals, dtype=np.float64)
    A_real = np.asarray(patches.areas, dtype=np.float64)

    # 1. Rays from the object patches: what each sees, and what it hides from the real ones
    y = stratified_triangle_points(op.triangles, m, rng).reshape(-1, 3)
    owner = np.repeat(np.arange(K), nh)
    ny = op.normals[owner]
    d = cosine_directions_about(ny, np.tile(np.arange(nh), K), m, rng)
    o = y + eps * ny
    with_objects = CompositeCaster(sol.caster, instances)
    hits = with_objects.intersect(o, d)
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
    i_real = prim[real]
    k_real = owner[real]
    g_real = op.group[k_real]

    # The changed form factors F' of the joint system (real patches first, then the
    # object patches); each ray from triangle f of patch g weighs A_f / (nh A_g)
    w_ray = op.areas / (nh * op.group_area[op.group])
    F_new = np.zeros((P + G_obj, P + G_obj))
    F_new[:P, :P] = radiosity.F
    np.add.at(F_new, (P + g_real, i_real), w_ray[k_real])
    np.add.at(F_new, (P + op.group[owner[onto]], P + op.group[onto_k]), w_ray[owner[onto]])
    F_new[:P, P:] = F_new[P:, :P].T * op.group_area[None, :] / A_real[:, None]
    g_w = op.areas[k_real[seen]] / (nh * A_real[i_real[seen]])
    G = scipy.sparse.coo_matrix((g_w, (i_real[seen], j[seen])), shape=(P, P)).tocsr().tocoo()
    F_new[G.row, G.col] = np.maximum(F_new[G.row, G.col] - G.data, 0.0)
    G = G.tocsr()
    rows = F_new.sum(axis=1)
    over = rows > 1.0
    F_new[over] /= rows[over, None]

    # 2. Direct light: the real patches in the objects' light shadow, and the objects
    tri_real = patches.vertices[patches.triangles]
    lo_obj = np.array([o_.world_box[0] for o_ in objects])
    hi_obj = np.array([o_.world_box[1] for o_ in objects])
    ext = light.sampler.extent / 2
    shafts = make_shafts(
        tri_real.min(axis=1) - 2 * eps,
        tri_real.max(axis=1) + 2 * eps,
        light.sampler.position - ext - 2 * eps,
        light.sampler.position + ext + 2 * eps,
    )
    shadowed = np.flatnonzero(~boxes_outside(shafts, lo_obj, hi_obj).all(axis=1))
    dE_patch = np.zeros((P, 3))
    mp = max(1, math.isqrt(int(patch_points)))
    if shadowed.size:
        x = stratified_triangle_points(tri_real[shadowed], mp, rng).reshape(-1, 3)
        xn = np.repeat(pn[shadowed], mp * mp, axis=0)
        keys = (1 << 40) + np.arange(x.shape[0])
        dc = direct_change(x, xn, keys, shadow_rays, light, instances, scene, eps)
        dE_patch[shadowed] = dc.dE.reshape(shadowed.size, mp * mp, 3).mean(axis=1)
    everything = CompositeCaster(scene, instances)
    # (at points near each corner, to interpolate over the face; their mean for the system)
    near_corner = np.full((3, 3), 0.05) + 0.85 * np.eye(3)
    yo = np.einsum("ab,kbc->kac", near_corner, op.triangles).reshape(-1, 3)
    keys = (1 << 41) + np.arange(yo.shape[0])
    E_corner = direct_visibility(
        yo, np.repeat(op.normals, 3, axis=0), keys, shadow_rays, light, everything, eps
    )[0].reshape(K, 3, 3)
    E_obj = _group_mean(op, E_corner.mean(axis=1))

    # 3. Solve the joint system from the cached solution
    rho_new = np.concatenate([sol.reflectance, op.group_albedo], axis=0)
    E_new = np.concatenate([np.asarray(radiosity.E_direct, np.float64) + dE_patch, E_obj])
    upd = update_radiosity(sol.B, F_new, rho_new, E_new, tol=tol)
    B_new = upd.solution.B
    dB = B_new[:P] - sol.B
    B_obj = B_new[P:]

    # The change of the real patches' indirect irradiance: F dB + (objects' light - hidden)
    S = np.asarray(radiosity.F, np.float64) @ dB
    O = F_new[:P, P:] @ B_obj - G @ B_new[:P]
    # Per-line spread of the object term: its Monte Carlo error per patch
    line_dB = B_obj[g_real] - np.where(seen[:, None], B_new[j.clip(0)], 0.0)
    w_line = op.areas[k_real] / (nh * A_real[i_real])
    O_var = np.zeros((P, 3))
    for c in range(3):
        O_var[:, c] = np.bincount(i_real, weights=(w_line * line_dB[:, c]) ** 2, minlength=P)
    S_vertex = vertex_radiosity(patches, S)
    O_vertex = vertex_radiosity(patches, O)
    E_ind_new_vertex = sol.E_indirect_vertex + S_vertex + O_vertex

    # 4. Gather the objects' indirect light along the rays of step 1
    value = np.zeros((owner.size, 3))
    if real.size:
        yh = o[real] + hits.t[real, None].astype(np.float64) * d[real]
        E_dir_h = direct_one_sample(
            yh, pn[i_real], (1 << 42) + np.arange(real.size), light, everything, eps
        )
        E_ind_h = interpolate_at(
            patches,
            i_real,
            hits.u[real].astype(np.float64),
            hits.v[real].astype(np.float64),
            E_ind_new_vertex,
        )
        value[real] = sol.reflectance[i_real] * (E_dir_h + np.maximum(E_ind_h, 0.0))
    value[onto] = B_obj[op.group[onto_k]]
    per = value.reshape(K, nh, 3)
    E_obj_ind = per.mean(axis=1)
    E_obj_se = per.std(axis=1, ddof=1) / math.sqrt(nh) if nh > 1 else np.abs(E_obj_ind)
    E_obj_ind_vertex = [
        vertex_average(
            obj.faces,
            op.areas[op.start[k] : op.start[k + 1]],
            E_obj_ind[op.start[k] : op.start[k + 1]],
            len(obj.vertices),
        )
        for k, obj in enumerate(objects)
    ]
    figures = {
        "object_triangles": K,
        "object_patches": G_obj,
        "object_rays": int(owner.size + real.size),
        "patches_shadowed": int(shadowed.size),
        "radiosity_iterations": int(upd.solution.iterations.max()),
        "radiosity_error_bound": float(upd.solution.relative_error_bound.max()),
        "seconds": time.perf_counter() - t0,
    }
    logger.info("indirect change: %s", figures)
    return IndirectChange(
        B_object=B_obj,
        dB=dB,
        S_vertex=S_vertex,
        O_vertex=O_vertex,
        O_stderr=np.sqrt(O_var),
        E_indirect_new_vertex=E_ind_new_vertex,
        E_object_indirect=E_obj_ind_vertex,
        E_object_stderr=E_obj_se,
        E_object_direct=E_obj,
        E_object_direct_corner=E_corner,
        figures=figures,
    )


def _cone_directions(axis, cos_max, m, rng):
    """Uniform unit directions (N, 3) in cones about unit ``axis`` (N, 3), m x m strata."""
    n = axis.shape[0]
    i, j = np.divmod(np.arange(n) % (m * m), m)
    u1 = (i + rng.random(n)) / m
    u2 = (j + rng.random(n)) / m
    cos_t = 1.0 - u1 * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t**2, 0.0))
    phi = 2.0 * math.pi * u2
    t1, t2 = tangent_frames(axis)
    return (
        (sin_t * np.cos(phi))[:, None] * t1
        + (sin_t * np.sin(phi))[:, None] * t2
        + (cos_t[:, None] * axis)
    )


def _gather_object_term(
    xn,
    nn,
    to_c,
    dist,
    inside,
    radius,
    m_g,
    change,
    radiosity,
    objects,
    instances,
    light,
    scene,
    rng,
    ray_offset_m,
):
    """Final gather of the objects' term at Nn points: (Nn, 3) estimate, variance, rays."""
    from relight.transport.patch_split import interpolate_at

    sol = radiosity.solution
    patches = sol.patches
    ng = m_g * m_g
    rays = 0
    M = len(objects)
    Nn = xn.shape[0]
    axis = to_c / np.maximum(dist, 1e-300)[..., None]  # (Nn, M, 3)
    cos_max = np.sqrt(np.maximum(1.0 - (radius[None, :] / np.maximum(dist, 1e-300)) ** 2, 0.0))
    hemi = inside  # (Nn, M): sample the hemisphere (cosine) instead of a cone
    solid = 2.0 * math.pi * (1.0 - cos_max)
    # Directions: (Nn, M, ng)
    ax_r = np.repeat(axis.reshape(-1, 3), ng, axis=0)
    cm_r = np.repeat(cos_max.reshape(-1), ng)
    dirs = _cone_directions(ax_r, cm_r, m_g, rng)
    h_r = np.repeat(hemi.reshape(-1), ng)
    if h_r.any():
        n_r = np.repeat(np.repeat(nn, M, axis=0), ng, axis=0)
        dirs[h_r] = cosine_directions_about(n_r[h_r], np.flatnonzero(h_r) % ng, m_g, rng)
    pix = np.repeat(np.arange(Nn), M * ng)
    cos_x = np.einsum("ij,ij->i", dirs, nn[pix])
    # Balance heuristic over the objects' sampling densities
    pdf = np.zeros(dirs.shape[0])
    for k in range(M):
        in_cone = np.einsum("ij,ij->i", dirs, axis[pix, k]) >= cos_max[pix, k]
        p_k = np.where(
            hemi[pix, k],
            np.maximum(cos_x, 0.0) / math.pi,
            in_cone / np.maximum(solid[pix, k], 1e-300),
        )
        pdf += p_k
    g = np.zeros((dirs.shape[0], 3))
    live = np.flatnonzero((cos_x > 0) & (pdf > 0))
    o = xn[pix[live]] + ray_offset_m * nn[pix[live]]
    dl = dirs[live]
    with_objects = CompositeCaster(sol.caster, instances)
    hits = with_objects.intersect(o, dl)
    rays += live.size
    op = object_patches(objects)
    obj = np.flatnonzero(hits.geom_id > 0)
    if obj.size:
        gk = hits.geom_id[obj] - 1
        kk = op.start[gk] + hits.prim_id[obj]
        front = np.einsum("ij,ij->i", dl[obj], op.normals[kk]) < 0
        obj, gk, kk = obj[front], gk[front], kk[front]
    if obj.size:
        everything = CompositeCaster(scene, instances)
        keys = (1 << 43) + np.arange(obj.size)
        # Light of the object point seen, interpolated over its face (direct + indirect)
        hu, hv = hits.u[obj].astype(np.float64), hits.v[obj].astype(np.float64)
        bary = np.stack([1.0 - hu - hv, hu, hv], axis=1)
        E_y = np.einsum("na,nac->nc", bary, change.E_object_direct_corner[kk])
        for k, ob in enumerate(objects):
            sel = np.flatnonzero(gk == k)
            if sel.size:
                E_y[sel] += interpolate_faces(
                    ob.faces, change.E_object_indirect[k], hits.prim_id[obj[sel]], hu[sel], hv[sel]
                )
        B_with = op.albedo[kk] * E_y
        # ... and of the real point it hides, as lit with the objects present
        back = sol.caster.intersect(o[obj], dl[obj])
        j = back.prim_id
        seen = j >= 0
        seen[seen] = np.einsum("ij,ij->i", dl[obj][seen], patches.normals[j[seen]]) < 0
        B_behind = np.zeros((obj.size, 3))
        sj = np.flatnonzero(seen)
        if sj.size:
            yj = o[obj[sj]] + back.t[sj, None].astype(np.float64) * dl[obj[sj]]
            E_ind_j = interpolate_at(
                patches,
                j[sj],
                back.u[sj].astype(np.float64),
                back.v[sj].astype(np.float64),
                change.E_indirect_new_vertex,
            )
            E_dir_j = direct_one_sample(
                yj, patches.normals[j[sj]], keys[sj], light, everything, ray_offset_m
            )
            B_behind[sj] = sol.reflectance[j[sj]] * (E_dir_j + np.maximum(E_ind_j, 0.0))
        rays += obj.size + int(seen.sum())
        r = live[obj]
        g[r] = (B_with - B_behind) * (cos_x[r] / (math.pi * ng * pdf[r]))[:, None]
    g = g.reshape(Nn, M, ng, 3)
    var = (ng * g.var(axis=2, ddof=1)).sum(axis=1) if ng > 1 else (g**2).sum(axis=(1, 2))
    return g.sum(axis=(1, 2)), var, rays


def pixel_indirect_change(
    points: np.ndarray,
    normals: np.ndarray,
    patch: np.ndarray,
    patch_u: np.ndarray,
    patch_v: np.ndarray,
    change: IndirectChange,
    radiosity: SceneRadiosity,
    objects: list[InsertedObject],
    instances: list[ObjectInstance],
    light: LightModel,
    scene: RayCaster,
    *,
    rng: np.random.Generator,
    gather_rays: int = 64,
    min_form_factor: float = 0.02,
    max_gather_points: int = 200_000,
    ray_offset_m: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The change of indirect irradiance at surface points (pixels).

    ``F dB`` is interpolated from the patches' vertices (it is as smooth as the cached
    indirect light). The objects' own term (the light they reflect minus the light they hide)
    is too, except at points that see an object under a form factor above
    ``min_form_factor`` (bounding-sphere estimate): there it is final-gathered with
    ``gather_rays`` rays per object, uniform in the cone of its bounding sphere (combined over
    objects by the balance heuristic), each hit lit by shadow rays plus interpolated indirect
    light, with and without the objects along the same direction. At most
    ``max_gather_points`` points are gathered (those that see the objects largest).

    Returns
    -------
    dE float64 (N, 3), its standard error (N, 3), bool (N,) the points gathered, rays cast.
    """
    from relight.transport.patch_split import interpolate_at

    x, nrm = check_points(points, normals)
    N = x.shape[0]
    sol = radiosity.solution
    patches = sol.patches
    patch = np.asarray(patch, dtype=np.int64)
    on = np.flatnonzero(patch >= 0)
    S = np.zeros((N, 3))
    O = np.zeros((N, 3))
    var = np.zeros((N, 3))
    if on.size:
        pu = np.asarray(patch_u, np.float64)[on]
        pv = np.asarray(patch_v, np.float64)[on]
        S[on] = interpolate_at(patches, patch[on], pu, pv, change.S_vertex)
        O[on] = interpolate_at(patches, patch[on], pu, pv, change.O_vertex)
        var[on] = change.O_stderr[patch[on]] ** 2

    # Points close to an object: final-gather its term instead
    centre, radius = bounding_spheres(objects)
    to_c = centre[None, :, :] - x[:, None, :]  # (N, M, 3)
    dist = np.linalg.norm(to_c, axis=2)
    inside = dist <= radius[None, :] * (1.0 + 1e-9)
    ff = np.where(inside, 1.0, (radius[None, :] / np.maximum(dist, 1e-300)) ** 2)
    above = (np.einsum("nmc,nc->nm", to_c, nrm) > -radius[None, :]) | inside
    ff_seen = (ff * above).sum(axis=1)
    near = np.flatnonzero(ff_seen > min_form_factor)
    if near.size > max_gather_points:
        # Over budget: gather where the objects are seen largest, interpolate elsewhere
        near = np.sort(near[np.argpartition(-ff_seen[near], max_gather_points)[:max_gather_points]])
    rays = 0
    if near.size == 0 or gather_rays < 1:
        return S + O, np.sqrt(var), np.zeros(N, bool), rays
    m_g = max(1, math.isqrt(int(gather_rays)))
    step = max(1, GATHER_RAYS_PER_CHUNK // (m_g * m_g * len(objects)))
    for s0 in range(0, near.size, step):
        idx = near[s0 : s0 + step]
        O[idx], var[idx], r = _gather_object_term(
            x[idx],
            nrm[idx],
            to_c[idx],
            dist[idx],
            inside[idx],
            radius,
            m_g,
            change,
            radiosity,
            objects,
            instances,
            light,
            scene,
            rng,
            ray_offset_m,
        )
        rays += r
    gathered = np.zeros(N, bool)
    gathered[near] = True
    return S + O, np.sqrt(var), gathered, rays
