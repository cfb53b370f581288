"""A synthetic multi-view room rendered by Mitsuba 3, with known cameras and geometry.

The camera and geometry reconstruction of issue 6 (the photogrammetry front end of the
Grosch, Mueller, Kresse 2003 pipeline) must be tested on photographs made by a renderer that is
not ours. This module builds a closed box room whose six faces carry procedural textures
(multi-octave value noise plus random discs, generated with numpy) so that SIFT finds features
everywhere, optionally with ArUco markers of known size on the walls, and renders it with
Mitsuba 3 from cameras on a ring inside the room, each looking across it.

To keep the renders noise-free and fast, every face is an *area emitter* whose radiance is its
texture, rendered with ``path`` at ``max_depth=1``: a pixel is the (antialiased) texture it
sees. Shading plays no part in feature matching, so nothing is lost for these tests.

Conventions: world z up, floor at z = 0, room ``[0, X] x [0, Y] x [0, Z]`` metres. Cameras are
COLMAP's (x right, y down, z forward; ``cam_from_world``; pixel centres at +0.5). Mitsuba's
camera frame is +x left, +y up, +z forward, so ``to_world = world_from_cam @ diag(-1, -1, 1)``.

=====================  =======================================================  ==========
parameter              meaning                                                  default
=====================  =======================================================  ==========
``size_m``             room extents X, Y, Z, metres                             4, 3, 2.5
``width``, ``height``  image size, pixels                                       480, 360
``fov_x_deg``          horizontal field of view, degrees                        90
``n_views``            cameras on the ring                                      8
``spp``                samples per pixel (antialiasing only)                    8
``marker_size_m``      side of each ArUco marker's black square (None: none)    0.35
=====================  =======================================================  ==========
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TEXELS_PER_M = 160
"""Texture resolution on the walls, texels per metre (a pixel covers ~8 mm at 2.5 m)."""

ARUCO_DICTIONARY = "DICT_4X4_50"
MARKER_MARGIN = 0.25
"""White quiet zone around each marker, as a fraction of its side (ArUco needs one)."""

SCENE_VERSION = 2
"""Bump when the room, cameras or textures change (invalidates cached renders)."""

LLVM_PATH = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"


@dataclass(frozen=True)
class TrueCamera:
    """A pinhole camera in COLMAP's convention (x right, y down, z forward)."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray

    @property
    def center_in_world(self) -> np.ndarray:
        return -self.R_cam_from_world.T @ self.t_cam_from_world

    def project(self, points_in_world: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 2) pixels (upper-left pixel centre at 0.5, 0.5)."""
        p = np.asarray(points_in_world, float).reshape(-1, 3) @ self.R_cam_from_world.T
        p = p + self.t_cam_from_world
        return np.stack(
            [self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], 1
        )


@dataclass(frozen=True)
class Face:
    """One textured rectangle of the room: centre, in-plane half axes, inward unit normal."""

    name: str
    center: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n)

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) world metres."""
        c, u, v = self.center, self.axis_u, self.axis_v
        return np.array([c - u - v, c + u - v, c + u + v, c - u + v])


@dataclass(frozen=True)
class MultiviewScene:
    """What was rendered: ``hdr_dir/<view>.exr`` and the truth."""

    hdr_dir: Path
    cameras: dict[str, TrueCamera]
    faces: tuple[Face, ...]
    size_m: tuple[float, float, float]
    markers: tuple[Face, ...]
    marker_size_m: float | None

    @property
    def views(self) -> list[str]:
        return list(self.cameras)

    @property
    def room_diagonal_m(self) -> float:
        return float(np.linalg.norm(self.size_m))

    def centers(self) -> np.ndarray:
        return np.array([c.center_in_world for c in self.cameras.values()])


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """(H, W, 3) bilinear value noise with ``cells`` cells across the longer side."""
    h, w = shape
    gh, gw = max(2, int(round(cells * h / max(h, w))) + 1), max(2, int(cells * w / max(h, w)) + 1)
    grid = rng.uniform(0.0, 1.0, (gh, gw, 3))
    y = np.linspace(0, gh - 1, h)
    x = np.linspace(0, gw - 1, w)
    y0 = np.minimum(np.floor(y).astype(int), gh - 2)
    x0 = np.minimum(np.floor(x).astype(int), gw - 2)
    fy = (y - y0)[:, None, None]
    fx = (x - x0)[None, :, None]
    g00 = grid[y0][:, x0]
    g01 = grid[y0][:, x0 + 1]
    g10 = grid[y0 + 1][:, x0]
    g11 = grid[y0 + 1][:, x0 + 1]
    return (1 - fy) * ((1 - fx) * g00 + fx * g01) + fy * ((1 - fx) * g10 + fx * g11)


