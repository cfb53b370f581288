"""The light's geometric terms at the patches: what EQ1 and EQ2 divide by, and burial.

:func:`light_geometry` averages ``V cos(theta) / r^2`` over each patch's pixel footprints, one
shadow ray per point to a jittered point of the light's box, and gives the direction from the
light to each patch and its lit fraction; :func:`free_fraction` measures how much of each
patch is buried inside other geometry, by which :func:`relight.inverse.inversion.reconstruct`
divides the indirect irradiance. Both cast rays against the scene once per light position;
the inversion then works on the arrays they return.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from relight.core.artifacts.patches import Patches
from relight.core.sampling import cosine_directions_about, stratified_triangle_points
from relight.inverse.definitions import MIN_G, InverseRadiosityError, LightGeometry

if TYPE_CHECKING:
    from relight.transport.raycast import RayCaster


def light_geometry(
    patches: Patches,
    caster: RayCaster,
    light_in_world: np.ndarray,
    point_offsets: np.ndarray,
    points: np.ndarray,
    *,
    rng: np.random.Generator,
    extent_m: np.ndarray | None = None,
    fill_strata: int = 4,
    min_points: int = 4,
    ray_offset_m: float = 1e-4,
) -> LightGeometry:
    """``V cos(theta) / r^2`` of every patch, averaged over its pixel footprints.

    Parameters
    ----------
    patches : the patches; ``caster`` a RayCaster over the scene (any triangulation of it)
    light_in_world : (3,) the light's position, world metres
    point_offsets, points : CSR footprints per patch (``PatchRadiosity.point_offsets/points``);
        patches with fewer than ``min_points`` use ``fill_strata``^2 stratified points instead
    rng : random generator of the fill points and the light-box jitter
    extent_m : (3,) metres, the light's axis-aligned box; each point's shadow ray goes to one
        uniform point of it (None or zeros: the centre)
    """
    x_L = np.asarray(light_in_world, dtype=np.float64).reshape(3)
    if not np.isfinite(x_L).all():
        raise InverseRadiosityError(f"light position {x_L} is not finite")
    p = len(patches)
    counts = np.diff(np.asarray(point_offsets))
    if counts.shape != (p,) or len(points) != counts.sum():
        raise InverseRadiosityError(f"point_offsets must be ({p + 1},) and match the points")
    own = counts >= min_points
    fill = np.flatnonzero(~own)
    fill_pts = stratified_triangle_points(
        patches.vertices[patches.triangles[fill]], fill_strata, rng
    ).reshape(-1, 3)
    sel = np.repeat(own, counts)
    pts = np.concatenate([np.asarray(points, np.float64)[sel], fill_pts])
    owner = np.concatenate([np.repeat(np.arange(p), counts)[sel], np.repeat(fill, fill_strata**2)])
    n = patches.normals[owner]
    # Trace one shadow ray per point to a jittered point of the light's box
    target = np.broadcast_to(x_L, pts.shape).copy()
    if extent_m is not None and np.any(np.asarray(extent_m) > 0):
        target += (rng.random(pts.shape) - 0.5) * np.asarray(extent_m, dtype=np.float64)
    to_light = target - pts
    r = np.maximum(np.linalg.norm(to_light, axis=1), 1e-9)
    cos = np.einsum("ij,ij->i", to_light, n) / r
    facing = cos > 0
    vis = np.zeros(len(pts), bool)
    if facing.any():
        o = pts[facing] + ray_offset_m * n[facing]
        d = target[facing] - o
        dist = np.linalg.norm(d, axis=1)
        vis[facing] = ~caster.occluded(o, d, 0.0, np.maximum(dist - ray_offset_m, 0.0))
    g = np.where(facing & vis, cos, 0.0) / r**2
    num = np.maximum(np.bincount(owner, minlength=p), 1)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(owner, weights=values, minlength=p) / num

    G = mean(g)
    unit = (pts - x_L) / np.linalg.norm(pts - x_L, axis=1, keepdims=True).clip(1e-12)
    to_c = np.stack([mean(pts[:, c]) for c in range(3)], 1) - x_L
    mean_dir = np.stack([mean(g * unit[:, c]) for c in range(3)], 1)
    mean_dir = np.where((G > MIN_G)[:, None], mean_dir, to_c)
    mean_dir /= np.linalg.norm(mean_dir, axis=1, keepdims=True).clip(1e-12)
    return LightGeometry(
        direction=mean_dir,
        G=G,
        lit_fraction=mean((vis & facing) * 1.0),
        distance_m=np.linalg.norm(to_c, axis=1),
    )


def free_fraction(
    patches: Patches,
    caster: RayCaster,
    *,
    rng: np.random.Generator,
    strata: int = 3,
    rays: int = 8,
    ray_offset_m: float = 1e-4,
) -> np.ndarray:
    """Fraction (P,) of each patch's area not buried inside other geometry.

    A point is buried (under a box standing on the floor) when at least 3/4 of ``rays``
    cosine-distributed rays from it hit the back of a face. A buried part receives no
    indirect light, so the patch mean ``H = F B`` understates what its visible part gets by
    this fraction; :func:`relight.inverse.inversion.reconstruct` divides it out.
    """
    m = strata * strata
    x = stratified_triangle_points(patches.vertices[patches.triangles], strata, rng)
    n = np.repeat(patches.normals, m * rays, axis=0)
    x = np.repeat(x.reshape(-1, 3), rays, axis=0)
    # Cosine-weighted directions about each normal (one stratum)
    d = cosine_directions_about(n, np.zeros(len(x), np.int64), 1, rng)
    hits = caster.intersect(x + ray_offset_m * n, d)
    back = hits.hit.copy()
    nh = caster.face_normals[np.maximum(hits.prim_id, 0)]
    back[back] = np.einsum("ij,ij->i", d[back], nh[back]) > 0
    buried = back.reshape(-1, rays).mean(axis=1) >= 0.75
    return 1.0 - buried.reshape(len(patches), m).mean(axis=1)
