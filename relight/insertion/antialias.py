"""Anti-aliasing at the borders of inserted objects: sub-pixel differential rendering.

Grosch, Müller, Kresse 2003, section 4: "we subdivide pixels into subpixels and search pixels
with at least one virtual subpixel. The differential rendering is done for all subpixels and
as a result, the average value is displayed", with the indirect light of the real sub-pixels
taken at the pixel's centre (from the Pixel Data Array). This module finds those pixels
(:func:`pixels_touching_objects`, :func:`trace_subpixels`), computes the change at their real
sub-pixels (:func:`real_subpixel_change`) and the objects' own radiance at the virtual ones
(:func:`shade_objects`), and averages them (:func:`resolve`); the pass is run by
:func:`relight.insertion.differential.insert_objects`.

A pixel's k x k sub-pixels sit at the regular centres of
:meth:`relight.core.cameras.ViewCamera.pixel_centers` (k = 1: the pixel's centre). Its composite
is::

    C = 1/k^2 [ sum_real (photo + L_with - L_without) + sum_virtual L_with + sum_empty photo ]

where a *real* sub-pixel sees the scene, a *virtual* one an inserted object, an *empty* one
nothing (there L_with = L_without = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.core.cameras import ViewCamera
from relight.insertion.direct_visibility import direct_visibility
from relight.insertion.inserted_object import InsertedObject
from relight.insertion.request import InsertionScene
from relight.insertion.shadow_rays import direct_change
from relight.insertion.shadow_segments import dot_rows
from relight.transport.raycast import CompositeCaster

if TYPE_CHECKING:
    from relight.insertion.indirect_change import IndirectChange

FOOTPRINT_MARGIN_PX = 1
"""Pixels added around the objects' projected bounds before sub-pixels are traced."""


class AntialiasError(ValueError):
    """Bad input to sub-pixel tracing or compositing (shapes, a supersample below 1)."""


@dataclass(frozen=True)
class SubpixelHits:
    """Primary hits of the k x k sub-pixels of some pixels, the inserted objects included.

    Attributes
    ----------
    pixel : int64 (M,), flat pixel index (v * W + u) of each pixel traced
    k : int, sub-pixels per side
    geom : int64 (M, k*k): -1 nothing, 0 the scene, 1 + m inserted object m
    prim : int64 (M, k*k), triangle of that geometry
    u, v : float64 (M, k*k), barycentrics in it (Embree's convention)
    point : float64 (M, k*k, 3), world metres (0 where nothing is hit)
    direction : float64 (M, k*k, 3), unit ray directions
    """

    pixel: np.ndarray
    k: int
    geom: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    point: np.ndarray
    direction: np.ndarray

    @property
    def virtual(self) -> np.ndarray:
        """bool (M, k*k): the sub-pixel sees an inserted object."""
        return self.geom > 0

    @property
    def real(self) -> np.ndarray:
        """bool (M, k*k): the sub-pixel sees the scene."""
        return self.geom == 0

    def select(self, rows: np.ndarray) -> SubpixelHits:
        """The pixels at ``rows`` (index or mask into the M traced pixels)."""
        return SubpixelHits(
            self.pixel[rows],
            self.k,
            self.geom[rows],
            self.prim[rows],
            self.u[rows],
            self.v[rows],
            self.point[rows],
            self.direction[rows],
        )


def footprint(
    camera: ViewCamera, box_min: np.ndarray, box_max: np.ndarray
) -> tuple[int, int, int, int]:
    """Pixel rectangle ``(v0, v1, u0, u1)`` (end exclusive) that may show the given boxes.

    The boxes' corners are projected; a box reaching behind the camera covers the image.

    Parameters
    ----------
    camera : ViewCamera
    box_min, box_max : float (M, 3) or (3,), world metres
    """
    lo = np.atleast_2d(np.asarray(box_min, dtype=np.float64))
    hi = np.atleast_2d(np.asarray(box_max, dtype=np.float64))
    bits = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)], bool)
    corners = np.where(bits[None], hi[:, None, :], lo[:, None, :]).reshape(-1, 3)
    pixels, depth = camera.project(corners)
    W, H = camera.width, camera.height
    if (depth <= 1e-9).any() or not np.isfinite(pixels).all():
        return 0, H, 0, W
    u0 = int(np.clip(np.floor(pixels[:, 0].min()) - FOOTPRINT_MARGIN_PX, 0, W))
    u1 = int(np.clip(np.ceil(pixels[:, 0].max()) + FOOTPRINT_MARGIN_PX, 0, W))
    v0 = int(np.clip(np.floor(pixels[:, 1].min()) - FOOTPRINT_MARGIN_PX, 0, H))
    v1 = int(np.clip(np.ceil(pixels[:, 1].max()) + FOOTPRINT_MARGIN_PX, 0, H))
    return v0, v1, u0, u1