def make_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float32 linear texture in [0.03, 1]: noise octaves plus random discs."""
    h, w = shape
    tex = np.zeros((h, w, 3))
    for cells, amplitude in ((3, 0.35), (8, 0.3), (24, 0.25), (64, 0.2)):
        tex += amplitude * _value_noise(rng, shape, cells)
    tex /= 1.1
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(int(h * w / 900)):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        r = rng.uniform(2.0, 14.0)
        inside = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        tex[inside] = rng.uniform(0.0, 1.0, 3)
    return np.clip(tex**1.5, 0.03, 1.0).astype(np.float32)


def marker_texture(marker_id: int) -> np.ndarray:
    """(S, S, 3) float32: the ArUco marker (black 0.03 / white 1) with its white margin."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICTIONARY))
    side = 120
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, side)
    pad = int(round(side * MARKER_MARGIN))
    image = np.pad(marker, pad, constant_values=255).astype(np.float32) / 255.0
    image = np.flipud(image)  # Mitsuba puts texture row 0 at v = 0 (the bottom edge)
    return np.repeat(np.clip(image, 0.03, 1.0)[:, :, None], 3, axis=2)


def room_faces(size_m: tuple[float, float, float]) -> tuple[Face, ...]:
    """The six faces of the box room with inward normals (axis_u x axis_v = normal)."""
    X, Y, Z = size_m
    e = np.eye(3)
    return (
        Face("floor", np.array([X / 2, Y / 2, 0.0]), e[0] * X / 2, e[1] * Y / 2),
        Face("ceiling", np.array([X / 2, Y / 2, Z]), e[1] * Y / 2, e[0] * X / 2),
        Face("wall_y0", np.array([X / 2, 0.0, Z / 2]), e[2] * Z / 2, e[0] * X / 2),
        Face("wall_x1", np.array([X, Y / 2, Z / 2]), e[2] * Z / 2, e[1] * Y / 2),
        Face("wall_y1", np.array([X / 2, Y, Z / 2]), e[0] * X / 2, e[2] * Z / 2),
        Face("wall_x0", np.array([0.0, Y / 2, Z / 2]), e[1] * Y / 2, e[2] * Z / 2),
    )


def wall_markers(size_m: tuple[float, float, float], marker_size_m: float) -> tuple[Face, ...]:
    """One marker (with margin) on each wall at 1 m height, 2 mm in front of it."""
    half = marker_size_m * (1 + 2 * MARKER_MARGIN) / 2
    markers = []
    for face in room_faces(size_m)[2:]:
        n = face.normal
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(up, n)  # so that right x up = n
        center = face.center + n * 0.002 + np.array([0.0, 0.0, 1.0 - face.center[2]])
        center = center + right * 0.4
        markers.append(Face(f"marker_{len(markers)}", center, right * half, up * half))
    return tuple(markers)


def ring_cameras(
    size_m: tuple[float, float, float], n_views: int, width: int, height: int, fov_x_deg: float
) -> dict[str, TrueCamera]:
    """Cameras on an ellipse around the room centre, each looking across the room."""
    X, Y, _ = size_m
    f = (width / 2) / np.tan(np.radians(fov_x_deg) / 2)
    cams = {}
    for k in range(n_views):
        theta = 2 * np.pi * k / n_views + 0.2
        ring = np.array([np.cos(theta), np.sin(theta)])
        origin = np.array([*(np.array([X / 2, Y / 2]) + ring * [0.22 * X, 0.2 * Y]), 1.35])
        origin[2] += 0.15 * np.sin(3 * theta)
        target = np.array([*(np.array([X / 2, Y / 2]) - ring * [0.4 * X, 0.4 * Y]), 1.2])
        forward = (target - origin) / np.linalg.norm(target - origin)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R_world_from_cam = np.stack([right, down, forward], axis=1)
        R = R_world_from_cam.T
        cams[f"view{k}"] = TrueCamera(
            f"view{k}", width, height, f, f, width / 2, height / 2, R, -R @ origin
        )
    return cams


