"""Stage ``reconstruct_cameras``: cameras from photographs by COLMAP, in metres, floor at z = 0.

The relighting method of Grosch, Mueller, Kresse 2003 starts from calibrated HDR photographs and
a polygon model of the room (their 3D model came from computer vision, "[Gu00]"). This stage
is the camera half of that front end; ``reconstruct_geometry`` is the polygon half.

1. **Feature images** (:mod:`relight.capture.colmap_sfm`). Each linear HDR view is tone-mapped,
   reduced to luminance and stretched between its 1st and 99th percentiles to 8 bits (SIFT's
   peak threshold is absolute, so low-contrast tone maps lose features). Extra LDR photos are
   used as their code values.
2. **Structure from motion** (:mod:`relight.capture.colmap_sfm`). SIFT features, exhaustive (or
   sequential) matching with geometric verification and incremental mapping, all by pycolmap on
   the CPU; the model with the most registered images wins. Images that did not register are
   listed with the likely reason (features found, verified image pairs).
3. **Metric scale** (:mod:`relight.capture.markers`): from ArUco markers of known size, or from a
   tape-measured distance between two surface points given as pixels of views; the model is
   scaled by a similarity (:func:`relight.capture.colmap_model.apply_similarity`).
4. **Up** (:mod:`relight.capture.floor_frame`): among the RANSAC planes of the points whose
   normals lie within 35 degrees of the cameras' mean "up" (minus their image y axes) and that
   have the cameras above them, the lowest large one is the floor; the world frame is turned so
   that the floor is z = 0 with +z up into the room and x along the largest wall's normal.

Names: ``R_cam_from_world`` maps world to camera (COLMAP's ``cam_from_world``), pixels have the
upper-left pixel centre at (0.5, 0.5) (COLMAP's convention and the bundle's), lengths in model
units until the scale is applied, metres after.

=================  ==========================================================================
input              ``hdr`` (the views' photographs), ``scene.views``, ``scale`` (the
                   bundle's ``scale``), optionally ``photos.reconstruction`` (extra photos)
output             ``cameras``: a COLMAP text model of the views (and the extra photos that
                   registered) and ``reconstruction.json`` (registration, scale, floor)
=================  ==========================================================================
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    from relight.capture.colmap_sfm import SfmOptions, SfmResult
    from relight.capture.floor_frame import FloorFrame
    from relight.capture.markers import ScaleFit

CameraModel = Literal["SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE", "RADIAL", "OPENCV"]
"""COLMAP camera models the pipeline reads (:data:`relight.core.cameras.SUPPORTED_MODELS`)."""


class ReconstructCamerasParams(StageParams):
    max_image_size: int = Field(
        1600, ge=200, description="COLMAP feature extraction image size, px"
    )
    max_num_features: int = Field(4096, ge=100, description="SIFT features kept per image")
    peak_threshold: float = Field(
        0.004,
        gt=0,
        lt=1,
        description="SIFT difference-of-Gaussian peak threshold (lower finds more features on "
        "low-contrast photos; COLMAP's default is 0.0067)",
    )
    matcher: Literal["exhaustive", "sequential"] = Field(
        "exhaustive", description="feature matching"
    )
    camera_model: CameraModel = Field(
        "SIMPLE_RADIAL", description="COLMAP camera model of the estimated intrinsics"
    )
    shared_intrinsics: bool = Field(
        True,
        description="one camera per folder (the views; each folder of extra photos) instead "
        "of one per image",
    )
    up: Literal["floor", "none"] = Field(
        "floor",
        description="floor: put the floor plane at z = 0 with +z up; none: keep COLMAP's frame",
    )
    plane_distance_m: float = Field(
        0.02, gt=0, le=1.0, description="RANSAC inlier distance of the floor plane, metres"
    )
    seed: int = Field(0, ge=0, description="random seed (COLMAP, surface points, floor RANSAC)")


# --------------------------------------------------------------------------------------------
# The steps of the body


@dataclass(frozen=True)
class ScaleRequest:
    """The bundle's ``scale``, checked before COLMAP runs.

    Attributes
    ----------
    dictionary : the OpenCV ArUco dictionary of the markers (None for a distance)
    marker_size_m : side of a marker's black square, metres (markers)
    distance_m : measured distance between the two points, metres (a distance)
    ends : the two points as (view name, (2,) pixel) (a distance)
    """

    dictionary: Any = None
    marker_size_m: float = 0.0
    distance_m: float = 0.0
    ends: tuple[tuple[str, np.ndarray], ...] = ()


def _pixel_point(point: Any, where: str, names: list[str]) -> tuple[str, np.ndarray]:
    if not isinstance(point, dict):
        raise StageFailure(
            f"{where}: world coordinates {point} mean nothing before the cameras are "
            'reconstructed; give the point as {"view": NAME, "pixel": [u, v]}'
        )
    if point.get("view") not in names:
        raise StageFailure(f"{where}: unknown view {point.get('view')!r} (views: {names})")
    return point["view"], np.asarray(point["pixel"], float)


def _scale_request(scale: dict, names: list[str]) -> ScaleRequest:
    """Check the cheap things first: the scale's points and marker dictionary."""
    from relight.capture.markers import ScaleError, aruco_dictionary

    if not scale:
        raise StageFailure("scale: required to reconstruct cameras (a distance or ArUco markers)")
    if "aruco" in scale:
        try:
            dictionary = aruco_dictionary(scale["aruco"]["dictionary"])
        except ScaleError as exc:
            raise StageFailure(str(exc)) from None
        return ScaleRequest(dictionary, marker_size_m=float(scale["aruco"]["marker_size_m"]))
    ends = [_pixel_point(pt, f"scale.between[{i}]", names) for i, pt in enumerate(scale["between"])]
    return ScaleRequest(distance_m=float(scale["distance_m"]), ends=tuple(ends))


