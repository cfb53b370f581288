"""Bodies of the ``reconstruct_cameras`` and ``reconstruct_geometry`` stages (issue 6).

Kept apart from the declarations in :mod:`relight.capture.steps` so that declaring the DAG
imports no native library. Each body reads its input trees, calls the science in
:mod:`relight.capture.camera_reconstruction`, :mod:`relight.capture.markers` and
:mod:`relight.capture.room_geometry`,
writes its outputs and puts its figures (with their errors) into the report.

Parameters are read with defaults (``getattr``) so that these bodies run with the parameter
classes as they are declared now and with the extra fields they can take (see each body).
"""

from __future__ import annotations

import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from relight.pipeline.stage import StageContext, StageFailure

log = logging.getLogger(__name__)

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".hdr")
EXTRA_PREFIX = "extra/"
"""Image names of ``photos_for_reconstruction`` in the COLMAP model: ``extra/<path in folder>``
(view names cannot contain ``/``, so the two never collide)."""


def view_names(views_tree: Path) -> list[str]:
    """View names in manifest order, from the ``scene.views`` artifact."""
    data = json.loads((views_tree / "views.json").read_text())
    return [v["name"] for v in data["views"]]


def view_files(hdr_tree: Path, names: list[str]) -> dict[str, Path]:
    """``<view><ext>`` of every view in the ``hdr`` tree."""
    by_stem = {p.stem: p for p in hdr_tree.iterdir() if p.is_file() and not p.name.startswith(".")}
    missing = [n for n in names if n not in by_stem]
    if missing:
        raise StageFailure(f"hdr: no HDR photograph for views {missing}")
    return {n: by_stem[n] for n in names}


def extra_photos(tree: Path) -> dict[str, Path]:
    """Image name -> file of every photo under ``photos_for_reconstruction``."""
    photos = {}
    for path in sorted(tree.rglob("*")):
        rel = path.relative_to(tree).as_posix()
        if path.is_file() and path.suffix.lower() in PHOTO_SUFFIXES and not rel.startswith("."):
            photos[EXTRA_PREFIX + rel] = path
    return photos


def _pixel_point(point, where: str, names: list[str]) -> tuple[str, np.ndarray]:
    if not isinstance(point, dict):
        raise StageFailure(
            f"{where}: world coordinates {point} mean nothing before the cameras are "
            'reconstructed; give the point as {"view": NAME, "pixel": [u, v]}'
        )
    if point.get("view") not in names:
        raise StageFailure(f"{where}: unknown view {point.get('view')!r} (views: {names})")
    return point["view"], np.asarray(point["pixel"], float)


def require_registered(names: list[str], result) -> None:
    """StageFailure naming every view (not extra photo) of ``names`` that did not register,
    with the likely reason (``result`` is a
    :class:`relight.capture.camera_reconstruction.SfmResult`)."""
    missing = [n for n in names if n not in result.registered]
    if missing:
        reasons = "; ".join(f"{n}: {result.unregistered.get(n, 'not registered')}" for n in missing)
        raise StageFailure(f"views not registered by COLMAP: {', '.join(missing)} ({reasons})")