def _rect_to_world(face: Face) -> np.ndarray:
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = face.axis_u, face.axis_v, face.normal, face.center
    return m


def render(scene: MultiviewScene, textures: dict[str, np.ndarray], spp: int) -> None:
    """Render every camera of ``scene`` to ``scene.hdr_dir/<view>.exr`` with Mitsuba 3."""
    os.environ.setdefault("DRJIT_LIBLLVM_PATH", LLVM_PATH)
    import mitsuba as mi

    from relight.core.imageio import write_exr

    try:
        mi.set_variant("llvm_ad_rgb")
    except (ImportError, AttributeError):
        mi.set_variant("scalar_rgb")
    shapes = {}
    for face in (*scene.faces, *scene.markers):
        shapes[face.name] = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(_rect_to_world(face).tolist()),
            "emitter": {
                "type": "area",
                "radiance": {
                    "type": "bitmap",
                    "bitmap": mi.Bitmap(textures[face.name]),
                    "raw": True,
                    "filter_type": "bilinear",
                },
            },
        }
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    for cam in scene.cameras.values():
        world_from_cam = np.eye(4)
        world_from_cam[:3, :3] = cam.R_cam_from_world.T
        world_from_cam[:3, 3] = cam.center_in_world
        fov_x = np.degrees(2 * np.arctan(cam.width / 2 / cam.fx))
        sensor = {
            "type": "perspective",
            "fov": float(fov_x),
            "fov_axis": "x",
            "to_world": mi.ScalarTransform4f((world_from_cam @ flip).tolist()),
            "film": {
                "type": "hdrfilm",
                "width": cam.width,
                "height": cam.height,
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": "independent", "sample_count": spp},
        }
        mi_scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "path", "max_depth": 1},
                "sensor": sensor,
                **shapes,
            }
        )
        image = np.asarray(mi.render(mi_scene, seed=0), dtype=np.float32)[:, :, :3]
        write_exr(scene.hdr_dir / f"{cam.name}.exr", image)


def make_scene(
    out_dir: Path,
    *,
    size_m: tuple[float, float, float] = (4.0, 3.0, 2.5),
    width: int = 480,
    height: int = 360,
    fov_x_deg: float = 90.0,
    n_views: int = 8,
    spp: int = 8,
    marker_size_m: float | None = 0.35,
    seed: int = 7,
) -> MultiviewScene:
    """Render the room into ``out_dir/hdr`` (skipped when a finished render is there)."""
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    faces = room_faces(size_m)
    markers = wall_markers(size_m, marker_size_m) if marker_size_m else ()
    scene = MultiviewScene(
        hdr_dir=out_dir / "hdr",
        cameras=ring_cameras(size_m, n_views, width, height, fov_x_deg),
        faces=faces,
        size_m=size_m,
        markers=markers,
        marker_size_m=marker_size_m,
    )
    stamp = out_dir / "rendered.json"
    key = {"size": size_m, "w": width, "h": height, "fov": fov_x_deg, "n": n_views, "spp": spp}
    key.update(marker=marker_size_m, seed=seed, version=SCENE_VERSION)
    if stamp.is_file() and json.loads(stamp.read_text()) == key:
        return scene
    textures = {}
    for face in faces:
        extent = 2 * np.array([np.linalg.norm(face.axis_v), np.linalg.norm(face.axis_u)])
        textures[face.name] = make_texture(rng, tuple(int(e * TEXELS_PER_M) for e in extent))
    for i, marker in enumerate(markers):
        textures[marker.name] = marker_texture(i)
    scene.hdr_dir.mkdir(parents=True, exist_ok=True)
    render(scene, textures, spp)
    stamp.write_text(json.dumps(key))
    return scene


def write_blank_view(scene: MultiviewScene, name: str = "blank") -> Path:
    """A uniform grey HDR image of the scene's size: a view no feature matcher can place."""
    from relight.core.imageio import write_exr

    cam = next(iter(scene.cameras.values()))
    path = scene.hdr_dir.parent / "blank" / f"{name}.exr"
    write_exr(path, np.full((cam.height, cam.width, 3), 0.4, np.float32))
    return path