def _sfm_options(p: ReconstructCamerasParams) -> SfmOptions:
    """How COLMAP is run, from the stage's parameters."""
    from relight.capture.colmap_sfm import SfmOptions, default_threads

    return SfmOptions(
        max_image_size=p.max_image_size,
        max_num_features=p.max_num_features,
        peak_threshold=p.peak_threshold,
        matcher=p.matcher,
        camera_model=p.camera_model,
        shared_intrinsics=p.shared_intrinsics,
        num_threads=default_threads(),
        seed=p.seed,
    )


def require_registered(names: list[str], result: SfmResult) -> None:
    """StageFailure naming every view (not extra photo) of ``names`` that did not register,
    with the likely reason."""
    missing = [n for n in names if n not in result.registered]
    if missing:
        reasons = "; ".join(f"{n}: {result.unregistered.get(n, 'not registered')}" for n in missing)
        raise StageFailure(f"views not registered by COLMAP: {', '.join(missing)} ({reasons})")


def _structure_from_motion(
    ctx: StageContext, views: dict[str, Path], extras: dict[str, Path], options: SfmOptions
) -> SfmResult:
    """COLMAP on the feature images of the views and extra photos, in a scratch folder."""
    from relight.capture.colmap_sfm import ReconstructionError, run_sfm, write_feature_images

    ctx.progress(0.05, "feature images")
    with tempfile.TemporaryDirectory(prefix="relight-sfm-") as tmp:
        files = write_feature_images(views, extras, Path(tmp) / "images")
        ctx.progress(0.15, "COLMAP: features, matches, mapping")
        try:
            return run_sfm(Path(tmp) / "images", files, Path(tmp) / "colmap", options)
        except ReconstructionError as exc:
            raise StageFailure(f"reconstruct_cameras: {exc}") from None


def _metric_scale(
    result: SfmResult, photos: dict[str, Path], request: ScaleRequest, rng: np.random.Generator
) -> ScaleFit:
    """Metres per model unit: from the markers in every registered photo, or from the
    measured distance between the surface points under the two pixels."""
    from relight.capture.colmap_model import view_cameras, view_observations
    from relight.capture.colmap_sfm import FLOAT_TYPES
    from relight.capture.markers import (
        ScaleError,
        find_markers,
        scale_from_distance,
        scale_from_markers,
        surface_point_from_pixel,
    )
    from relight.core.imageio import image_size, read_image

    rec = result.reconstruction
    cams = view_cameras(rec)
    try:
        if request.dictionary is not None:
            detections = {}
            for name in result.registered:
                linear = image_size(photos[name]).dtype in FLOAT_TYPES
                rgb = read_image(photos[name], rgb=True)
                detections[name] = find_markers(rgb, request.dictionary, linear=linear)
            return scale_from_markers(cams, detections, request.marker_size_m)
        surface = []
        for view, pixel in request.ends:
            obs_pixels, obs_points = view_observations(rec, view)
            surface.append(surface_point_from_pixel(cams[view], pixel, obs_pixels, obs_points, rng))
        return scale_from_distance(request.distance_m, surface[0], surface[1])
    except ScaleError as exc:
        raise StageFailure(str(exc)) from None


