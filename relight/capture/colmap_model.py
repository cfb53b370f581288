"""A pycolmap reconstruction as arrays, moved by a similarity and written as text.

:func:`view_cameras` (every registered image's pose and intrinsics as a
:class:`relight.core.cameras.ViewCamera`), :func:`project_points` (with lens distortion, where
pycolmap 4.2's own projection fails), :func:`view_observations` (the points one view sees) and
:func:`points_with_observers` (every point with the mean centre of the cameras seeing it);
:class:`Similarity` and :func:`apply_similarity` move the model into metres and onto the floor
(:mod:`relight.capture.markers`, :mod:`relight.capture.floor_frame`); :func:`write_model` writes
it as a COLMAP text model. Making the model is :mod:`relight.capture.colmap_sfm`'s job.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from relight.capture.colmap_sfm import ReconstructionError
from relight.core.cameras import ViewCamera

if TYPE_CHECKING:
    import pycolmap


def view_cameras(reconstruction: pycolmap.Reconstruction) -> dict[str, ViewCamera]:
    """Every registered image of a pycolmap reconstruction as a :class:`ViewCamera`."""
    cams = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        camera = reconstruction.cameras[image.camera_id]
        pose = image.cam_from_world()
        cams[image.name] = ViewCamera(
            name=image.name,
            model=camera.model.name,
            width=int(camera.width),
            height=int(camera.height),
            params=np.asarray(camera.params, dtype=np.float64),
            R_cam_from_world=np.asarray(pose.rotation.matrix(), dtype=np.float64),
            t_cam_from_world=np.asarray(pose.translation, dtype=np.float64),
        )
    return cams


def project_points(
    camera: ViewCamera, points_in_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixels (N, 2) and depths (N,) along the optical axis.

    The same as :meth:`ViewCamera.project`, which in pycolmap 4.2 fails for models with
    distortion (its ``img_from_cam`` takes (N, 3) camera points there, not (N, 2)).
    """
    import pycolmap

    if camera.model in ("PINHOLE", "SIMPLE_PINHOLE"):
        return camera.project(points_in_world)
    p_cam = np.asarray(points_in_world, np.float64).reshape(-1, 3) @ camera.R_cam_from_world.T
    p_cam = p_cam + camera.t_cam_from_world
    depth = p_cam[:, 2]
    model = pycolmap.Camera.create_from_model_name(
        1, camera.model, 1.0, camera.width, camera.height
    )
    model.params = np.asarray(camera.params, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy1 = np.column_stack([p_cam[:, :2] / depth[:, None], np.ones(len(depth))])
    pixels = np.full((len(depth), 2), np.nan)
    ok = np.isfinite(xy1).all(axis=1)
    if ok.any():
        pixels[ok] = np.asarray(model.img_from_cam(xy1[ok], check_cheirality=False), np.float64)
    return pixels, depth


def view_observations(
    reconstruction: pycolmap.Reconstruction, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """The reconstructed points seen in image ``name``: pixels (M, 2) and points (M, 3)."""
    image = reconstruction.find_image_with_name(name)
    if image is None:
        raise ReconstructionError(f"no image {name!r} in the reconstruction")
    pixels, points = [], []
    for point2d in image.points2D:
        if point2d.has_point3D():
            pixels.append(point2d.xy)
            points.append(reconstruction.point3D(point2d.point3D_id).xyz)
    return np.asarray(pixels, float).reshape(-1, 2), np.asarray(points, float).reshape(-1, 3)


def points_with_observers(
    reconstruction: pycolmap.Reconstruction,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All 3D points: positions (N, 3), mean centre of the cameras seeing each (N, 3), and
    reprojection errors (N,) pixels."""
    centers = {
        i: reconstruction.image(i).projection_center() for i in reconstruction.reg_image_ids()
    }
    xyz, observers, errors = [], [], []
    for point in reconstruction.points3D.values():
        seen = [centers[e.image_id] for e in point.track.elements if e.image_id in centers]
        if not seen:
            continue
        xyz.append(point.xyz)
        observers.append(np.mean(seen, axis=0))
        errors.append(point.error)
    return (
        np.asarray(xyz, float).reshape(-1, 3),
        np.asarray(observers, float).reshape(-1, 3),
        np.asarray(errors, float),
    )


# --------------------------------------------------------------------------------------------
# Similarity transforms


@dataclass(frozen=True)
class Similarity:
    """``x_new = scale * R_new_from_old @ x_old + t_new_from_old``."""

    scale: float
    R_new_from_old: np.ndarray
    t_new_from_old: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points in the old frame -> the new frame."""
        return self.scale * np.asarray(points) @ self.R_new_from_old.T + self.t_new_from_old


def apply_similarity(reconstruction: pycolmap.Reconstruction, sim: Similarity) -> None:
    """Transform a pycolmap reconstruction in place (poses and points)."""
    import pycolmap

    rotation = pycolmap.Rotation3d(np.asarray(sim.R_new_from_old, dtype=np.float64))
    t = np.asarray(sim.t_new_from_old, dtype=np.float64)
    reconstruction.transform(pycolmap.Sim3d(float(sim.scale), rotation, t))


def write_model(reconstruction: pycolmap.Reconstruction, out_dir: Path) -> None:
    """Write a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``, and the
    rig and frame files COLMAP 3.12+ adds)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    reconstruction.write_text(str(out_dir))