def write_colmap_text(scene: MultiviewScene, out_dir: Path) -> Path:
    """The true cameras as a COLMAP text model (``points3D.txt`` empty)."""
    from scipy.spatial.transform import Rotation

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cams, images = ["# Camera list"], ["# Image list"]
    for i, cam in enumerate(scene.cameras.values(), start=1):
        intrinsics = " ".join(f"{float(p):.17g}" for p in (cam.fx, cam.fy, cam.cx, cam.cy))
        cams.append(f"{i} PINHOLE {cam.width} {cam.height} {intrinsics}")
        x, y, z, w = Rotation.from_matrix(cam.R_cam_from_world).as_quat()
        pose = " ".join(f"{float(p):.17g}" for p in (w, x, y, z, *cam.t_cam_from_world))
        images.append(f"{i} {pose} {i} {cam.name}")
        images.append("")
    (out_dir / "cameras.txt").write_text("\n".join(cams) + "\n")
    (out_dir / "images.txt").write_text("\n".join(images) + "\n")
    (out_dir / "points3D.txt").write_text("# empty\n")
    return out_dir


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True):
    """Least-squares similarity ``target ~ s R source + t`` (Umeyama 1991).

    Returns ``(s, R, t, residuals)`` with residuals (N,) metres in the target frame.
    """
    src, dst = np.asarray(source, float), np.asarray(target, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean()) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    residuals = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
    return s, R, t, residuals


def true_surface_point(scene: MultiviewScene, view: str, pixel: np.ndarray) -> np.ndarray:
    """Where the ray of ``pixel`` in ``view`` leaves the box room (world metres)."""
    cam = scene.cameras[view]
    d_cam = np.array([(pixel[0] - cam.cx) / cam.fx, (pixel[1] - cam.cy) / cam.fy, 1.0])
    d = cam.R_cam_from_world.T @ d_cam
    o = cam.center_in_world
    bounds = np.array(scene.size_m)
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (bounds - o) / d, np.where(d < 0, -o / d, np.inf))
    return o + t.min() * d


def distance_scale(scene: MultiviewScene, view: str, pixels: list[list[float]]) -> dict:
    """The manifest's ``scale`` for two pixels of ``view``: their true surface distance."""
    a, b = (true_surface_point(scene, view, np.asarray(p, float)) for p in pixels)
    return {
        "distance_m": float(np.linalg.norm(a - b)),
        "between": [{"view": view, "pixel": list(map(float, p))} for p in pixels],
    }


def stage_inputs(root: Path, scene: MultiviewScene, scale: dict | None) -> dict[str, Path]:
    """The ``views`` and ``scale`` input trees of the camera stage, written under ``root``."""
    (root / "views").mkdir(parents=True, exist_ok=True)
    views = {"views": [{"name": v, "has_hdr": True, "brackets": 0} for v in scene.views]}
    (root / "views" / "views.json").write_text(json.dumps(views))
    (root / "scale").mkdir(exist_ok=True)
    (root / "scale" / "scale.json").write_text(json.dumps(scale))
    return {"hdr": scene.hdr_dir, "views": root / "views", "scale": root / "scale"}


def run_camera_stage(scene: MultiviewScene, scale: dict, root: Path, **params) -> tuple[Path, dict]:
    """Run the ``reconstruct_cameras`` body once into ``root/cameras`` (cached by a stamp with
    its figures); returns the model folder and the figures."""
    import relight.dag  # noqa: F401  (registers the stages)
    from relight.capture.reconstruct_cameras import (
        ReconstructCamerasParams,
        reconstruct_cameras,
    )
    from relight.pipeline.stage import StageContext, registered_stages

    stamp = root / "figures.json"
    key = {"scale": scale, "params": params, "scene": str(scene.hdr_dir)}
    if stamp.is_file() and json.loads(stamp.read_text())["key"] == key:
        return root / "cameras", json.loads(stamp.read_text())["figures"]
    inputs = stage_inputs(root, scene, scale)
    out = root / "cameras"
    if out.exists():
        import shutil

        shutil.rmtree(out)
    out.mkdir(parents=True)
    spec = registered_stages()["reconstruct_cameras"]
    ctx = StageContext(spec, ReconstructCamerasParams(**params), inputs, {"cameras": out})
    reconstruct_cameras(ctx)
    stamp.write_text(json.dumps({"key": key, "figures": ctx.figures}, default=str))
    return out, ctx.figures
