"""Bodies of the ``patch_radiosity`` and ``inverse_radiosity`` stages (sections 2.2-2.3).

``patch_radiosity/`` is :func:`relight.inverse.patch_measurement.save_patch_radiosity`; the
``light`` and ``materials`` artifacts are written by :mod:`relight.core.artifacts.light`.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from relight.core.artifacts.form_factors import load_form_factors
from relight.core.artifacts.json_files import read_json
from relight.core.artifacts.light import position_uncertainty, write_light, write_materials
from relight.pipeline.stage import StageContext, StageFailure

logger = logging.getLogger(__name__)

HDR_SUFFIXES = (".exr", ".hdr", ".tif", ".tiff", ".pfm")


def _hdr_file(tree: Path, view: str) -> Path:
    for suffix in HDR_SUFFIXES:
        path = tree / f"{view}{suffix}"
        if path.is_file():
            return path
    names = sorted(p.name for p in tree.iterdir())
    raise StageFailure(f"hdr: no HDR photograph of view {view!r} (the artifact holds {names})")


def run_patch_radiosity(ctx: StageContext) -> None:
    """Mean HDR radiance of every patch over every view that sees it (primary rays)."""
    from relight.core.cameras import CameraModelError, load_cameras
    from relight.core.imageio import ImageReadError, read_image
    from relight.inverse.patch_measurement import (
        PatchRadiosityError,
        ViewImage,
        measure_patch_radiosity,
        save_patch_radiosity,
    )
    from relight.transport.patch_split import load_patches

    prm = ctx.params
    patches = load_patches(ctx.input("patches"))
    try:
        cameras = load_cameras(ctx.input("cameras"))
    except CameraModelError as exc:
        raise StageFailure(f"cameras: {exc}") from None
    view_names = [
        v["name"] for v in read_json(ctx.input("views") / "views.json", "scene.views")["views"]
    ]
    views = []
    for i, name in enumerate(view_names):
        if name not in cameras:
            raise StageFailure(f"views[{i}]: view {name!r} is not in the camera model")
        try:
            radiance = read_image(_hdr_file(ctx.input("hdr"), name), rgb=True)
        except ImageReadError as exc:
            raise StageFailure(f"hdr: {exc}") from None
        views.append(ViewImage(name, cameras[name], radiance))
        ctx.progress((i + 0.5) / (len(view_names) + 1), f"read {name}")
    try:
        result = measure_patch_radiosity(
            patches,
            views,
            min_pixels=prm.min_pixels,
            edge_margin_px=prm.edge_margin_px,
            min_view_cos=prm.min_view_cos,
            max_points=prm.max_points,
        )
    except PatchRadiosityError as exc:
        raise StageFailure(f"patch_radiosity: {exc}") from None
    save_patch_radiosity(result, ctx.output("patch_radiosity"))
    fig = dict(result.figures)
    for key in ("seen_polygons", "unseen_polygons"):
        fig[key] = list(fig[key])
    ctx.figures.update(fig)


# --- inverse radiosity -----------------------------------------------------------------------


def _known_polygon(known: dict, mesh, cameras_tree: Path | None) -> int:
    """Index of the polygon of known reflectance: named, or the one most pixels inside the
    given image polygon see."""
    if known.get("polygon") is not None:
        try:
            return mesh.polygon_index(known["polygon"])
        except KeyError as exc:
            raise StageFailure(f"known_reflectance.polygon: {exc.args[0]}") from None
    from relight.core.cameras import load_cameras
    from relight.transport.raycast import RayCaster

    if cameras_tree is None:
        raise StageFailure("known_reflectance.pixels needs the cameras artifact")
    cam = load_cameras(cameras_tree).get(known["view"])
    if cam is None:
        raise StageFailure(f"known_reflectance.view: no view {known['view']!r} in the cameras")
    poly = np.asarray(known["pixels"], dtype=np.float64)
    centers = cam.pixel_centers()
    # Even-odd test of every pixel centre against the image polygon
    inside = np.zeros(len(centers), bool)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        crosses = (a[1] > centers[:, 1]) != (b[1] > centers[:, 1])
        t = (centers[:, 1] - a[1]) / np.where(b[1] != a[1], b[1] - a[1], 1.0)
        inside ^= crosses & (centers[:, 0] < a[0] + t * (b[0] - a[0]))
    if not inside.any():
        raise StageFailure("known_reflectance.pixels: the image polygon contains no pixel centre")
    hits = RayCaster(mesh.vertices, mesh.faces).intersect(*cam.pixel_rays(centers[inside]))
    faces = hits.prim_id[hits.hit]
    if faces.size == 0:
        raise StageFailure("known_reflectance.pixels: no pixel inside sees the geometry")
    votes = np.bincount(mesh.face_polygon[faces], minlength=len(mesh.polygon_names))
    k = int(np.argmax(votes))
    if votes[k] < 0.8 * faces.size:
        logger.warning(
            "known_reflectance.pixels: only %.0f%% of the pixels see polygon %r",
            100 * votes[k] / faces.size,
            mesh.polygon_names[k],
        )
    return k


def run_inverse_radiosity(ctx: StageContext) -> None:
    """The goniometric and every polygon's reflectance from one known reflectance."""
    from relight.inverse.inversion import (
        InverseOptions,
        InverseRadiosityError,
        light_geometry,
        reconstruct,
    )
    from relight.inverse.patch_measurement import load_patch_radiosity
    from relight.transport.patch_split import load_patches
    from relight.transport.raycast import RayCaster
    from relight.transport.steps_scene_impl import load_geometry

    prm = ctx.params
    t0 = time.perf_counter()
    patches = load_patches(ctx.input("patches"))
    measured = load_patch_radiosity(ctx.input("patch_radiosity"))
    F, row_err = load_form_factors(ctx.input("form_factors"))
    if measured.B.shape[0] != len(patches) or F.shape != (len(patches), len(patches)):
        raise StageFailure(
            f"patches ({len(patches)}), patch_radiosity ({measured.B.shape[0]}) and "
            f"form_factors {F.shape} disagree: were they made from the same patches?"
        )
    light_pos = read_json(ctx.input("light_position") / "light_position.json", "light.position")
    known = read_json(ctx.input("known") / "known_reflectance.json", "known_reflectance")
    mesh = load_geometry(ctx.input("geometry"))
    cameras = ctx.input("cameras") if ctx.has_input("cameras") else None
    k_known = _known_polygon(known, mesh, cameras)
    position = np.asarray(light_pos["position"], dtype=np.float64)
    extent = None if light_pos.get("extent") is None else np.asarray(light_pos["extent"], float)

    # Trace the light's geometric term over every patch's pixel footprints
    rng = np.random.default_rng(prm.seed)
    caster = RayCaster(patches.vertices, patches.triangles)
    geo = light_geometry(
        patches, caster, position, measured.point_offsets, measured.points, rng=rng, extent=extent
    )
    ctx.progress(0.3, "light geometry")
    options = InverseOptions(
        min_lit_fraction=prm.min_lit_fraction,
        max_reflectance=prm.max_reflectance,
        joint=prm.joint_refinement,
        outer_iterations=prm.outer_iterations,
        unseen_reflectance=prm.unseen_reflectance,
    )
    try:
        rec = reconstruct(
            patches,
            measured.B,
            math.pi * measured.L_stderr,
            measured.seen,
            np.asarray(F),
            geo,
            k_known,
            np.asarray(known["rgb"], dtype=np.float64),
            options,
            F_row_stderr=row_err,
        )
    except InverseRadiosityError as exc:
        raise StageFailure(f"inverse_radiosity: {exc}") from None
    ctx.progress(0.9, "write light and materials")
    write_light(
        ctx.output("light"),
        rec,
        patches,
        position,
        extent,
        light_pos.get("fit"),
        position_uncertainty(light_pos),
    )
    write_materials(ctx.output("materials"), rec, patches.polygon_names)
    names = patches.polygon_names
    ctx.figures.update(
        samples=int(len(rec.sample_patch)),
        polygons_direct=[names[k] for k, s in enumerate(rec.status) if s in ("known", "direct")],
        polygons_indirect=[names[k] for k, s in enumerate(rec.status) if s == "indirect"],
        polygons_unseen=[names[k] for k, s in enumerate(rec.status) if s == "unseen"],
        propagation_order=list(rec.order),
        clamped=rec.clamped,
        joint_roughness=rec.roughness,
        outer_iterations=rec.iterations,
        last_reflectance_change=rec.rho_change,
        goniometric_fit_rms_relative=float(rec.goniometric.fit.rms_relative),
        covered_solid_angle_sr=float(rec.goniometric.fit.covered_solid_angle_sr),
        median_sample_relative_stderr=float(
            np.median(rec.sample_stderr / np.maximum(rec.sample_intensity, 1e-30))
        ),
        seconds_inverse=time.perf_counter() - t0,
    )