def run_reconstruct_cameras(ctx: StageContext) -> None:
    """COLMAP cameras of the views (and extra photos), scaled to metres, floor at z = 0.

    Parameters used (``ReconstructCamerasParams``; defaults when a field is not declared):
    ``max_image_size``, ``matcher``, ``max_num_features`` (4096), ``camera_model``
    (``SIMPLE_RADIAL``), ``shared_intrinsics`` (True), ``up`` (``floor`` or ``none``; floor),
    ``plane_distance_m`` (0.02, floor inlier distance), ``seed`` (0).
    """
    from relight.capture.camera_reconstruction import (
        FLOAT_TYPES,
        ReconstructionError,
        SfmOptions,
        Similarity,
        apply_similarity,
        default_threads,
        floor_frame,
        points_with_observers,
        run_sfm,
        view_cameras,
        view_observations,
        write_feature_images,
        write_model,
    )
    from relight.capture.markers import (
        ScaleError,
        aruco_dictionary,
        find_markers,
        scale_from_distance,
        scale_from_markers,
        surface_point_from_pixel,
    )
    from relight.core.imageio import image_size, read_image

    p = ctx.params
    seed = int(getattr(p, "seed", 0))
    options = SfmOptions(
        max_image_size=p.max_image_size,
        max_num_features=int(getattr(p, "max_num_features", 4096)),
        matcher=p.matcher,
        camera_model=str(getattr(p, "camera_model", "SIMPLE_RADIAL")),
        shared_intrinsics=bool(getattr(p, "shared_intrinsics", True)),
        num_threads=default_threads(),
        seed=seed,
    )
    names = view_names(ctx.input("views"))
    views = view_files(ctx.input("hdr"), names)
    extras = extra_photos(ctx.input("extra_photos")) if ctx.has_input("extra_photos") else {}
    photos = {**views, **extras}
    scale = json.loads((ctx.input("scale") / "scale.json").read_text())
    if not scale:
        raise StageFailure("scale: required to reconstruct cameras (a distance or ArUco markers)")
    # Check the cheap things first: the scale's points and dictionary
    if "aruco" in scale:
        try:
            dictionary = aruco_dictionary(scale["aruco"]["dictionary"])
        except ScaleError as exc:
            raise StageFailure(str(exc)) from None
    else:
        ends = [
            _pixel_point(pt, f"scale.between[{i}]", names) for i, pt in enumerate(scale["between"])
        ]

    # Structure from motion
    ctx.progress(0.05, "feature images")
    with tempfile.TemporaryDirectory(prefix="relight-sfm-") as tmp:
        files = write_feature_images(views, extras, Path(tmp) / "images")
        ctx.progress(0.15, "COLMAP: features, matches, mapping")
        try:
            result = run_sfm(Path(tmp) / "images", files, Path(tmp) / "colmap", options)
        except ReconstructionError as exc:
            raise StageFailure(f"reconstruct_cameras: {exc}") from None
    require_registered(names, result)
    rec = result.reconstruction
    cams = view_cameras(rec)

    # Metric scale
    ctx.progress(0.8, "metric scale")
    rng = np.random.default_rng(seed)
    try:
        if "aruco" in scale:
            detections = {}
            for name in result.registered:
                linear = image_size(photos[name]).dtype in FLOAT_TYPES
                rgb = read_image(photos[name], rgb=True)
                detections[name] = find_markers(rgb, dictionary, linear=linear)
            fit = scale_from_markers(cams, detections, float(scale["aruco"]["marker_size_m"]))
        else:
            surface = []
            for view, pixel in ends:
                obs_pixels, obs_points = view_observations(rec, view)
                surface.append(
                    surface_point_from_pixel(cams[view], pixel, obs_pixels, obs_points, rng)
                )
            fit = scale_from_distance(float(scale["distance_m"]), surface[0], surface[1])
    except ScaleError as exc:
        raise StageFailure(str(exc)) from None
    apply_similarity(rec, Similarity(fit.scale, np.eye(3), np.zeros(3)))

    # Up: the floor at z = 0
    frame = None
    if getattr(p, "up", "floor") == "floor":
        cams = view_cameras(rec)
        xyz, _, _ = points_with_observers(rec)
        frame = floor_frame(
            xyz,
            np.array([c.center_in_world for c in cams.values()]),
            np.array([c.R_cam_from_world for c in cams.values()]),
            float(getattr(p, "plane_distance_m", 0.02)),
            max(20, len(xyz) // 50),
            rng,
        )
        if frame is not None:
            apply_similarity(rec, frame.sim)

    out = ctx.output("cameras")
    write_model(rec, out)
    unregistered_extra = {n: why for n, why in result.unregistered.items() if n not in names}
    info = {
        "registered": list(result.registered),
        "unregistered_photos": unregistered_extra,
        "models": result.models,
        "points": int(rec.num_points3D()),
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
    (out / "reconstruction.json").write_text(json.dumps(info, indent=1, default=float))
    ctx.figures.update(
        registered_views=len(names),
        registered_photos=len(result.registered) - len(names),
        unregistered_photos=unregistered_extra,
        points=info["points"],
        mean_reprojection_error_px=round(result.mean_reprojection_error_px, 4),
        scale_method=fit.method,
        scale_rel_std=fit.rel_std,
        up="floor" if frame is not None else "unknown",
    )
    if frame is None and getattr(p, "up", "floor") == "floor":
        ctx.figures["note"] = "no floor plane below the cameras: the frame's up is unknown"


def run_reconstruct_geometry(ctx: StageContext) -> None:
    """Named polygons from the cameras' points plus a denser triangulation of the views.

    Parameters used (``ReconstructGeometryParams``; defaults when a field is not declared):
    ``plane_distance_m``, ``min_plane_points``, ``max_planes`` (12), ``max_num_features``
    (8192, for the denser triangulation), ``coverage_stride_px`` (4), ``objects`` (True),
    ``seed`` (0).
    """
    import pycolmap

    from relight.capture.camera_reconstruction import (
        SfmOptions,
        default_threads,
        extract_and_match,
        points_with_observers,
        read_matches,
        triangulate_tracks,
        write_feature_images,
    )
    from relight.capture.room_geometry import (
        GeometryError,
        point_distances,
        reconstruct_polygons,
        view_coverage,
    )
    from relight.core.cameras import CameraModelError, load_cameras
    from relight.core.mesh_io import write_polygon_ply

    p = ctx.params
    model_dir = ctx.input("cameras")
    try:
        cameras = load_cameras(model_dir)
    except CameraModelError as exc:
        raise StageFailure(f"cameras: {exc}") from None
    names = view_names(ctx.input("views"))
    missing = [n for n in names if n not in cameras]
    if missing:
        raise StageFailure(f"cameras: the COLMAP model has no image for views {missing}")
    views = view_files(ctx.input("hdr"), names)
    view_cams = {n: cameras[n] for n in names}

    # Points: the model's own, and a denser triangulation of the views with the cameras fixed
    ctx.progress(0.05, "points")
    xyz, observers, _ = points_with_observers(pycolmap.Reconstruction(str(model_dir)))
    options = SfmOptions(
        max_num_features=int(getattr(p, "max_num_features", 8192)),
        num_threads=default_threads(),
        seed=int(getattr(p, "seed", 0)),
    )
    with tempfile.TemporaryDirectory(prefix="relight-geometry-") as tmp:
        files = write_feature_images(views, {}, Path(tmp) / "images")
        if len(files) >= 2:
            database = Path(tmp) / "database.db"
            ctx.progress(0.1, "features and matches for the dense points")
            extract_and_match(database, Path(tmp) / "images", list(files), options, "per_image")
            keypoints, matches = read_matches(database)
            order = [f for f in files if f in keypoints]
            index = {f: i for i, f in enumerate(order)}
            dense = triangulate_tracks(
                [view_cams[files[f]] for f in order],
                [keypoints[f] for f in order],
                [(index[a], index[b], m) for a, b, m in matches if a in index and b in index],
            )
            xyz = np.concatenate([xyz, dense.points])
            observers = np.concatenate([observers, dense.observers])
            ctx.figures["dense_points"] = int(len(dense.points))
    ctx.figures["points"] = int(len(xyz))
    if len(xyz) == 0:
        raise StageFailure(
            f"reconstruct_geometry: no 3D points: the COLMAP model has none and {len(names)} "
            "view(s) gave no triangulated matches (two or more overlapping views are needed)"
        )

    # Up: from the camera stage's frame, else the cameras' mean image-up direction
    info_path = model_dir / "reconstruction.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    if info.get("up_in_world") is not None:
        up = np.asarray(info["up_in_world"], float)
    else:
        up = -np.mean([c.R_cam_from_world[1] for c in view_cams.values()], axis=0)
    if np.linalg.norm(up) < 1e-6:
        raise StageFailure("cameras: no up direction (the views' image axes cancel out)")

    ctx.progress(0.6, "planes and polygons")
    try:
        result = reconstruct_polygons(
            xyz,
            observers,
            up / np.linalg.norm(up),
            distance_m=float(p.plane_distance_m),
            min_points=int(p.min_plane_points),
            rng=np.random.default_rng(int(getattr(p, "seed", 0))),
            max_planes=int(getattr(p, "max_planes", 12)),
            objects=bool(getattr(p, "objects", True)),
        )
    except GeometryError as exc:
        raise StageFailure(f"reconstruct_geometry: {exc}") from None
    write_polygon_ply(result.mesh, ctx.output("geometry.source") / "mesh.ply")

    ctx.progress(0.9, "coverage")
    coverage = view_coverage(result.mesh, view_cams, int(getattr(p, "coverage_stride_px", 4)))
    distances = point_distances(result.mesh, xyz)
    ctx.figures.update(
        polygons={
            poly.name: {
                "kind": poly.kind,
                "points": poly.points,
                "rms_m": round(poly.rms_m, 5),
                "support": None if poly.support is None else round(poly.support, 3),
                "area_m2": round(poly.area_m2, 4),
            }
            for poly in result.polygons
        },
        closed_room=result.closed,
        notes=result.notes,
        view_coverage={k: round(v, 4) for k, v in coverage.items()},
        min_view_coverage=round(min(coverage.values()), 4),
        point_distance_median_m=distances["median_m"],
        point_distance_p90_m=distances["p90_m"],
    )
