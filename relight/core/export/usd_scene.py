"""The room as a USD stage (``.usda``): geometry, materials, the light and the cameras.

=====================  ==================================================================
``/Room/Geometry/<p>``  one ``UsdGeom.Mesh`` per polygon (world metres), bound to
                        ``/Room/Materials/<p>``: a ``UsdPreviewSurface`` whose
                        ``diffuseColor`` is the recovered reflectance (no specular,
                        roughness 1: the paper's surfaces are diffuse)
``/Room/Light``         a ``UsdLux.SphereLight`` at the light's position, radius half its
                        largest extent (``treatAsPoint`` for a point light), with
                        ``ShapingAPI`` reading the IES file; its local frame is the
                        luminaire frame (rows of ``luminaire_from_world``: nadir -Z, C0 +X,
                        C90 +Y), which is the UsdLux primary axis (-Z)
``/Room/Cameras/<v>``   one ``UsdGeom.Camera`` per view: COLMAP's pose (x right, y down,
                        z forward) turned into USD's (x right, y up, looking along -Z);
                        apertures and focal length in mm for a 36 mm wide film,
                        principal point as aperture offsets
=====================  ==================================================================

Units: ``metersPerUnit`` 1, ``upAxis`` Z (the world frame of the bundle is kept as is).
The light's ``intensity`` is in the photographs' units: a sphere of radius r and luminance
L has intensity L * pi r^2 toward any direction, so ``intensity = photo_units_per_candela /
(pi r^2)`` with ``normalize`` and ``shaping:ies:normalize`` off makes the light's intensity
the IES candela x photo units per candela, as in the photographs (a renderer that honours
UsdLux units renders the photograph's radiance). ``customData`` keeps the factors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.export.scene import ExportScene, identifier

FILM_WIDTH_MM = 36.0
"""Horizontal aperture written for every camera (the ratio focal / aperture is what counts)."""


def _matrix(rows_in_world: np.ndarray, origin_in_world: np.ndarray):
    """A USD matrix (row vectors: local axes as rows, then the origin) from a rotation whose
    rows are the local axes in world."""
    from pxr import Gf

    m = np.eye(4)
    m[:3, :3] = rows_in_world
    m[3, :3] = origin_in_world
    return Gf.Matrix4d(m.tolist())


def _material(stage, path: str, rgb: np.ndarray):
    """A ``UsdPreviewSurface`` material of diffuse colour ``rgb``."""
    from pxr import Gf, Sdf, UsdShade

    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    colour = Gf.Vec3f(*[float(v) for v in rgb])
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(colour)
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    shader.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
    shader.CreateInput("specularColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0, 0, 0))
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def _mesh(stage, path: str, vertices: np.ndarray, faces: np.ndarray, material) -> None:
    from pxr import UsdGeom, UsdShade, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in np.ravel(faces)]))
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.CreateDoubleSidedAttr(True)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(mesh.GetPointsAttr().Get()))
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def _light(stage, scene: ExportScene, ies_file: str) -> None:
    from pxr import Gf, Sdf, UsdGeom, UsdLux

    light = UsdLux.SphereLight.Define(stage, "/Room/Light")
    radius = scene.light_radius_m
    light.CreateRadiusAttr(radius)
    light.CreateTreatAsPointAttr(bool(scene.light.is_point))
    light.CreateNormalizeAttr(False)
    light.CreateExposureAttr(0.0)
    intensity = scene.photo_units_per_candela / (math.pi * radius * radius)
    light.CreateIntensityAttr(float(intensity))
    light.CreateColorAttr(Gf.Vec3f(*[float(v) for v in scene.rgb_ratio]))
    shaping = UsdLux.ShapingAPI.Apply(light.GetPrim())
    shaping.CreateShapingIesFileAttr(Sdf.AssetPath(ies_file))
    shaping.CreateShapingIesNormalizeAttr(False)
    shaping.CreateShapingIesAngleScaleAttr(0.0)
    m = _matrix(scene.light.luminaire_from_world, scene.light.position_in_world)
    UsdGeom.Xformable(light).AddTransformOp().Set(m)
    light.GetPrim().SetCustomDataByKey(
        "relight:photoUnitsPerCandela", scene.photo_units_per_candela
    )
    light.GetPrim().SetCustomDataByKey("relight:photometry", "relative (per 1000 lm)")


def usd_camera_rows(cam: ViewCamera) -> np.ndarray:
    """The USD camera's local axes in world (rows): x right, y up, z backwards, from COLMAP's
    x right, y down, z forward (rows of ``R_cam_from_world``)."""
    return np.asarray(cam.R_cam_from_world, float) * np.array([[1.0], [-1.0], [-1.0]])


def camera_apertures_mm(cam: ViewCamera) -> dict[str, float]:
    """Focal length, apertures and aperture offsets (mm) of a pinhole view, for a film
    ``FILM_WIDTH_MM`` wide (distortion, if any, is not representable and dropped)."""
    fx = fy = cam.focal_px()
    cx, cy = cam.width / 2.0, cam.height / 2.0
    p = np.asarray(cam.params, float)
    if cam.model in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"):
        fx, fy, cx, cy = (float(v) for v in p[:4])
    elif cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        cx, cy = float(p[1]), float(p[2])
    mm_per_px = FILM_WIDTH_MM / cam.width
    focal = fx * mm_per_px
    return {
        "focalLength": focal,
        "horizontalAperture": FILM_WIDTH_MM,
        "verticalAperture": cam.height * mm_per_px * fx / fy,
        # a positive offset moves the film window right / up of the optical axis, whose
        # image is then left of / below the image centre (cx < W/2, cy > H/2)
        "horizontalApertureOffset": (cam.width / 2.0 - cx) * mm_per_px,
        "verticalApertureOffset": (cy - cam.height / 2.0) * mm_per_px * fx / fy,
    }


def _camera(stage, path: str, cam: ViewCamera) -> None:
    from pxr import Gf, UsdGeom

    usd_cam = UsdGeom.Camera.Define(stage, path)
    for key, value in camera_apertures_mm(cam).items():
        usd_cam.GetPrim().GetAttribute(key).Set(float(value))
    usd_cam.CreateProjectionAttr("perspective")
    usd_cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 1000.0))
    UsdGeom.Xformable(usd_cam).AddTransformOp().Set(
        _matrix(usd_camera_rows(cam), cam.center_in_world)
    )
    usd_cam.GetPrim().SetCustomDataByKey("relight:view", cam.name)
    usd_cam.GetPrim().SetCustomDataByKey("relight:imageSize", Gf.Vec2i(cam.width, cam.height))


def write_usd(scene: ExportScene, path: Path, ies_file: str = "light.ies") -> None:
    """The room as a ``.usda`` at ``path``; ``ies_file`` is the IES profile's path relative
    to it (the caller writes that file)."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, "/Room")
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.Scope.Define(stage, "/Room/Materials")
    UsdGeom.Scope.Define(stage, "/Room/Geometry")
    for k, name in enumerate(scene.mesh.polygon_names):
        ident = identifier(name)
        mat = _material(stage, f"/Room/Materials/{ident}", scene.rho[k])
        vertices, faces = scene.polygon_triangles(k)
        _mesh(stage, f"/Room/Geometry/{ident}", vertices, faces, mat)
        stage.GetPrimAtPath(f"/Room/Geometry/{ident}").SetCustomDataByKey("relight:polygon", name)
    for obj in scene.objects:
        ident = identifier(obj.name, "object")
        mat = _material(stage, f"/Room/Materials/object_{ident}", np.asarray(obj.rgb))
        _mesh(stage, f"/Room/Objects/{ident}", obj.vertices, obj.faces, mat)
    _light(stage, scene, ies_file)
    UsdGeom.Scope.Define(stage, "/Room/Cameras")
    for name, cam in sorted(scene.cameras.items()):
        _camera(stage, f"/Room/Cameras/{identifier(name, 'view')}", cam)
    stage.GetRootLayer().Save()
