"""Object insertion: differential rendering of virtual objects into a photograph, fast.

Grosch, Müller, Kresse 2003, sections 3 and 4. Given the Pixel Data Array of a view
(:mod:`relight.insertion.pixel_data_array`) and the cached radiosity solution, inserting objects
(each a mesh,
an albedo and a placement) recomputes only what they change:

* **direct light**, only at the pixels the pixel-shaft hierarchy returns
  (:func:`relight.insertion.shafts.query_hierarchy`), by jittered shadow rays cast at the objects in
  their own frames first and at the scene only where an object blocks them
  (:func:`relight.insertion.shadow_rays.direct_change`): the change is exactly 0 where no object
  blocks a
  ray. Rays per pixel are a parameter, or chosen per pixel by the variance oracle;
* **indirect light** (:mod:`relight.insertion.indirect_change`): the objects' triangles join the
  radiosity system as patches, the changed system is re-solved from the cached solution by
  :func:`relight.transport.radiosity_solver.update_radiosity`, and each pixel's change is
  interpolated from the
  patches, or final-gathered where an object is close;
* **the objects' own pixels** are shaded with the light (goniometric), their shadows from the
  real geometry and from themselves, and their gathered indirect light;
* **differential rendering** (Fournier et al. 1993, Debevec 1998): composite = photo +
  (L_with - L_without), both from the same model, so the model's error cancels; a pixel no
  change reaches (``|dL|`` below ``change_threshold`` of the photo) is exactly the photo; a
  pixel showing an object is the model's L_with;
* **anti-aliasing** (section 4, :mod:`relight.insertion.antialias`): pixels with at least one
virtual
  sub-pixel are supersampled ``supersample`` x ``supersample``, the differential rendering
  done per sub-pixel, the indirect light taken at the pixel's centre.

The objects themselves (mesh, albedo, placement, their BVHs) are
:mod:`relight.insertion.inserted_object`;
this module composes the update and re-exports the names of both.

=========================  ============================================================
``shadow_rays``            shadow rays per changed pixel (the oracle's most); at
                           supersampled pixels dealt out over the sub-pixels
``adaptive``               oracle: start with ``adaptive_min_rays``, 4x more while the
                           standard error of dE exceeds ``oracle_rel_stderr`` x E
``supersample``            k: k x k sub-pixels at the objects' pixels (1: none)
``change_threshold``       a pixel whose radiance changes less in every channel (relative
                           to the photo) keeps the photo's value exactly
``object_rays``            rays per object triangle (form factors, its indirect light)
``gather_rays``            final-gather rays per object at pixels near it
=========================  ============================================================
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from relight.insertion.antialias import shade_objects
from relight.insertion.indirect_change import (
    GATHER_RAYS_PER_CHUNK,
    MAX_SYSTEM_BYTES,
    IndirectChange,
    ObjectPatches,
    SceneRadiosity,
    indirect_change,
    object_patches,
    pixel_indirect_change,
    vertex_average,
)
from relight.insertion.inserted_object import (
    LOOSE_BOX_FILL,
    InsertedObject,
    InsertionError,
    bounding_spheres,
    build_instances,
    loose_box,
    place_on_surface,
)
from relight.insertion.shadow_rays import (
    LightModel,
    adaptive_direct_change,
    direct_change,
    light_points,
)
from relight.transport.raycast import CompositeCaster, RayCaster

__all__ = [
    "GATHER_RAYS_PER_CHUNK",
    "LOOSE_BOX_FILL",
    "MAX_SYSTEM_BYTES",
    "MIN_RADIANCE_FRACTION",
    "IndirectChange",
    "InsertedObject",
    "InsertionError",
    "InsertionResult",
    "InsertionSettings",
    "ObjectPatches",
    "SceneRadiosity",
    "build_instances",
    "indirect_change",
    "insert_objects",
    "object_patches",
    "pixel_indirect_change",
    "place_on_surface",
    "vertex_average",
]

logger = logging.getLogger(__name__)

MIN_RADIANCE_FRACTION = 1e-3
"""The change threshold is relative to max(photo, this x the photo's mean)."""


def _candidates(hierarchy, objects: list[InsertedObject], lo, hi, cfg: InsertionSettings):
    """The shaft query: the pixels whose direct light the objects may change."""
    from relight.insertion.shafts import query_hierarchy

    use_tris = cfg.triangle_test == "always" or (
        cfg.triangle_test == "auto" and any(loose_box(o) for o in objects)
    )
    return query_hierarchy(
        hierarchy,
        lo,
        hi,
        [o.world_triangles for o in objects] if use_tris else None,
        per_pixel=cfg.per_pixel_shafts,
        max_fraction=cfg.max_candidate_fraction,
        spheres=bounding_spheres(objects),
    )


def _changed_enough(dL: np.ndarray, photo: np.ndarray, threshold: float) -> np.ndarray:
    """bool (N,): pixels whose radiance changes by more than ``threshold`` x their photo value
    (at least :data:`MIN_RADIANCE_FRACTION` x the photo's mean over them) in some channel."""
    floor = MIN_RADIANCE_FRACTION * max(float(photo.mean()) if photo.size else 0.0, 1e-300)
    a = np.abs(dL)
    change = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])
    scale = np.maximum(np.maximum(photo[:, 0], photo[:, 1]), photo[:, 2])
    return change > threshold * np.maximum(scale, floor)