def _subpixel_rays(camera: ViewCamera, pixels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """World rays (origins, unit directions) through the k x k sub-pixels of the pixels."""
    v, u = np.divmod(pixels, camera.width)
    offsets = (np.arange(k) + 0.5) / k
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")  # sub-pixel j = row * k + col
    uv = np.stack(
        [u[:, None] + ox.ravel()[None, :], v[:, None] + oy.ravel()[None, :]], axis=-1
    ).reshape(-1, 2)
    return camera.pixel_rays(uv)


def _meets_objects(
    camera: ViewCamera, pixels: np.ndarray, k: int, caster: CompositeCaster
) -> np.ndarray:
    """bool (M,): some k x k sub-pixel ray of each pixel meets an inserted object."""
    o, d = _subpixel_rays(camera, pixels, int(k))
    meets = np.zeros(o.shape[0], bool)
    for inst in caster.objects:
        m = inst.object_from_world
        meets |= inst.caster.occluded(o @ m[:3, :3].T + m[:3, 3], d @ m[:3, :3].T)
    return meets.reshape(pixels.size, -1).any(axis=1)


def pixels_touching_objects(
    camera: ViewCamera, pixels: np.ndarray, k: int, caster: CompositeCaster
) -> np.ndarray:
    """The pixels (of ``pixels``) with a sub-pixel ray that meets an inserted object, the
    scene ignored: a cheap superset of the pixels with a virtual sub-pixel (each object's
    BVH is small and cast in its own frame).

    The pixel centres are tried first; only the pixels within ``FOOTPRINT_MARGIN_PX`` of a
    centre that meets an object have their k x k sub-pixels tried (an object part thinner
    than that margin between two centres everywhere along it would be missed)."""
    pixels = np.asarray(pixels, dtype=np.int64).reshape(-1)
    if pixels.size == 0 or int(k) == 1:
        return pixels[_meets_objects(camera, pixels, 1, caster)] if pixels.size else pixels
    W, H = camera.width, camera.height
    centre = np.zeros(H * W, bool)
    centre[pixels[_meets_objects(camera, pixels, 1, caster)]] = True
    r = FOOTPRINT_MARGIN_PX
    grown = centre.reshape(H, W).copy()
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            shifted = np.zeros_like(grown)
            shifted[max(dv, 0) : H + min(dv, 0), max(du, 0) : W + min(du, 0)] = centre.reshape(
                H, W
            )[max(-dv, 0) : H + min(-dv, 0), max(-du, 0) : W + min(-du, 0)]
            grown |= shifted
    todo = pixels[grown.ravel()[pixels] & ~centre[pixels]]
    edge = todo[_meets_objects(camera, todo, k, caster)] if todo.size else todo
    return np.union1d(pixels[centre[pixels]], edge)


def trace_subpixels(
    camera: ViewCamera, pixels: np.ndarray, k: int, caster: CompositeCaster
) -> SubpixelHits:
    """Cast the k x k sub-pixel rays of the given pixels against the scene and objects.

    Parameters
    ----------
    camera : ViewCamera
    pixels : int (M,), flat pixel indices v * W + u
    k : int >= 1
    caster : CompositeCaster of the scene and the inserted objects

    Returns
    -------
    SubpixelHits
    """
    k = int(k)
    if k < 1:
        raise AntialiasError(f"supersample must be >= 1, got {k}")
    pixels = np.asarray(pixels, dtype=np.int64).reshape(-1)
    M = pixels.size
    if M == 0:
        z = np.zeros((0, k * k))
        return SubpixelHits(
            pixels,
            k,
            z.astype(np.int64),
            z.astype(np.int64),
            z,
            z,
            np.zeros((0, k * k, 3)),
            np.zeros((0, k * k, 3)),
        )
    origins, dirs = _subpixel_rays(camera, pixels, k)
    hits = caster.intersect(origins, dirs)
    # Hit points along the unit directions; 0 where nothing is hit
    hit = hits.hit
    t = np.where(hit, hits.t, 0.0)
    point = origins + t[:, None] * dirs
    point[~hit] = 0.0
    shape = (M, k * k)
    return SubpixelHits(
        pixel=pixels,
        k=k,
        geom=hits.geom_id.reshape(shape),
        prim=hits.prim_id.reshape(shape),
        u=hits.u.astype(np.float64).reshape(shape),
        v=hits.v.astype(np.float64).reshape(shape),
        point=point.reshape(*shape, 3),
        direction=dirs.reshape(*shape, 3),
    )


def resolve(
    hits: SubpixelHits,
    photo: np.ndarray,
    dL_real: np.ndarray,
    L_virtual: np.ndarray,
    var_real: np.ndarray | None = None,
    var_virtual: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average the sub-pixels' differential renderings into pixels.

    Parameters
    ----------
    hits : SubpixelHits of M pixels
    photo : float (M, 3), the photograph at those pixels
    dL_real : float (M, k*k, 3), L_with - L_without of the real sub-pixels (ignored elsewhere)
    L_virtual : float (M, k*k, 3), L_with of the virtual sub-pixels (ignored elsewhere)
    var_real, var_virtual : optional float (M, k*k, 3), their Monte Carlo variances

    Returns
    -------
    composite float64 (M, 3), its standard error (M, 3), and the fraction of virtual
    sub-pixels (M,).
    """
    M, kk = hits.geom.shape
    photo = np.asarray(photo, dtype=np.float64)
    if (
        photo.shape != (M, 3)
        or np.shape(dL_real) != (M, kk, 3)
        or np.shape(L_virtual) != (M, kk, 3)
    ):
        raise AntialiasError(
            f"photo (M, 3), dL_real and L_virtual (M, {kk}, 3) expected for M={M}, got "
            f"{photo.shape}, {np.shape(dL_real)}, {np.shape(L_virtual)}"
        )
    real = hits.real[..., None]
    virtual = hits.virtual[..., None]
    sub = np.where(virtual, L_virtual, photo[:, None, :] + np.where(real, dL_real, 0.0))
    var = np.zeros((M, kk, 3))
    if var_real is not None:
        var += np.where(real, var_real, 0.0)
    if var_virtual is not None:
        var += np.where(virtual, var_virtual, 0.0)
    return sub.mean(axis=1), np.sqrt(var.sum(axis=1)) / kk, hits.virtual.mean(axis=1)


def real_subpixel_change(
    hits: SubpixelHits,
    scene: InsertionScene,
    reflectance_per_face: np.ndarray,
    centre: tuple[np.ndarray, np.ndarray],
    n_samples: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """dL = L_with - L_without (M, k*k, 3) and its variance at the real sub-pixels of
    ``hits``, and the rays cast.

    A real sub-pixel's direct change is its own (shadow rays, a pixel's ``n_samples`` dealt
    out over its sub-pixels); its indirect change is its pixel centre's (paper, section 4):
    ``centre`` = (pixels (T,), sorted flat indices, and their dE (T, 3)), 0 at other pixels.
    ``reflectance_per_face``: float64 (n_faces, 3), the albedo of every scene triangle.
    """
    k = hits.k
    rows, cols = np.nonzero(hits.real)
    dL_real = np.zeros(hits.geom.shape + (3,))
    var_real = np.zeros(hits.geom.shape + (3,))
    if rows.size == 0:
        return dL_real, var_real, 0
    prim = hits.prim[rows, cols]
    n_sub = scene.scene.face_normals[prim].copy()
    n_sub[np.einsum("ij,ij->i", n_sub, hits.direction[rows, cols]) > 0] *= -1.0
    keys = (1 << 46) + hits.pixel[rows] * k * k + cols
    d_sub = direct_change(
        hits.point[rows, cols],
        n_sub,
        keys,
        -(-int(n_samples) // (k * k)),
        scene.light,
        scene.instances,
        scene.scene,
        scene.ray_offset_m,
    )
    rho_sub = reflectance_per_face[prim]
    # The indirect light of a real sub-pixel: its pixel centre's
    pixels, dE_centre = centre
    at = np.searchsorted(pixels, hits.pixel[rows])
    known = at < pixels.size
    known[known] = pixels[at[known]] == hits.pixel[rows][known]
    dE_ind_c = np.zeros((rows.size, 3))
    dE_ind_c[known] = dE_centre[at[known]]
    dL_real[rows, cols] = rho_sub / math.pi * (d_sub.dE + dE_ind_c)
    var_real[rows, cols] = (rho_sub / math.pi) ** 2 * d_sub.stderr**2
    return dL_real, var_real, d_sub.rays


# ----------------------------------------------------------------------------------------
# The objects' own radiance at their sub-pixels


def interpolate_faces(
    faces: np.ndarray, vertex_values: np.ndarray, tri: np.ndarray, u: np.ndarray, v: np.ndarray
) -> np.ndarray:
    """Vertex values (V, C) interpolated at barycentrics (u, v) of faces ``tri`` (N,)."""
    corner = np.take(faces, tri, axis=0)
    u = np.asarray(u, np.float64)[:, None]
    v = np.asarray(v, np.float64)[:, None]
    out = (1.0 - u - v) * np.take(vertex_values, corner[:, 0], axis=0)
    out += u * np.take(vertex_values, corner[:, 1], axis=0)
    out += v * np.take(vertex_values, corner[:, 2], axis=0)
    return out


def object_shading_normals(obj: InsertedObject) -> np.ndarray:
    """Unit vertex normals (V, 3) in world: area-weighted face normals, outward."""
    tri = obj.vertices[obj.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 x area x normal
    idx = obj.faces.ravel()
    V = obj.vertices.shape[0]
    n_obj = np.stack(
        [np.bincount(idx, weights=np.repeat(cross[:, c], 3), minlength=V) for c in range(3)],
        axis=1,
    )
    # Normals map by the inverse transpose (row vectors: n @ object_from_world[:3, :3])
    n_world = n_obj @ np.linalg.inv(obj.world_from_object)[:3, :3]
    length = np.linalg.norm(n_world, axis=1, keepdims=True)
    return np.divide(n_world, length, out=np.zeros_like(n_world), where=length > 0)


def shade_objects(
    hits: SubpixelHits, scene: InsertionScene, change: IndirectChange | None, n_samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """L_with (M, k*k, 3) and its variance at the virtual sub-pixels of ``hits``: direct light
    by shadow rays (the objects' and the scene's shadows; a pixel's ``n_samples`` rays dealt
    out over its sub-pixels), indirect light interpolated from the gathered object vertices
    (``change``: :class:`relight.insertion.indirect_change.IndirectChange`, or None)."""
    M, kk = hits.geom.shape
    L = np.zeros((M * kk, 3))
    var = np.zeros((M * kk, 3))
    objects, light = scene.objects, scene.light
    start = np.concatenate([[0], np.cumsum([len(o.faces) for o in objects])])
    geom = hits.geom.reshape(-1)
    for k, obj in enumerate(objects):
        flat = np.flatnonzero(geom == k + 1)  # sub-pixels (row-major: pixel, sub-pixel)
        if flat.size == 0:
            continue
        rows, cols = np.divmod(flat, kk)
        prim = np.take(hits.prim, flat)
        u, v = np.take(hits.u, flat), np.take(hits.v, flat)
        normal = interpolate_faces(obj.faces, object_shading_normals(obj), prim, u, v)
        normal /= np.maximum(np.sqrt(dot_rows(normal, normal)), 1e-300)[:, None]
        towards = dot_rows(normal, np.take(hits.direction.reshape(-1, 3), flat, axis=0)) > 0
        normal[towards] *= -1.0
        keys = (1 << 45) + (np.take(hits.pixel, rows) * kk + cols) * 8 + k
        # The light's intensity once per pixel (toward the mean of its sub-pixels' points)
        pts = np.take(hits.point.reshape(-1, 3), flat, axis=0)
        first = np.flatnonzero(np.diff(rows, prepend=-1))  # rows are sorted
        inv = np.cumsum(np.diff(rows, prepend=rows[0]) > 0)
        count = np.diff(np.append(first, rows.size))
        mean = np.add.reduceat(pts, first, axis=0) / count[:, None]
        to_light = light.position_in_world - mean
        to_light /= np.sqrt(dot_rows(to_light, to_light))[:, None]
        I_px = np.asarray(light.intensity_world(-to_light), np.float64)
        # The pixel's shadow rays are dealt out over its sub-pixels
        E_dir, se_dir, _ = direct_visibility(
            pts,
            normal,
            keys,
            max(1, -(-int(n_samples) // kk)),
            light,
            scene.everything,
            scene.ray_offset_m,
            intensity=np.take(I_px, inv, axis=0),
        )
        var_E = se_dir * se_dir
        if change is not None:  # and the gathered indirect light
            E_dir += np.maximum(
                interpolate_faces(obj.faces, change.E_object_indirect[k], prim, u, v), 0.0
            )
            var_E += change.E_object_stderr[start[k] + prim] ** 2
        scale = obj.albedo / math.pi
        L[flat] = scale * E_dir
        var[flat] = scale**2 * var_E
    return L.reshape(M, kk, 3), var.reshape(M, kk, 3)
