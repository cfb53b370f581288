"""Render a :class:`~examples.scene_description.SceneDescription` with Mitsuba 3, and check it.

Mitsuba 3 is the *independent* renderer the accuracy tests of relight (Grosch, Müller, Kresse
2003) compare against. This module builds the scene with ``mi.load_dict`` and renders:

====================================  =======================================================
function                              what it returns
====================================  =======================================================
:func:`select_variant`                ``llvm_ad_rgb`` when it works, else ``scalar_rgb``
:func:`render_photo`                  the path-traced HDR photo, float32 (H, W, 3), linear
:func:`camera_check`                  how far Mitsuba's camera is from the COLMAP model, px
:func:`direct_light_check`            a ``max_depth=2`` render against L = ρ/π I cos θ / r²
====================================  =======================================================

Scene construction (all transforms are passed as explicit matrices, nothing is left to
``look_at`` conventions):

- sensor ``perspective``, ``fov_axis: x``, ``to_world`` columns = (-x_cam, -y_cam, z_cam,
  centre): Mitsuba's camera looks along local +z with +x to the image's *left* and +y up,
  COLMAP's along +z with x right, y down; film ``hdrfilm`` ``rgb``, ``rfilter: box`` (a pixel
  is the plain average of its samples over its square; the upper-left pixel's centre is film
  position (0.5, 0.5) px, as in COLMAP);
- every polygon a ``rectangle`` with to_world columns (a/2, b/2, n, centre) for edges a, b, a
  one-sided ``diffuse`` BSDF on its front (the normal side);
- the light a ``spot`` with to_world columns = the light frame of
  :func:`examples.spot_profile.light_frame_rows` (see that module for its exact profile);
- the inserted object the bundle's own ``objects/sphere.obj``, ``face_normals: true``;
- integrator ``path`` with ``max_depth`` (Mitsuba counts the camera segment: 2 = direct light
  only), sampler ``independent``; spp are rendered in passes of ``spp_per_pass`` with seeds
  ``seed * 65536 + pass`` (deterministic for a given variant).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from examples.geometry import PinholeModel, QuadCaster, pinhole_model, pixel_rays, project
from examples.scene_description import SceneDescription
from examples.spot_profile import SpotGeometry

log = logging.getLogger(__name__)

LLVM_LIBRARY = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"
"""Where Dr.Jit finds LLVM on the project's machines (``DRJIT_LIBLLVM_PATH``)."""

VARIANTS = ("llvm_ad_rgb", "scalar_rgb")

_selected: dict[str, str] = {}


class MitsubaUnavailableError(RuntimeError):
    """Mitsuba 3 (or the requested variant) cannot be loaded."""


def select_variant(preferred: str | None = None):
    """Import Mitsuba and set its variant; return the module.

    ``preferred`` (or env ``RELIGHT_MITSUBA_VARIANT``) forces one; otherwise ``llvm_ad_rgb``
    is tried first (``DRJIT_LIBLLVM_PATH`` is set to :data:`LLVM_LIBRARY` if unset or empty and
    the file exists), then ``scalar_rgb``. The choice is remembered for the process.
    """
    if not os.environ.get("DRJIT_LIBLLVM_PATH") and Path(LLVM_LIBRARY).is_file():
        os.environ["DRJIT_LIBLLVM_PATH"] = LLVM_LIBRARY
    try:
        import mitsuba as mi
    except ImportError as exc:  # pragma: no cover - mitsuba is a dev dependency
        raise MitsubaUnavailableError(f"mitsuba is not installed ({exc})") from exc
    wanted = preferred or os.environ.get("RELIGHT_MITSUBA_VARIANT")
    if wanted is None and "auto" in _selected:
        wanted = _selected["auto"]
    candidates = (wanted,) if wanted else VARIANTS
    errors = []
    for variant in candidates:
        try:
            mi.set_variant(variant)
            if variant.startswith("llvm"):
                mi.load_dict({"type": "scene"})  # fails here if the LLVM backend is broken
        except Exception as exc:  # noqa: BLE001 - any failure means: try the next variant
            errors.append(f"{variant}: {exc}")
            continue
        if not wanted:
            _selected["auto"] = variant
        return mi
    raise MitsubaUnavailableError("no usable Mitsuba variant: " + "; ".join(errors))


def variant_name() -> str:
    import mitsuba as mi

    return mi.variant()


# --------------------------------------------------------------------------------------------
# Scene construction


def _transform(mi, columns: list[np.ndarray], origin: np.ndarray):
    m = np.eye(4)
    for i, col in enumerate(columns):
        m[:3, i] = col
    m[:3, 3] = origin
    return mi.ScalarTransform4f(m.tolist())


