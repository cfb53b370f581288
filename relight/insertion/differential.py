"""Object insertion: differential rendering of virtual objects into a photograph, fast.

Grosch, Müller, Kresse 2003, sections 3 and 4. Given the Pixel Data Array of a view
(:mod:`relight.insertion.pixel_data_array`) and the cached radiosity solution, inserting
objects (each a mesh, an albedo and a placement, :mod:`relight.insertion.inserted_object`)
recomputes only what they change:

* **direct light**, only at the pixels the pixel-shaft hierarchy returns
  (:func:`relight.insertion.shaft_query.query_hierarchy`), by jittered shadow rays cast at
  the objects in their own frames first and at the scene only where an object blocks them
  (:func:`relight.insertion.shadow_rays.direct_change`): the change is exactly 0 where no
  object blocks a ray. Rays per pixel are a parameter, or chosen per pixel by the variance
  oracle;
* **indirect light** (:mod:`relight.insertion.indirect_change`): the objects' triangles join
  the radiosity system as patches, the changed system is re-solved from the cached solution,
  and each pixel's change is interpolated from the patches, or final-gathered where an
  object is close (:mod:`relight.insertion.pixel_indirect`);
* **the objects' own pixels** are shaded with the light (goniometric), their shadows from the
  real geometry and from themselves, and their gathered indirect light;
* **differential rendering** (Fournier et al. 1993, Debevec 1998): composite = photo +
  (L_with - L_without), both from the same model, so the model's error cancels; a pixel no
  change reaches (``|dL|`` below ``change_threshold`` of the photo) is exactly the photo; a
  pixel showing an object is the model's L_with;
* **anti-aliasing** (section 4, :mod:`relight.insertion.antialias`): pixels with at least one
  virtual sub-pixel are supersampled ``supersample`` x ``supersample``, the differential
  rendering done per sub-pixel, the indirect light taken at the pixel's centre.

The parameters are :class:`relight.insertion.request.InsertionSettings`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.core.light import Light
from relight.insertion.antialias import (
    footprint,
    pixels_touching_objects,
    real_subpixel_change,
    resolve,
    shade_objects,
    trace_subpixels,
)
from relight.insertion.indirect_change import IndirectChange, SceneRadiosity, indirect_change
from relight.insertion.inserted_object import (
    InsertedObject,
    InsertionError,
    bounding_spheres,
    build_instances,
    loose_box,
)
from relight.insertion.pixel_indirect import SurfacePoints, pixel_indirect_change
from relight.insertion.request import InsertionScene, InsertionSettings
from relight.insertion.shadow_rays import DirectChange, adaptive_direct_change, direct_change
from relight.insertion.shadow_segments import light_points
from relight.transport.raycast import RayCaster

if TYPE_CHECKING:
    from relight.core.cameras import ViewCamera
    from relight.core.mesh_io import PolygonMesh
    from relight.insertion.pixel_data_array import PixelData

logger = logging.getLogger(__name__)

MIN_RADIANCE_FRACTION = 1e-3
"""The change threshold is relative to max(photo, this x the photo's mean)."""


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


@dataclass(frozen=True)
class _DirectUpdate:
    """The direct-light pass: the shaft query (and its seconds), its candidate pixels (sorted
    flat indices) and their change of direct irradiance."""

    query: object
    seconds_query: float
    cand: np.ndarray
    dc: DirectChange


@dataclass(frozen=True)
class _PixelChange:
    """The change of irradiance at the pixels that can change, ``touched`` (sorted flat
    indices: the candidates, or every valid pixel when the indirect light changes too).

    dE_dir, dE_ind, var_E : float64 (T, 3); change : the joint system's solution (None: the
    objects are lit directly, ``dE_ind`` is 0); figures : the indirect pass's
    """

    touched: np.ndarray
    dE_dir: np.ndarray
    dE_ind: np.ndarray
    var_E: np.ndarray
    change: IndirectChange | None
    figures: dict


@dataclass(frozen=True)
class _Images:
    """The flat (H W, ...) buffers of an :class:`InsertionResult`, filled pass by pass."""

    composite: np.ndarray
    stderr: np.ndarray
    dL: np.ndarray
    changed: np.ndarray
    coverage: np.ndarray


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


def _flat(pixel_data, name: str) -> np.ndarray:
    """A per-pixel array of the Pixel Data Array as (H W, ...) (memory-mapped: only the
    pixels indexed are read)."""
    a = np.asarray(getattr(pixel_data, name))
    return a.reshape(-1, 3) if a.ndim == 3 else a.reshape(-1)


def _direct_update(pixel_data, where: InsertionScene, cfg: InsertionSettings) -> _DirectUpdate:
    """Direct light: the pixels the shaft hierarchy returns, shadow rays at the objects."""
    from relight.insertion.shaft_query import query_hierarchy

    t0 = time.perf_counter()
    objects, light, eps = where.objects, where.light, where.ray_offset_m
    use_tris = cfg.triangle_test == "always" or (
        cfg.triangle_test == "auto" and any(loose_box(o) for o in objects)
    )
    q = query_hierarchy(
        pixel_data.hierarchy,
        np.array([o.world_box[0] for o in objects]),
        np.array([o.world_box[1] for o in objects]),
        [o.world_triangles for o in objects] if use_tris else None,
        per_pixel=cfg.per_pixel_shafts,
        max_fraction=cfg.max_candidate_fraction,
        spheres=bounding_spheres(objects),
    )
    cand = np.flatnonzero(q.mask.reshape(-1))
    seconds_query = time.perf_counter() - t0
    x_c = np.take(_flat(pixel_data, "point"), cand, axis=0).astype(np.float64, copy=False)
    n_c = np.take(_flat(pixel_data, "normal"), cand, axis=0).astype(np.float64)
    # Pixels the scene cannot shadow: their rays are cast at the objects only (exact)
    free = pixel_data.scene_free_for(where.scene, eps, light_points(light.drawn()))
    free_c = None if free is None else np.take(free, cand)
    # The light's intensity toward the pixels, if the Pixel Data Array keeps this light's
    I_c = pixel_data.light_intensity_for(light, cand)
    args = (x_c, n_c, cand)
    if not cfg.adaptive:
        dc = direct_change(
            *args, cfg.shadow_rays, light, where.instances, where.scene, eps, free_c, I_c
        )
        return _DirectUpdate(q, seconds_query, cand, dc)
    E_before = np.take(_flat(pixel_data, "E_direct"), cand, axis=0) + np.take(
        _flat(pixel_data, "E_indirect"), cand, axis=0
    )
    dc = adaptive_direct_change(
        *args,
        E_before,
        light,
        where.instances,
        where.scene,
        eps,
        min_rays=min(cfg.adaptive_min_rays, cfg.shadow_rays),
        max_rays=cfg.shadow_rays,
        rel_stderr=cfg.oracle_rel_stderr,
        scene_free=free_c,
        intensity=I_c,
    )
    return _DirectUpdate(q, seconds_query, cand, dc)


def _pixel_change(
    pixel_data,
    direct: _DirectUpdate,
    radiosity: SceneRadiosity | None,
    where: InsertionScene,
    cfg: InsertionSettings,
    rng: np.random.Generator,
) -> _PixelChange:
    """Indirect light: the joint radiosity system, then every visible pixel's change."""
    cand, dc = direct.cand, direct.dc
    if radiosity is None:  # the pixels that can change are the candidates
        return _PixelChange(cand, dc.dE, np.zeros((cand.size, 3)), dc.stderr**2, None, {})
    touched = np.flatnonzero(np.asarray(pixel_data.valid).ravel())
    at = np.searchsorted(touched, cand)
    dE_dir = np.zeros((touched.size, 3))
    var_E = np.zeros((touched.size, 3))
    dE_dir[at], var_E[at] = dc.dE, dc.stderr**2
    change = indirect_change(radiosity, where, cfg, rng)
    surface = SurfacePoints(
        np.asarray(_flat(pixel_data, "point")[touched], np.float64),
        np.asarray(_flat(pixel_data, "normal")[touched], np.float64),
        _flat(pixel_data, "patch")[touched],
        _flat(pixel_data, "patch_u")[touched],
        _flat(pixel_data, "patch_v")[touched],
    )
    dE_ind, se_ind, gathered, gather_rays = pixel_indirect_change(
        surface, change, radiosity, where, cfg, rng
    )
    var_E += se_ind**2
    figures = dict(
        change.figures, pixels_gathered=int(gathered.sum()), gather_rays=int(gather_rays)
    )
    return _PixelChange(touched, dE_dir, dE_ind, var_E, change, figures)


def _real_pixels(
    pixel_data,
    flat_photo: np.ndarray,
    direct: _DirectUpdate,
    pc: _PixelChange,
    cfg: InsertionSettings,
) -> _Images:
    """Differential rendering of the real pixels: photo + (L_with - L_without) where the
    change is large enough (or an object blocked a shadow ray), the photo elsewhere."""
    touched, cand, dc = pc.touched, direct.cand, direct.dc
    rho_t = np.take(_flat(pixel_data, "reflectance"), touched, axis=0)
    dE = pc.dE_dir if pc.change is None else pc.dE_dir + pc.dE_ind
    dL_t = rho_t.astype(np.float64) / math.pi * dE
    photo_t = np.take(flat_photo, touched, axis=0).astype(np.float64, copy=False)
    big = _changed_enough(dL_t, photo_t, cfg.change_threshold)
    if pc.change is None:  # touched is cand
        big |= dc.changed
    else:
        big[np.searchsorted(touched, cand[dc.changed])] = True
    n_pixels = flat_photo.shape[0]
    out = _Images(
        composite=flat_photo.astype(np.float32),
        stderr=np.zeros((n_pixels, 3), np.float32),
        dL=np.zeros((n_pixels, 3), np.float32),
        changed=np.zeros(n_pixels, bool),
        coverage=np.zeros(n_pixels, np.float32),
    )
    keep = np.flatnonzero(big)
    hit = np.take(touched, keep)
    out.changed[hit] = True
    _put_rows(out.composite, hit, np.take(photo_t, keep, axis=0) + np.take(dL_t, keep, axis=0))
    _put_rows(
        out.stderr,
        hit,
        np.take(rho_t, keep, axis=0) / math.pi * np.sqrt(np.take(pc.var_E, keep, axis=0)),
    )
    _put_rows(out.dL, touched, dL_t)
    return out


def _object_pixels(
    camera,
    mesh,
    reflectance_per_polygon: np.ndarray,
    where: InsertionScene,
    pc: _PixelChange,
    cfg: InsertionSettings,
    flat_photo: np.ndarray,
    out: _Images,
) -> tuple[int, int]:
    """Pixels showing an object: k x k sub-pixels, differential rendering per sub-pixel,
    written into ``out``. Returns the pixels and the rays cast."""
    k = int(cfg.supersample)
    W = camera.width
    lo = np.array([o.world_box[0] for o in where.objects])
    hi = np.array([o.world_box[1] for o in where.objects])
    v0, v1, u0, u1 = footprint(camera, lo, hi)
    rect = (np.arange(v0, v1)[:, None] * W + np.arange(u0, u1)[None, :]).ravel()
    everything = where.everything
    sub = trace_subpixels(
        camera, pixels_touching_objects(camera, rect, k, everything), k, everything
    )
    sub = sub.select(sub.virtual.any(axis=1))
    rays = rect.size * k * k
    if sub.pixel.size:
        L_virt, var_virt = shade_objects(sub, where, pc.change, cfg.shadow_rays)
        rho_face = np.asarray(reflectance_per_polygon, np.float64)[mesh.face_polygon]
        dL_real, var_real, sub_rays = real_subpixel_change(
            sub, where, rho_face, (pc.touched, pc.dE_ind), cfg.shadow_rays
        )
        rays += sub_rays
        c_px, se_px, cov = resolve(sub, flat_photo[sub.pixel], dL_real, L_virt, var_real, var_virt)
        out.composite[sub.pixel] = c_px
        out.stderr[sub.pixel] = se_px
        out.coverage[sub.pixel] = cov
        out.changed[sub.pixel] = True
    return int(sub.pixel.size), rays


def _figures(
    direct: _DirectUpdate,
    pc: _PixelChange,
    out: _Images,
    cfg: InsertionSettings,
    seconds: dict,
    object_pixels: int,
    aa_rays: int,
) -> dict:
    """The figures of an insertion (its report): times, pixels, rays, error estimate."""
    q, dc = direct.query, direct.dc
    changed_px = np.flatnonzero(out.changed)
    se = np.take(out.stderr, changed_px, axis=0)
    err = (se[:, 0] + se[:, 1] + se[:, 2]) / 3.0 if se.size else np.zeros(1)
    return {
        "seconds": seconds["total"],
        "seconds_by_phase": seconds,
        "pixels_recomputed": int(direct.cand.size),
        "pixels_changed": int(changed_px.size),
        "pixels_object": object_pixels,
        "shaft_tests": int(q.shafts_tested),
        "triangle_tests": int(q.triangle_tests),
        "culling_fallback": bool(q.fallback),
        "shadow_rays": int(dc.rays),
        "shadow_rays_per_pixel": cfg.shadow_rays
        if not cfg.adaptive
        else float(dc.n_samples.mean() if direct.cand.size else 0.0),
        "antialias_rays": int(aa_rays),
        "supersample": int(cfg.supersample),
        "error_estimate": {
            "mean_stderr": float(err.mean()),
            "max_stderr": float(err.max()),
            "what": "Monte Carlo standard error of the changed pixels, photo radiance units",
        },
        "indirect": pc.figures,
    }


def _checked_photo(pixel_data, photo: np.ndarray, camera, objects: list) -> np.ndarray:
    """The photo as an array, checked against the Pixel Data Array and the camera."""
    if not objects:
        raise InsertionError("an insertion needs at least one object")
    H, W = pixel_data.shape
    photo = np.asarray(photo)
    if photo.shape != (H, W, 3) or (camera.height, camera.width) != (H, W):
        raise InsertionError(
            f"photo {photo.shape} and camera {camera.width}x{camera.height} must match the "
            f"Pixel Data Array ({W}x{H})"
        )
    return photo


def insert_objects(
    pixel_data: PixelData,
    photo: np.ndarray,
    camera: ViewCamera,
    mesh: PolygonMesh,
    scene: RayCaster,
    light: Light,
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
    pixel_data : :class:`relight.insertion.pixel_data_array.PixelData` of the view, made
        without the objects
    photo : float (H, W, 3), the view's HDR photograph, linear
    camera : :class:`relight.core.cameras.ViewCamera` of the view
    mesh : :class:`relight.core.mesh_io.PolygonMesh`, the real geometry (``scene`` is its BVH)
    scene : RayCaster over ``mesh``
    light : Light with its sampler (:meth:`relight.core.light.Light.with_sampler`)
    objects : list of InsertedObject (at least one)
    reflectance_per_polygon : float (n_polygons, 3)
    radiosity : SceneRadiosity or None (no change of indirect light, objects lit directly)
    rng : numpy Generator
    settings : InsertionSettings
    bvh_cache : optional dict reused across calls: an object only moved keeps its BVH

    Raises
    ------
    InsertionError
        No objects, a photo or camera of another size than the Pixel Data Array.
    """
    t_start = time.perf_counter()
    cfg = settings or InsertionSettings()
    photo = _checked_photo(pixel_data, photo, camera, objects)
    eps = float(cfg.ray_offset_m if cfg.ray_offset_m is not None else pixel_data.ray_offset_m)
    where = InsertionScene(scene, objects, build_instances(objects, bvh_cache), light, eps)
    t0 = time.perf_counter()
    direct = _direct_update(pixel_data, where, cfg)
    seconds = {"query": direct.seconds_query, "direct": time.perf_counter() - t0}
    t0 = time.perf_counter()
    pc = _pixel_change(pixel_data, direct, radiosity, where, cfg, rng)
    seconds["indirect"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    flat_photo = photo.reshape(-1, 3)
    out = _real_pixels(pixel_data, flat_photo, direct, pc, cfg)
    seconds["composite"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    object_pixels, aa_rays = _object_pixels(
        camera, mesh, reflectance_per_polygon, where, pc, cfg, flat_photo, out
    )
    seconds["antialias"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    figures = _figures(direct, pc, out, cfg, seconds, object_pixels, aa_rays)
    logger.info("inserted %d objects in %.2f s: %s", len(objects), seconds["total"], figures)
    H, W = pixel_data.shape
    return InsertionResult(
        composite=out.composite.reshape(H, W, 3),
        stderr=out.stderr.reshape(H, W, 3),
        changed=out.changed.reshape(H, W),
        candidates=direct.query.mask,
        object_coverage=out.coverage.reshape(H, W),
        dL=out.dL.reshape(H, W, 3),
        figures=figures,
    )