def _put_rows(dst: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
    """``dst[rows] = values`` for a C-contiguous float32 (M, 3) ``dst``: the rows cast to
    float32 and scattered as 12-byte items (twice as fast as NumPy's row assignment)."""
    item = np.dtype((np.void, 12))
    src = np.ascontiguousarray(values, dtype=np.float32)
    dst.view(item).reshape(-1)[rows] = src.view(item).reshape(-1)


# ----------------------------------------------------------------------------------------
# The insertion of one request


@dataclass(frozen=True)
class InsertionSettings:
    """Parameters of :func:`insert_objects` (see the module docstring)."""

    shadow_rays: int = 16
    """Shadow rays per recomputed pixel (the oracle's most)."""
    adaptive: bool = False
    """Choose the rays per pixel by the variance oracle."""
    adaptive_min_rays: int = 4
    """The oracle's first pass."""
    oracle_rel_stderr: float = 0.02
    """The oracle adds rays while stderr(dE) > this x the pixel's irradiance."""
    supersample: int = 3
    """k: k x k sub-pixels at pixels that show an object."""
    per_pixel_shafts: bool = True
    """Refine the hierarchy's leaf blocks to single pixels."""
    triangle_test: str = "auto"
    """Test the objects' triangles against the leaf shafts, not only their bounds:
    ``"always"``, ``"never"``, or ``"auto"`` (for objects filling less than
    ``LOOSE_BOX_FILL`` of their bounding box, where the box culls poorly)."""
    max_candidate_fraction: float = 0.7
    """Stop culling and recompute every pixel when more than this share may change."""
    object_rays: int = 64
    """Rays per object patch for its form factors and indirect light (a square)."""
    patch_points: int = 16
    """Points per real patch for its change of direct light (a square)."""
    gather_rays: int = 16
    """Final-gather rays per object at pixels near it (a square)."""
    gather_min_form_factor: float = 0.05
    """Pixels seeing an object under more than this (bounding sphere) gather its light."""
    gather_max_pixels: int = 200_000
    """At most this many pixels gather (those that see the objects largest)."""
    change_threshold: float = 3e-3
    """Pixels whose radiance changes by less (relative to the photo) keep the photo."""
    radiosity_tol: float = 1e-5
    """Relative error bound of the incremental radiosity solve."""
    max_object_patches: int = 4000
    """Objects with more triangles join the radiosity system as this many patches."""
    ray_offset_m: float | None = None
    """Secondary-ray offset, metres (default: the Pixel Data Array's)."""


@dataclass(frozen=True)
class InsertionResult:
    """A composite and what it took.

    Attributes
    ----------
    composite : float32 (H, W, 3), linear, photo units
    stderr : float32 (H, W, 3), Monte Carlo standard error of the composite (0 = the photo)
    changed : bool (H, W), pixels whose composite is not the photo
    candidates : bool (H, W), pixels the shaft hierarchy returned
    object_coverage : float32 (H, W), fraction of each pixel's sub-pixels on an object
    dL : float32 (H, W, 3), L_with - L_without of the real surface at the pixel centres
    figures : dict (seconds, pixels_recomputed, shaft_tests, shadow_rays, supersample,
        error_estimate and more)
    """

    composite: np.ndarray
    stderr: np.ndarray
    changed: np.ndarray
    candidates: np.ndarray
    object_coverage: np.ndarray
    dL: np.ndarray
    figures: dict


def insert_objects(
    pixel_data,
    photo: np.ndarray,
    camera,
    mesh,
    scene: RayCaster,
    light: LightModel,
    objects: list[InsertedObject],
    reflectance_per_polygon: np.ndarray,
    radiosity: SceneRadiosity | None = None,
    *,
    rng: np.random.Generator,
    settings: InsertionSettings | None = None,
    bvh_cache: dict | None = None,
) -> InsertionResult:
    """Insert objects into a photograph by differential rendering (see the module docstring).

    Parameters
    ----------
    pixel_data : :class:`relight.insertion.pixel_data_array.PixelData` of the view, made without
    the objects
    photo : float (H, W, 3), the view's HDR photograph, linear
    camera : :class:`relight.core.cameras.ViewCamera` of the view
    mesh : :class:`relight.core.mesh_io.PolygonMesh`, the real geometry (``scene`` is its BVH)
    scene : RayCaster over ``mesh``
    light : LightModel
    objects : list of InsertedObject (at least one)
    reflectance_per_polygon : float (n_polygons, 3)
    radiosity : SceneRadiosity or None (no change of indirect light, objects lit directly)
    rng : numpy Generator
    settings : InsertionSettings
    bvh_cache : optional dict reused across calls: an object only moved keeps its BVH

    Returns
    -------
    InsertionResult

    Raises
    ------
    InsertionError
        No objects, a photo or camera of another size than the Pixel Data Array.
    """
    from relight.insertion.antialias import (
        footprint,
        pixels_touching_objects,
        resolve,
        trace_subpixels,
    )

    t_start = time.perf_counter()
    cfg = settings or InsertionSettings()
    if not objects:
        raise InsertionError("an insertion needs at least one object")
    H, W = pixel_data.shape
    photo = np.asarray(photo)
    if photo.shape != (H, W, 3) or (camera.height, camera.width) != (H, W):
        raise InsertionError(
            f"photo {photo.shape} and camera {camera.width}x{camera.height} must match the "
            f"Pixel Data Array ({W}x{H})"
        )
    eps = float(cfg.ray_offset_m if cfg.ray_offset_m is not None else pixel_data.ray_offset_m)
    instances = build_instances(objects, bvh_cache)
    everything = CompositeCaster(scene, instances)
    # Flat views of the Pixel Data Array (memory-mapped: only the pixels indexed are read)
    point = np.asarray(pixel_data.point).reshape(-1, 3)
    normal = np.asarray(pixel_data.normal).reshape(-1, 3)
    seconds = {}

    # Direct light: the pixels the shaft hierarchy returns, shadow rays at the objects
    t0 = time.perf_counter()
    lo = np.array([o.world_box[0] for o in objects])
    hi = np.array([o.world_box[1] for o in objects])
    q = _candidates(pixel_data.hierarchy, objects, lo, hi, cfg)
    cand = np.flatnonzero(q.mask.reshape(-1))
    seconds["query"] = time.perf_counter() - t0
    x_c = np.take(point, cand, axis=0).astype(np.float64, copy=False)
    n_c = np.take(normal, cand, axis=0).astype(np.float64)
    # Pixels the scene cannot shadow: their rays are cast at the objects only (exact)
    free = pixel_data.scene_free_for(scene, eps, light_points(light.sampler))
    free_c = None if free is None else np.take(free, cand)
    # The light's intensity toward the pixels, if the Pixel Data Array keeps this light's
    I_c = pixel_data.light_intensity_for(light, cand)
    if cfg.adaptive:
        E_before = np.take(np.asarray(pixel_data.E_direct).reshape(-1, 3), cand, axis=0) + np.take(
            np.asarray(pixel_data.E_indirect).reshape(-1, 3), cand, axis=0
        )
        dc = adaptive_direct_change(
            x_c,
            n_c,
            cand,
            E_before,
            light,
            instances,
            scene,
            eps,
            min_rays=min(cfg.adaptive_min_rays, cfg.shadow_rays),
            max_rays=cfg.shadow_rays,
            rel_stderr=cfg.oracle_rel_stderr,
            scene_free=free_c,
            intensity=I_c,
        )
    else:
        dc = direct_change(
            x_c, n_c, cand, cfg.shadow_rays, light, instances, scene, eps, free_c, I_c
        )
    seconds["direct"] = time.perf_counter() - t0

    # Indirect light: the joint radiosity system, then every visible pixel's change
    t0 = time.perf_counter()
    change = None
    ind_figures: dict = {}
    if radiosity is None:
        touched = cand  # the pixels that can change (sorted flat indices)
        dE_dir, dE_ind, var_E = dc.dE, np.zeros((cand.size, 3)), dc.stderr**2
    else:
        touched = np.flatnonzero(np.asarray(pixel_data.valid).ravel())
        at = np.searchsorted(touched, cand)
        dE_dir = np.zeros((touched.size, 3))
        var_E = np.zeros((touched.size, 3))
        dE_dir[at], var_E[at] = dc.dE, dc.stderr**2
        change = indirect_change(
            radiosity,
            objects,
            instances,
            light,
            scene,
            rng=rng,
            object_rays=cfg.object_rays,
            patch_points=cfg.patch_points,
            shadow_rays=cfg.shadow_rays,
            ray_offset_m=eps,
            tol=cfg.radiosity_tol,
            max_object_patches=cfg.max_object_patches,
        )
        dE_ind, se_ind, gathered, gather_rays = pixel_indirect_change(
            np.asarray(point[touched], np.float64),
            np.asarray(normal[touched], np.float64),
            np.asarray(pixel_data.patch).reshape(-1)[touched],
            np.asarray(pixel_data.patch_u).reshape(-1)[touched],
            np.asarray(pixel_data.patch_v).reshape(-1)[touched],
            change,
            radiosity,
            objects,
            instances,
            light,
            scene,
            rng=rng,
            gather_rays=cfg.gather_rays,
            min_form_factor=cfg.gather_min_form_factor,
            max_gather_points=cfg.gather_max_pixels,
            ray_offset_m=eps,
        )
        var_E += se_ind**2
        ind_figures = dict(
            change.figures, pixels_gathered=int(gathered.sum()), gather_rays=int(gather_rays)
        )
    seconds["indirect"] = time.perf_counter() - t0

    # Differential rendering of the real pixels: photo + (L_with - L_without)
    t0 = time.perf_counter()
    flat_photo = photo.reshape(-1, 3)
    rho_t = np.take(np.asarray(pixel_data.reflectance).reshape(-1, 3), touched, axis=0)
    dL_t = rho_t.astype(np.float64) / math.pi * (dE_dir if radiosity is None else dE_dir + dE_ind)
    photo_t = np.take(flat_photo, touched, axis=0).astype(np.float64, copy=False)
    big = _changed_enough(dL_t, photo_t, cfg.change_threshold)
    if radiosity is None:  # touched is cand
        big |= dc.changed
    else:
        big[np.searchsorted(touched, cand[dc.changed])] = True
    composite = flat_photo.astype(np.float32)
    stderr = np.zeros((H * W, 3), np.float32)
    dL = np.zeros((H * W, 3), np.float32)
    changed = np.zeros(H * W, bool)
    keep = np.flatnonzero(big)
    hit = np.take(touched, keep)
    changed[hit] = True
    _put_rows(composite, hit, np.take(photo_t, keep, axis=0) + np.take(dL_t, keep, axis=0))
    _put_rows(
        stderr,
        hit,
        np.take(rho_t, keep, axis=0) / math.pi * np.sqrt(np.take(var_E, keep, axis=0)),
    )
    _put_rows(dL, touched, dL_t)

    seconds["composite"] = time.perf_counter() - t0

    # Pixels showing an object: k x k sub-pixels, differential rendering per sub-pixel
    t0 = time.perf_counter()
    k = int(cfg.supersample)
    v0, v1, u0, u1 = footprint(camera, lo, hi)
    rect = (np.arange(v0, v1)[:, None] * W + np.arange(u0, u1)[None, :]).ravel()
    sub = trace_subpixels(
        camera, pixels_touching_objects(camera, rect, k, everything), k, everything
    )
    sub = sub.select(sub.virtual.any(axis=1))
    coverage = np.zeros(H * W, np.float32)
    aa_rays = rect.size * k * k
    if sub.pixel.size:
        L_virt, var_virt = shade_objects(
            sub, objects, change, light, everything, cfg.shadow_rays, eps
        )
        rows, cols = np.nonzero(sub.real)
        dL_real = np.zeros(sub.geom.shape + (3,))
        var_real = np.zeros(sub.geom.shape + (3,))
        if rows.size:
            prim = sub.prim[rows, cols]
            n_sub = scene.face_normals[prim].copy()
            n_sub[np.einsum("ij,ij->i", n_sub, sub.direction[rows, cols]) > 0] *= -1.0
            keys = (1 << 46) + sub.pixel[rows] * k * k + cols
            d_sub = direct_change(
                sub.point[rows, cols],
                n_sub,
                keys,
                -(-cfg.shadow_rays // (k * k)),
                light,
                instances,
                scene,
                eps,
            )
            aa_rays += d_sub.rays
            rho_sub = np.asarray(reflectance_per_polygon, np.float64)[mesh.face_polygon[prim]]
            # The indirect light of a real sub-pixel: its pixel centre's (paper, section 4)
            centre = np.searchsorted(touched, sub.pixel[rows])
            known = centre < touched.size
            known[known] = touched[centre[known]] == sub.pixel[rows][known]
            dE_ind_c = np.zeros((rows.size, 3))
            dE_ind_c[known] = dE_ind[centre[known]]
            dL_real[rows, cols] = rho_sub / math.pi * (d_sub.dE + dE_ind_c)
            var_real[rows, cols] = (rho_sub / math.pi) ** 2 * d_sub.stderr**2
        c_px, se_px, cov = resolve(sub, flat_photo[sub.pixel], dL_real, L_virt, var_real, var_virt)
        composite[sub.pixel] = c_px
        stderr[sub.pixel] = se_px
        coverage[sub.pixel] = cov
        changed[sub.pixel] = True
    seconds["antialias"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start

    changed_px = np.flatnonzero(changed)
    se = np.take(stderr, changed_px, axis=0)
    err = (se[:, 0] + se[:, 1] + se[:, 2]) / 3.0 if se.size else np.zeros(1)
    figures = {
        "seconds": seconds["total"],
        "seconds_by_phase": seconds,
        "pixels_recomputed": int(cand.size),
        "pixels_changed": int(changed_px.size),
        "pixels_object": int(sub.pixel.size),
        "shaft_tests": int(q.shafts_tested),
        "triangle_tests": int(q.triangle_tests),
        "culling_fallback": bool(q.fallback),
        "shadow_rays": int(dc.rays),
        "shadow_rays_per_pixel": cfg.shadow_rays
        if not cfg.adaptive
        else float(dc.n_samples.mean() if cand.size else 0.0),
        "antialias_rays": int(aa_rays),
        "supersample": k,
        "error_estimate": {
            "mean_stderr": float(err.mean()),
            "max_stderr": float(err.max()),
            "what": "Monte Carlo standard error of the changed pixels, photo radiance units",
        },
        "indirect": ind_figures,
    }
    logger.info("inserted %d objects in %.2f s: %s", len(objects), seconds["total"], figures)
    img = lambda a: a.reshape(H, W, *a.shape[1:])  # noqa: E731
    return InsertionResult(
        composite=img(composite),
        stderr=img(stderr),
        changed=img(changed),
        candidates=q.mask,
        object_coverage=img(coverage),
        dL=img(dL),
        figures=figures,
    )
