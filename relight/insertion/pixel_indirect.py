"""Each pixel's change of indirect light after an insertion: interpolated, or final-gathered.

Grosch, Müller, Kresse 2003, section 3: after the joint radiosity system is re-solved
(:func:`relight.insertion.indirect_change.indirect_change`), a pixel's change of indirect
irradiance is interpolated from the real patches' vertices, except near an object, where the
objects' own term (the light they reflect minus the light they hide) varies faster than the
patches: there it is final-gathered in the cones of the objects' bounding spheres
(:func:`pixel_indirect_change`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relight.core.sampling import cone_directions, cosine_directions_about
from relight.insertion.antialias import interpolate_faces
from relight.insertion.indirect_change import IndirectChange, SceneRadiosity, lit_real_points
from relight.insertion.inserted_object import bounding_spheres
from relight.insertion.request import InsertionScene, InsertionSettings
from relight.insertion.shadow_segments import check_points
from relight.transport.raycast import CompositeCaster

GATHER_RAYS_PER_CHUNK = 1 << 20
"""Final-gather rays traced (and lit) per batch near the objects."""


@dataclass(frozen=True)
class SurfacePoints:
    """Points on the real surface (pixels) where the change of indirect light is wanted.

    Attributes
    ----------
    point, normal : float (N, 3), world metres and unit normals
    patch : int (N,), the radiosity patch each lies on (-1: none)
    patch_u, patch_v : float (N,), barycentrics in it (Embree's convention)
    """

    point: np.ndarray
    normal: np.ndarray
    patch: np.ndarray
    patch_u: np.ndarray
    patch_v: np.ndarray


@dataclass(frozen=True)
class _Near:
    """Points and how they see the objects' bounding spheres (centres c, radius (M,)).

    x, n : float64 (Nn, 3); to_c : (Nn, M, 3) toward each centre; dist : (Nn, M) its length;
    inside : bool (Nn, M), the point lies in the sphere (its hemisphere is sampled)
    """

    x: np.ndarray
    n: np.ndarray
    to_c: np.ndarray
    dist: np.ndarray
    inside: np.ndarray
    radius: np.ndarray

    def rows(self, idx: np.ndarray) -> _Near:
        return _Near(
            self.x[idx], self.n[idx], self.to_c[idx], self.dist[idx], self.inside[idx], self.radius
        )


def _gather_directions(near: _Near, m_g: int, rng: np.random.Generator):
    """m_g x m_g directions per point and object: uniform in the cone of its bounding sphere
    (cosine over the hemisphere where the point is inside it). Returns the directions
    (Nn M ng, 3), the point of each, its cosine at the point, and its pdf over the objects'
    sampling densities combined (balance heuristic)."""
    ng = m_g * m_g
    M = near.radius.shape[0]
    Nn = near.x.shape[0]
    axis = near.to_c / np.maximum(near.dist, 1e-300)[..., None]  # (Nn, M, 3)
    cos_max = np.sqrt(
        np.maximum(1.0 - (near.radius[None, :] / np.maximum(near.dist, 1e-300)) ** 2, 0.0)
    )
    hemi = near.inside  # (Nn, M): sample the hemisphere (cosine) instead of a cone
    solid = 2.0 * math.pi * (1.0 - cos_max)
    # Directions: (Nn, M, ng)
    ax_r = np.repeat(axis.reshape(-1, 3), ng, axis=0)
    cm_r = np.repeat(cos_max.reshape(-1), ng)
    dirs = cone_directions(ax_r, cm_r, m_g, rng)
    h_r = np.repeat(hemi.reshape(-1), ng)
    if h_r.any():
        n_r = np.repeat(np.repeat(near.n, M, axis=0), ng, axis=0)
        dirs[h_r] = cosine_directions_about(n_r[h_r], np.flatnonzero(h_r) % ng, m_g, rng)
    pix = np.repeat(np.arange(Nn), M * ng)
    cos_x = np.einsum("ij,ij->i", dirs, near.n[pix])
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
    return dirs, pix, cos_x, pdf


def _seen_object_radiosity(hits, obj: np.ndarray, change: IndirectChange, scene: InsertionScene):
    """Radiosity (n, 3) of the object points that the rays ``obj`` (indices into ``hits``,
    front faces of object triangles) see: direct light interpolated from the corners of the
    face plus its gathered indirect light at the vertices, times the albedo."""
    op = change.object_patches
    gk = hits.geom_id[obj] - 1
    kk = op.start[gk] + hits.prim_id[obj]
    hu, hv = hits.u[obj].astype(np.float64), hits.v[obj].astype(np.float64)
    bary = np.stack([1.0 - hu - hv, hu, hv], axis=1)
    E_y = np.einsum("na,nac->nc", bary, change.E_object_direct_corner[kk])
    for k, ob in enumerate(scene.objects):
        sel = np.flatnonzero(gk == k)
        if sel.size:
            E_y[sel] += interpolate_faces(
                ob.faces, change.E_object_indirect[k], hits.prim_id[obj[sel]], hu[sel], hv[sel]
            )
    return op.albedo[kk] * E_y


def _hidden_radiosity(
    o: np.ndarray,
    d: np.ndarray,
    change: IndirectChange,
    radiosity: SceneRadiosity,
    scene: InsertionScene,
) -> tuple[np.ndarray, int]:
    """Radiosity (n, 3) of the real points the rays (o, d) (n, 3) met before the objects hid
    them, as lit with the objects present (0 where a ray meets no front face); and the rays
    that saw one."""
    sol = radiosity.solution
    back = sol.caster.intersect(o, d)
    j = back.prim_id
    seen = j >= 0
    seen[seen] = np.einsum("ij,ij->i", d[seen], sol.patches.normals[j[seen]]) < 0
    B_behind = np.zeros((o.shape[0], 3))
    sj = np.flatnonzero(seen)
    if sj.size:
        yj = o[sj] + back.t[sj, None].astype(np.float64) * d[sj]
        B_behind[sj] = lit_real_points(
            radiosity,
            scene,
            yj,
            j[sj],
            (back.u[sj], back.v[sj]),
            (1 << 43) + sj,
            change.E_indirect_new_vertex,
        )
    return B_behind, int(seen.sum())


def _gather_object_term(
    near: _Near,
    m_g: int,
    change: IndirectChange,
    radiosity: SceneRadiosity,
    scene: InsertionScene,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Final gather of the objects' term at Nn points: (Nn, 3) estimate, variance, rays."""
    ng = m_g * m_g
    M = len(scene.objects)
    Nn = near.x.shape[0]
    dirs, pix, cos_x, pdf = _gather_directions(near, m_g, rng)
    g = np.zeros((dirs.shape[0], 3))
    live = np.flatnonzero((cos_x > 0) & (pdf > 0))
    o = near.x[pix[live]] + scene.ray_offset_m * near.n[pix[live]]
    dl = dirs[live]
    hits = CompositeCaster(radiosity.solution.caster, scene.instances).intersect(o, dl)
    rays = live.size
    op = change.object_patches
    obj = np.flatnonzero(hits.geom_id > 0)
    if obj.size:
        kk = op.start[hits.geom_id[obj] - 1] + hits.prim_id[obj]
        obj = obj[np.einsum("ij,ij->i", dl[obj], op.normals[kk]) < 0]
    if obj.size:
        # The light of the object point seen, and of the real point it hides
        B_with = _seen_object_radiosity(hits, obj, change, scene)
        B_behind, n_seen = _hidden_radiosity(o[obj], dl[obj], change, radiosity, scene)
        rays += obj.size + n_seen
        r = live[obj]
        g[r] = (B_with - B_behind) * (cos_x[r] / (math.pi * ng * pdf[r]))[:, None]
    g = g.reshape(Nn, M, ng, 3)
    var = (ng * g.var(axis=2, ddof=1)).sum(axis=1) if ng > 1 else (g**2).sum(axis=(1, 2))
    return g.sum(axis=(1, 2)), var, rays


def _interpolated(
    at: SurfacePoints, N: int, change: IndirectChange, radiosity: SceneRadiosity
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F dB`` (S) and the objects' term (O) interpolated from the patches' vertices at the
    points on a patch, and the object term's variance there (N, 3 each)."""
    from relight.transport.patch_interpolation import interpolate_at

    patches = radiosity.solution.patches
    patch = np.asarray(at.patch, dtype=np.int64)
    on = np.flatnonzero(patch >= 0)
    S = np.zeros((N, 3))
    O = np.zeros((N, 3))
    var = np.zeros((N, 3))
    if on.size:
        pu = np.asarray(at.patch_u, np.float64)[on]
        pv = np.asarray(at.patch_v, np.float64)[on]
        S[on] = interpolate_at(patches, patch[on], pu, pv, change.S_vertex)
        O[on] = interpolate_at(patches, patch[on], pu, pv, change.O_vertex)
        var[on] = change.O_stderr[patch[on]] ** 2
    return S, O, var


def _near_objects(
    x: np.ndarray, nrm: np.ndarray, scene: InsertionScene, settings: InsertionSettings
) -> tuple[_Near, np.ndarray]:
    """How every point sees the objects' bounding spheres, and the points to gather at: those
    seeing the objects under a form factor above ``gather_min_form_factor`` (at most
    ``gather_max_pixels`` of them, those that see the objects largest), sorted."""
    centre, radius = bounding_spheres(scene.objects)
    to_c = centre[None, :, :] - x[:, None, :]  # (N, M, 3)
    dist = np.linalg.norm(to_c, axis=2)
    inside = dist <= radius[None, :] * (1.0 + 1e-9)
    ff = np.where(inside, 1.0, (radius[None, :] / np.maximum(dist, 1e-300)) ** 2)
    above = (np.einsum("nmc,nc->nm", to_c, nrm) > -radius[None, :]) | inside
    ff_seen = (ff * above).sum(axis=1)
    near = np.flatnonzero(ff_seen > settings.gather_min_form_factor)
    most = settings.gather_max_pixels
    if near.size > most:
        # Over budget: gather where the objects are seen largest, interpolate elsewhere
        near = np.sort(near[np.argpartition(-ff_seen[near], most)[:most]])
    return _Near(x, nrm, to_c, dist, inside, radius), near


def pixel_indirect_change(
    at: SurfacePoints,
    change: IndirectChange,
    radiosity: SceneRadiosity,
    scene: InsertionScene,
    settings: InsertionSettings,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The change of indirect irradiance at surface points (pixels).

    ``F dB`` is interpolated from the patches' vertices (it is as smooth as the cached
    indirect light). The objects' own term (the light they reflect minus the light they hide)
    is too, except at points that see an object under a form factor above
    ``gather_min_form_factor`` (bounding-sphere estimate): there it is final-gathered with
    ``gather_rays`` rays per object, uniform in the cone of its bounding sphere (combined over
    objects by the balance heuristic), each hit lit by shadow rays plus interpolated indirect
    light, with and without the objects along the same direction. At most
    ``gather_max_pixels`` points are gathered (those that see the objects largest).

    Returns
    -------
    dE float64 (N, 3), its standard error (N, 3), bool (N,) the points gathered, rays cast.
    """
    x, nrm = check_points(at.point, at.normal)
    N = x.shape[0]
    S, O, var = _interpolated(at, N, change, radiosity)
    # Points close to an object: final-gather its term instead
    near_all, near = _near_objects(x, nrm, scene, settings)
    rays = 0
    if near.size == 0 or settings.gather_rays < 1:
        return S + O, np.sqrt(var), np.zeros(N, bool), rays
    m_g = max(1, math.isqrt(int(settings.gather_rays)))
    step = max(1, GATHER_RAYS_PER_CHUNK // (m_g * m_g * len(scene.objects)))
    for s0 in range(0, near.size, step):
        idx = near[s0 : s0 + step]
        O[idx], var[idx], r = _gather_object_term(
            near_all.rows(idx), m_g, change, radiosity, scene, rng
        )
        rays += r
    gathered = np.zeros(N, bool)
    gathered[near] = True
    return S + O, np.sqrt(var), gathered, rays
