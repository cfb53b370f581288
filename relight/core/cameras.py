"""Camera models of a scene: COLMAP text or binary models read with pycolmap.

Pixel convention (COLMAP's and the bundle spec's): u right, v down, the centre of the
upper-left pixel at (0.5, 0.5). Extrinsics are ``cam_from_world``: x_cam = R x_world + t.
Supported intrinsics: PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV (distortion is
undone with pycolmap's own ``cam_from_img``, so rays match COLMAP exactly).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUPPORTED_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


class CameraModelError(ValueError):
    """A COLMAP model that cannot be read or does not fit the bundle."""


@dataclass(frozen=True)
class ViewCamera:
    """One registered view: intrinsics and world-to-camera pose.

    ``R_cam_from_world`` (3,3) and ``t_cam_from_world`` (3,) metres map world points into
    the camera frame (x right, y down, z forward)."""

    name: str
    model: str
    width: int
    height: int
    params: np.ndarray
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray

    @property
    def center_in_world(self) -> np.ndarray:
        """(3,) camera centre, world metres."""
        return -self.R_cam_from_world.T @ self.t_cam_from_world

    def cam_from_img(self, pixels: np.ndarray) -> np.ndarray:
        """(N,2) pixels -> (N,2) normalised image-plane points (x/z, y/z), distortion undone."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.model in ("PINHOLE", "SIMPLE_PINHOLE"):
            fx, fy, cx, cy = _pinhole(self)
            return np.stack([(pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy], axis=1)
        return np.asarray(_make_camera(self).cam_from_img(pixels), dtype=np.float64)

    def pixel_rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays through pixels: origins (N,3) metres and unit directions (N,3)."""
        xy = self.cam_from_img(pixels)
        dirs_cam = np.empty((len(xy), 3))
        dirs_cam[:, :2] = xy
        dirs_cam[:, 2] = 1.0
        x, y = dirs_cam[:, 0], dirs_cam[:, 1]
        inv_length = 1.0 / np.sqrt(x * x + y * y + 1.0)  # a rotation keeps the length
        dirs_world = dirs_cam @ self.R_cam_from_world  # R^T applied to row vectors
        dirs_world *= inv_length[:, None]
        origins = np.broadcast_to(self.center_in_world, dirs_world.shape).copy()
        return origins, dirs_world

    def pixel_centers(self, supersample: int = 1) -> np.ndarray:
        """(H*s*W*s, 2) sub-pixel centres in row-major order (v slow, u fast)."""
        s = int(supersample)
        offsets = (np.arange(s) + 0.5) / s
        u = (np.arange(self.width)[:, None] + offsets[None, :]).ravel()
        v = (np.arange(self.height)[:, None] + offsets[None, :]).ravel()
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu.ravel(), vv.ravel()], axis=1)

    def project(self, points_in_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points -> (N,2) pixels and (N,) depth along the optical axis (metres)."""
        p = np.asarray(points_in_world, dtype=np.float64).reshape(-1, 3)
        p_cam = p @ self.R_cam_from_world.T + self.t_cam_from_world
        depth = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p_cam[:, :2] / depth[:, None]
        if self.model in ("PINHOLE", "SIMPLE_PINHOLE"):
            fx, fy, cx, cy = _pinhole(self)
            pixels = np.stack([xy[:, 0] * fx + cx, xy[:, 1] * fy + cy], axis=1)
        else:
            xyz = np.column_stack([xy, np.ones(len(xy))])
            pixels = np.asarray(_make_camera(self).img_from_cam(xyz), dtype=np.float64)
        return pixels, depth

    def focal_px(self) -> float:
        """Mean focal length in pixels (for converting pixel noise to angles)."""
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            return float(self.params[0])
        return float((self.params[0] + self.params[1]) / 2)


def _pinhole(cam: ViewCamera) -> tuple[float, float, float, float]:
    p = cam.params
    if cam.model == "SIMPLE_PINHOLE":
        return float(p[0]), float(p[0]), float(p[1]), float(p[2])
    return float(p[0]), float(p[1]), float(p[2]), float(p[3])


def _make_camera(cam: ViewCamera):
    import pycolmap

    camera = pycolmap.Camera.create_from_model_name(1, cam.model, 1.0, cam.width, cam.height)
    camera.params = np.asarray(cam.params, dtype=np.float64)
    return camera


def load_cameras(model_dir: Path) -> dict[str, ViewCamera]:
    """Every image of a COLMAP model (text or binary) by image name (= view name)."""
    import pycolmap

    model_dir = Path(model_dir)
    has_text = (model_dir / "cameras.txt").is_file() and (model_dir / "images.txt").is_file()
    has_bin = (model_dir / "cameras.bin").is_file() and (model_dir / "images.bin").is_file()
    if not (has_text or has_bin):
        raise CameraModelError(
            f"{model_dir.name}: no COLMAP model "
            "(cameras.txt + images.txt, or cameras.bin + images.bin)"
        )
    try:
        reconstruction = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError with its message
        raise CameraModelError(f"{model_dir.name}: COLMAP model unreadable: {exc}") from None
    views = {}
    for image in reconstruction.images.values():
        camera = reconstruction.cameras[image.camera_id]
        model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
        if model not in SUPPORTED_MODELS:
            raise CameraModelError(
                f"{model_dir.name}: image {image.name!r} uses camera model {model}; "
                f"supported: {', '.join(SUPPORTED_MODELS)}"
            )
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        views[image.name] = ViewCamera(
            name=image.name,
            model=model,
            width=int(camera.width),
            height=int(camera.height),
            params=np.asarray(camera.params, dtype=np.float64),
            R_cam_from_world=np.asarray(pose.rotation.matrix(), dtype=np.float64),
            t_cam_from_world=np.asarray(pose.translation, dtype=np.float64),
        )
    if not views:
        raise CameraModelError(f"{model_dir.name}: the COLMAP model has no images")
    return views