def sensor_dict(mi, model: PinholeModel, fov_x_deg: float, sampler: dict) -> dict:
    """Mitsuba perspective sensor matching the COLMAP ``model`` (principal point centred)."""
    if abs(model.cx - model.width / 2) > 1e-9 or abs(model.cy - model.height / 2) > 1e-9:
        raise ValueError("only a centred principal point is supported")
    return {
        "type": "perspective",
        "fov": float(fov_x_deg),
        "fov_axis": "x",
        "near_clip": 1e-3,
        "to_world": _transform(mi, [-model.R[0], -model.R[1], model.R[2]], model.center_in_world),
        "film": {
            "type": "hdrfilm",
            "width": model.width,
            "height": model.height,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": sampler,
    }


def spot_dict(mi, desc: SceneDescription) -> dict:
    spot = SpotGeometry.from_light(desc.light)
    out = {
        "type": "spot",
        "intensity": {"type": "rgb", "value": list(desc.light.rgb)},
        "cutoff_angle": float(desc.light.cutoff_deg),
        "beam_width": float(desc.light.beam_deg),
        "to_world": _transform(mi, list(spot.frame_rows), spot.position),
    }
    if spot.texture is not None:
        bitmap = mi.Bitmap(np.ascontiguousarray(spot.texture, dtype=np.float32))
        out["texture"] = {
            "type": "bitmap",
            "bitmap": bitmap,
            "raw": True,
            "filter_type": "bilinear",
            "wrap_mode": "clamp",
        }
    return out


def scene_dict(
    mi,
    desc: SceneDescription,
    *,
    integrator: dict,
    sampler: dict,
    object_obj: Path | None = None,
) -> dict:
    """The ``mi.load_dict`` dict of ``desc``; with ``object_obj`` the sphere is inserted."""
    model = pinhole_model(desc.camera)
    scene = {
        "type": "scene",
        "integrator": integrator,
        "sensor": sensor_dict(mi, model, desc.camera.fov_x_deg, sampler),
        "light": spot_dict(mi, desc),
    }
    for quad in desc.quads():
        c = quad.corners_array
        a, b = c[1] - c[0], c[3] - c[0]
        scene[f"poly_{quad.name}"] = {
            "type": "rectangle",
            "to_world": _transform(mi, [a / 2, b / 2, quad.normal], c[0] + (a + b) / 2),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(quad.rgb)}},
        }
    if object_obj is not None:
        if desc.sphere is None:
            raise ValueError(f"scene {desc.name!r} has no sphere to insert")
        scene["object_sphere"] = {
            "type": "obj",
            "filename": str(object_obj),
            "face_normals": True,
            "to_world": _transform(mi, list(np.eye(3)), np.array(desc.sphere.center)),
            "bsdf": {
                "type": "diffuse",
                "reflectance": {"type": "rgb", "value": list(desc.sphere.rgb)},
            },
        }
    return scene


def _centre_sampler() -> dict:
    """One sample per pixel, exactly at the pixel centre."""
    return {"type": "stratified", "sample_count": 1, "jitter": False}


# --------------------------------------------------------------------------------------------
# Renders


def render_photo(
    desc: SceneDescription,
    *,
    seed: int,
    object_obj: Path | None = None,
    variant: str | None = None,
) -> np.ndarray:
    """Path-trace the photo: float32 (H, W, 3), linear radiance (Mitsuba's units).

    ``desc.render.spp`` samples in passes of ``spp_per_pass`` (seeds ``seed * 65536 + p``).
    """
    mi = select_variant(variant)
    settings = desc.render
    per_pass = min(settings.spp, settings.spp_per_pass)
    passes = [per_pass] * (settings.spp // per_pass)
    if settings.spp % per_pass:
        passes.append(settings.spp % per_pass)
    scene = mi.load_dict(
        scene_dict(
            mi,
            desc,
            integrator={"type": "path", "max_depth": settings.max_depth},
            sampler={"type": "independent", "sample_count": per_pass},
            object_obj=object_obj,
        )
    )
    total = np.zeros((desc.camera.height, desc.camera.width, 3), dtype=np.float64)
    for p, spp in enumerate(passes):
        image = np.array(mi.render(scene, spp=spp, seed=seed * 65536 + p), dtype=np.float64)
        total += image[..., :3] * spp
    log.info(
        "rendered %s: %d spp in %d passes (%s)", desc.name, settings.spp, len(passes), mi.variant()
    )
    out = (total / settings.spp).astype(np.float32)
    if not np.isfinite(out).all():
        raise RuntimeError(f"Mitsuba returned non-finite pixels for scene {desc.name!r}")
    return out


def render_positions(desc: SceneDescription, variant: str | None = None) -> np.ndarray:
    """World position of the first surface hit through each pixel centre, float32 (H, W, 3)
    (Mitsuba ``aov`` integrator, ``position``, one un-jittered sample per pixel)."""
    mi = select_variant(variant)
    scene = mi.load_dict(
        scene_dict(
            mi, desc, integrator={"type": "aov", "aovs": "p:position"}, sampler=_centre_sampler()
        )
    )
    return np.array(mi.render(scene, spp=1, seed=0), dtype=np.float64)[..., :3]


def camera_check(desc: SceneDescription, variant: str | None = None) -> dict:
    """How well Mitsuba's camera matches the COLMAP model, in pixels.

    Two independent checks: (1) *in the render*: every pixel's first-hit position from
    :func:`render_positions`, projected with the COLMAP model, must land on that pixel's centre
    (``camera_check_px`` = the largest distance); (2) Mitsuba's ``sensor.sample_ray`` at the
    COLMAP projection of each box top corner must pass through that corner
    (``corner_check_px``: miss distance over depth x focal length, the largest).
    """
    mi = select_variant(variant)
    model = pinhole_model(desc.camera)
    positions = render_positions(desc, variant)
    h, w = positions.shape[:2]
    uv_centre = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2)
    uv, depth = project(model, positions.reshape(-1, 3))
    ok = depth > 1e-3
    err = np.linalg.norm(uv - uv_centre, axis=1)[ok]
    corners = [c for box in desc.boxes for c in box.top_corners()]
    corner_err = []
    sensor = mi.load_dict(sensor_dict(mi, model, desc.camera.fov_x_deg, _centre_sampler()))
    for corner in corners:
        pixel, z = project(model, corner)
        if z <= 0 or not (0 <= pixel[0] <= w and 0 <= pixel[1] <= h):
            continue
        ray, _ = sensor.sample_ray(
            0.0, 0.5, mi.Point2f(float(pixel[0] / w), float(pixel[1] / h)), mi.Point2f(0.5, 0.5)
        )
        o = np.array(ray.o, dtype=float).ravel()
        d = np.array(ray.d, dtype=float).ravel()
        miss = np.linalg.norm(np.cross(corner - o, d / np.linalg.norm(d)))
        corner_err.append(miss / z * model.fx)
    return {
        "camera_check_px": float(err.max()),
        "camera_check_median_px": float(np.median(err)),
        "camera_check_pixels": int(ok.sum()),
        "corner_check_px": float(max(corner_err)) if corner_err else None,
        "corner_check_corners": len(corner_err),
    }