def _floor_at_zero(
    reconstruction: Any, plane_distance_m: float, rng: np.random.Generator
) -> FloorFrame | None:
    """Turn the (metric) reconstruction in place so that its floor is z = 0 with +z up; the
    frame used, or None when no floor plane lies below the cameras."""
    from relight.capture.colmap_model import apply_similarity, points_with_observers, view_cameras
    from relight.capture.floor_frame import floor_frame

    cams = view_cameras(reconstruction)
    xyz, _, _ = points_with_observers(reconstruction)
    frame = floor_frame(
        xyz,
        np.array([c.center_in_world for c in cams.values()]),
        np.array([c.R_cam_from_world for c in cams.values()]),
        plane_distance_m,
        max(20, len(xyz) // 50),
        rng,
    )
    if frame is not None:
        apply_similarity(reconstruction, frame.sim)
    return frame


def _reconstruction_info(
    result: SfmResult, names: list[str], fit: ScaleFit, frame: FloorFrame | None
) -> dict[str, Any]:
    """``reconstruction.json``: what registered, the scale and the floor."""
    return {
        "registered": list(result.registered),
        "unregistered_photos": {n: why for n, why in result.unregistered.items() if n not in names},
        "models": result.models,
        "points": int(result.reconstruction.num_points3D()),
        "mean_reprojection_error_px": result.mean_reprojection_error_px,
        "scale": {
            "method": fit.method,
            "metres_per_model_unit": fit.scale,
            "rel_std": fit.rel_std,
            **fit.details,
        },
        "up_in_world": [0.0, 0.0, 1.0] if frame is not None else None,
        "floor": None
        if frame is None
        else {
            "points": frame.inliers,
            "rms_m": frame.rms_m,
            "tilt_deg": frame.tilt_deg,
            "x_from": frame.x_from,
        },
    }


# --------------------------------------------------------------------------------------------
# The stage


@stage(
    name="reconstruct_cameras",
    version="1",
    inputs={"hdr": "hdr", "views": "scene.views", "scale": "scale"},
    optional_inputs={"extra_photos": "photos.reconstruction"},
    outputs=("cameras",),
    params=ReconstructCamerasParams,
    libraries=("pycolmap", "opencv-contrib-python-headless", "open3d", "OpenImageIO", "numpy"),
    exports={"cameras/": "cameras/"},
)
def reconstruct_cameras(ctx: StageContext) -> None:
    """Cameras by COLMAP (pycolmap) from the photos; metric scale from markers or a distance."""
    from relight.capture.colmap_model import Similarity, apply_similarity, write_model
    from relight.capture.photo_inputs import extra_photos, view_names, view_photos
    from relight.core.artifacts.json_files import read_json

    p = ctx.params
    names = view_names(ctx.input("views"))
    views = view_photos(ctx.input("hdr"), names)
    extras = extra_photos(ctx.input("extra_photos")) if ctx.has_input("extra_photos") else {}
    request = _scale_request(read_json(ctx.input("scale") / "scale.json", "scale"), names)

    # Structure from motion, then metric scale and the floor at z = 0
    result = _structure_from_motion(ctx, views, extras, _sfm_options(p))
    require_registered(names, result)
    rec = result.reconstruction
    ctx.progress(0.8, "metric scale")
    rng = np.random.default_rng(p.seed)
    fit = _metric_scale(result, {**views, **extras}, request, rng)
    apply_similarity(rec, Similarity(fit.scale, np.eye(3), np.zeros(3)))
    frame = _floor_at_zero(rec, p.plane_distance_m, rng) if p.up == "floor" else None

    out = ctx.output("cameras")
    write_model(rec, out)
    info = _reconstruction_info(result, names, fit, frame)
    (out / "reconstruction.json").write_text(json.dumps(info, indent=1, default=float))
    ctx.figures.update(
        registered_views=len(names),
        registered_photos=len(result.registered) - len(names),
        unregistered_photos=info["unregistered_photos"],
        points=info["points"],
        mean_reprojection_error_px=round(result.mean_reprojection_error_px, 4),
        scale_method=fit.method,
        scale_rel_std=fit.rel_std,
        up="floor" if frame is not None else "unknown",
    )
    if frame is None and p.up == "floor":
        ctx.figures["note"] = "no floor plane below the cameras: the frame's up is unknown"
