"""Stage ``reconstruct_geometry``: named planar polygons of the room from the cameras' points.

The polygon half of the front end (``reconstruct_cameras`` is the camera half). The points are
the camera model's own plus a denser triangulation of the views' feature tracks with the cameras
held fixed (:mod:`relight.capture.track_triangulation`; the only points when the bundle gives
cameras without points). :func:`relight.capture.room_polygons.reconstruct_polygons` turns them
into the room's shell (``floor``, ``ceiling``, ``wall_i``), surfaces (``surface_i``) and objects
(``object_i``, convex hulls cleaned by :mod:`relight.core.mesh_repair`);
:mod:`relight.capture.geometry_checks` says how well they explain the photos and the points.

=================  ==========================================================================
input              ``cameras`` (a COLMAP model, one image per view; ``reconstruction.json``
                   gives the up direction when the camera stage found the floor), ``hdr``,
                   ``scene.views``
output             ``geometry.source``: ``mesh.ply``, the polygons as a named polygon mesh
=================  ==========================================================================
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    from relight.capture.room_polygons import GeometryResult
    from relight.capture.track_triangulation import TriangulatedPoints
    from relight.core.cameras import ViewCamera


class ReconstructGeometryParams(StageParams):
    plane_distance_m: float = Field(0.02, gt=0, description="RANSAC plane inlier distance, metres")
    min_plane_points: int = Field(200, ge=10, description="smallest plane kept, points")
    max_planes: int = Field(12, ge=1, description="planes segmented at most")
    support_cell_m: float = Field(
        0.25,
        gt=0,
        description="grid cell of a polygon's support figure, metres; surface and object "
        "clusters link points within twice this",
    )
    max_num_features: int = Field(
        8192, ge=100, description="SIFT features per image (the denser triangulation)"
    )
    max_image_size: int = Field(
        1600, ge=200, description="feature extraction image size of the denser triangulation, px"
    )
    peak_threshold: float = Field(
        0.004,
        gt=0,
        lt=1,
        description="SIFT difference-of-Gaussian peak threshold of the denser triangulation",
    )
    dense_max_error_px: float = Field(
        2.0, gt=0, description="largest reprojection error of a densely triangulated point, px"
    )
    dense_min_angle_deg: float = Field(
        2.0, ge=0, lt=180, description="smallest triangulation angle of a dense point, degrees"
    )
    coverage_stride_px: int = Field(4, ge=1, description="pixel stride of the coverage check")
    objects: bool = Field(True, description="mesh non-planar point clusters as objects")
    object_repair: bool = Field(
        True,
        description="clean the object meshes (pymeshlab: merge duplicate vertices, drop "
        "duplicate and zero-area faces)",
    )
    object_merge_distance_m: float = Field(
        1e-6, ge=0, le=0.1, description="object mesh vertices closer than this merge, metres"
    )
    object_max_faces: int | None = Field(
        None,
        ge=4,
        description="simplify each object mesh to at most this many faces (quadric edge "
        "collapse; None keeps every face)",
    )
    seed: int = Field(0, ge=0, description="random seed (COLMAP, RANSAC)")


# --------------------------------------------------------------------------------------------
# The steps of the body


def _dense_points(
    ctx: StageContext,
    views: dict[str, Path],
    view_cams: dict[str, ViewCamera],
    p: ReconstructGeometryParams,
) -> TriangulatedPoints | None:
    """Feature tracks of the views triangulated with their cameras fixed (None for one view)."""
    from relight.capture.colmap_sfm import (
        SfmOptions,
        default_threads,
        extract_and_match,
        read_matches,
        write_feature_images,
    )
    from relight.capture.track_triangulation import triangulate_tracks

    options = SfmOptions(
        max_image_size=p.max_image_size,
        max_num_features=p.max_num_features,
        peak_threshold=p.peak_threshold,
        num_threads=default_threads(),
        seed=p.seed,
    )
    with tempfile.TemporaryDirectory(prefix="relight-geometry-") as tmp:
        files = write_feature_images(views, {}, Path(tmp) / "images")
        if len(files) < 2:
            return None
        database = Path(tmp) / "database.db"
        ctx.progress(0.1, "features and matches for the dense points")
        extract_and_match(database, Path(tmp) / "images", list(files), options, "per_image")
        keypoints, matches = read_matches(database)
    order = [f for f in files if f in keypoints]
    index = {f: i for i, f in enumerate(order)}
    return triangulate_tracks(
        [view_cams[files[f]] for f in order],
        [keypoints[f] for f in order],
        [(index[a], index[b], m) for a, b, m in matches if a in index and b in index],
        max_error_px=p.dense_max_error_px,
        min_angle_deg=p.dense_min_angle_deg,
    )


def _up_direction(model_dir: Path, view_cams: dict[str, ViewCamera]) -> np.ndarray:
    """Unit up (3,): the camera stage's (``reconstruction.json``), else minus the views' mean
    image y axis."""
    from relight.core.artifacts.json_files import read_json

    info_path = model_dir / "reconstruction.json"
    info = read_json(info_path, "cameras") if info_path.is_file() else {}
    if info.get("up_in_world") is not None:
        up = np.asarray(info["up_in_world"], float)
    else:
        up = -np.mean([c.R_cam_from_world[1] for c in view_cams.values()], axis=0)
    if np.linalg.norm(up) < 1e-6:
        raise StageFailure("cameras: no up direction (the views' image axes cancel out)")
    return up / np.linalg.norm(up)


def _polygons(
    xyz: np.ndarray, observers: np.ndarray, up: np.ndarray, p: ReconstructGeometryParams
) -> GeometryResult:
    """The named polygons of the points (GeometryError -> StageFailure)."""
    from relight.capture.planes import GeometryError
    from relight.capture.room_polygons import reconstruct_polygons
    from relight.core.mesh_repair import RepairOptions

    repair = None
    if p.object_repair:
        repair = RepairOptions(p.object_merge_distance_m, p.object_max_faces)
    try:
        return reconstruct_polygons(
            xyz,
            observers,
            up,
            distance_m=p.plane_distance_m,
            min_points=p.min_plane_points,
            rng=np.random.default_rng(p.seed),
            max_planes=p.max_planes,
            cell_m=p.support_cell_m,
            objects=p.objects,
            repair=repair,
        )
    except GeometryError as exc:
        raise StageFailure(f"reconstruct_geometry: {exc}") from None


def _figures(
    result: GeometryResult, xyz: np.ndarray, view_cams: dict[str, ViewCamera], stride_px: int
) -> dict[str, Any]:
    """The polygons' figures, the views' coverage and the points' distances to the mesh."""
    from relight.capture.geometry_checks import point_distances, view_coverage

    coverage = view_coverage(result.mesh, view_cams, stride_px)
    distances = point_distances(result.mesh, xyz)
    polygons = {}
    for poly in result.polygons:
        polygons[poly.name] = {
            "kind": poly.kind,
            "points": poly.points,
            "rms_m": round(poly.rms_m, 5),
            "support": None if poly.support is None else round(poly.support, 3),
            "area_m2": round(poly.area_m2, 4),
        }
        if poly.repair is not None:
            polygons[poly.name]["mesh_repair"] = poly.repair.as_dict()
    return {
        "polygons": polygons,
        "closed_room": result.closed,
        "notes": result.notes,
        "view_coverage": {k: round(v, 4) for k, v in coverage.items()},
        "min_view_coverage": round(min(coverage.values()), 4),
        "point_distance_median_m": distances["median_m"],
        "point_distance_p90_m": distances["p90_m"],
    }