def direct_light_check(desc: SceneDescription, variant: str | None = None) -> dict:
    """Compare a direct-light-only Mitsuba render (``max_depth=2``, pixel centres) with
    ``L = ρ/π I(ω) cos θ / r²`` computed here (own ray caster, :class:`SpotGeometry`).

    Pixels whose 3x3 neighbourhood changes polygon or light visibility (edges, shadow
    boundaries), or where L is below 5% of its 99th percentile (the cone's rim), are left out.

    Returns
    -------
    dict: ``max_rel_err``, ``median_rel_err``, ``pixels`` compared, ``floor_max_rel_err``
    """
    mi = select_variant(variant)
    scene = mi.load_dict(
        scene_dict(mi, desc, integrator={"type": "path", "max_depth": 2}, sampler=_centre_sampler())
    )
    image = np.array(mi.render(scene, spp=1, seed=0), dtype=np.float64)[..., :3]
    model = pinhole_model(desc.camera)
    h, w = image.shape[:2]
    uv = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2)
    quads = desc.quads()
    caster = QuadCaster(quads)
    origin, d = pixel_rays(model, uv)
    t, index = caster.first_hit(origin, d)
    point = origin + t[:, None] * d
    spot = SpotGeometry.from_light(desc.light)
    to_light = spot.position - point
    t_block, _ = caster.first_hit(point, to_light, 1e-6, 1.0 - 1e-6)
    visible = ~np.isfinite(t_block)
    r2 = np.einsum("nk,nk->n", to_light, to_light)
    cos_s = np.einsum("nk,nk->n", caster.normal[index], to_light) / np.sqrt(r2)
    rho = np.array([q.rgb for q in quads])[index]
    predicted = (
        rho / np.pi * spot.intensity_rgb(-to_light) * (np.clip(cos_s, 0, None) / r2)[:, None]
    )
    predicted *= visible[:, None]
    # Leave out pixels next to a change of polygon or of light visibility
    label = (index * 2 + visible).reshape(h, w)
    pad = np.pad(label, 1, mode="edge")
    uniform = np.ones((h, w), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            uniform &= pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] == label
    predicted = predicted.reshape(h, w, 3)
    lum = predicted.sum(-1)
    keep = uniform & visible.reshape(h, w) & (lum > 0.05 * np.percentile(lum[lum > 0], 99))
    # Relative error per channel, where that channel is lit (an albedo channel may be ~0)
    lit = keep[..., None] & (predicted > 1e-3 * predicted.max())
    rel = np.abs(image - predicted) / np.where(lit, predicted, 1.0)
    floor = lit & (index.reshape(h, w) == [q.name for q in quads].index("floor"))[..., None]
    return {
        "max_rel_err": float(rel[lit].max()),
        "median_rel_err": float(np.median(rel[lit])),
        "pixels": int(keep.sum()),
        "floor_max_rel_err": float(rel[floor].max()) if floor.any() else None,
        "floor_pixels": int(floor.any(-1).sum()),
    }