# --------------------------------------------------------------------------------------------
# The stage


@stage(
    name="reconstruct_geometry",
    version="1",
    inputs={"cameras": "cameras", "hdr": "hdr", "views": "scene.views"},
    outputs=("geometry.source",),
    params=ReconstructGeometryParams,
    libraries=("pycolmap", "open3d", "scipy", "embreex", "pymeshlab", "OpenImageIO", "numpy"),
)
def reconstruct_geometry(ctx: StageContext) -> None:
    """Planar polygons (Open3D RANSAC) and meshes from the reconstruction, with named polygons."""
    import pycolmap

    from relight.capture.colmap_model import points_with_observers
    from relight.capture.photo_inputs import view_names, view_photos
    from relight.core.artifacts.cameras import load_camera_model
    from relight.core.mesh_io import write_polygon_ply

    p = ctx.params
    model_dir = ctx.input("cameras")
    cameras = load_camera_model(model_dir)
    names = view_names(ctx.input("views"))
    missing = [n for n in names if n not in cameras]
    if missing:
        raise StageFailure(f"cameras: the COLMAP model has no image for views {missing}")
    views = view_photos(ctx.input("hdr"), names)
    view_cams = {n: cameras[n] for n in names}

    # Points: the model's own, and a denser triangulation of the views with the cameras fixed
    ctx.progress(0.05, "points")
    xyz, observers, _ = points_with_observers(pycolmap.Reconstruction(str(model_dir)))
    dense = _dense_points(ctx, views, view_cams, p)
    if dense is not None:
        xyz = np.concatenate([xyz, dense.points])
        observers = np.concatenate([observers, dense.observers])
        ctx.figures["dense_points"] = int(len(dense.points))
    ctx.figures["points"] = int(len(xyz))
    if len(xyz) == 0:
        raise StageFailure(
            f"reconstruct_geometry: no 3D points: the COLMAP model has none and {len(names)} "
            "view(s) gave no triangulated matches (two or more overlapping views are needed)"
        )

    # Planes and polygons, then how well they explain the photos and the points
    ctx.progress(0.6, "planes and polygons")
    result = _polygons(xyz, observers, _up_direction(model_dir, view_cams), p)
    write_polygon_ply(result.mesh, ctx.output("geometry.source") / "mesh.ply")
    ctx.progress(0.9, "coverage")
    ctx.figures.update(_figures(result, xyz, view_cams, p.coverage_stride_px))
