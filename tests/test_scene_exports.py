"""The room exported for other tools: the USD stage opened with ``pxr`` (usd-core) gives back
the light's position, orientation, IES path and scale, the materials and the cameras."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from relight.core.export.usd_scene import write_usd
from tests.export_scenes import truth_scene

pxr = pytest.importorskip("pxr", reason="usd-core not installed")


def _rows(matrix) -> np.ndarray:
    return np.asarray([[matrix[i][j] for j in range(4)] for i in range(4)])


def test_usd_round_trips_light_materials_and_cameras(example_room: Path, tmp_path: Path):
    from pxr import Usd, UsdGeom, UsdLux, UsdShade

    scene = truth_scene(example_room, asymmetry=0.5)
    write_usd(scene, tmp_path / "room.usda", "light.ies")
    stage = Usd.Stage.Open(str(tmp_path / "room.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == "Z"

    # The light: where it is, how it is turned, which IES file, how bright
    light = UsdLux.SphereLight(stage.GetPrimAtPath("/Room/Light"))
    world = _rows(UsdGeom.Xformable(light).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    np.testing.assert_allclose(world[3, :3], scene.light.position_in_world, atol=1e-9)
    np.testing.assert_allclose(world[:3, :3], scene.light.luminaire_from_world, atol=1e-9)
    # USD's primary axis (-Z local) is the beam axis in world
    axis = -world[2, :3]
    truth_axis = np.asarray([0.27387874606635865, 0.07825107030467397, -0.9585756112322554])
    assert np.degrees(np.arccos(np.clip(axis @ truth_axis, -1, 1))) < 1e-6
    shaping = UsdLux.ShapingAPI(light.GetPrim())
    assert shaping.GetShapingIesFileAttr().Get().path == "light.ies"
    assert shaping.GetShapingIesNormalizeAttr().Get() is False
    r = light.GetRadiusAttr().Get()
    assert light.GetTreatAsPointAttr().Get() is True
    candela_units = light.GetIntensityAttr().Get() * math.pi * r * r
    assert candela_units == pytest.approx(scene.photo_units_per_candela, rel=1e-6)
    np.testing.assert_allclose(light.GetColorAttr().Get(), scene.rgb_ratio, rtol=1e-6)

    # Every polygon a mesh bound to a preview surface of its reflectance
    for k, name in enumerate(scene.mesh.polygon_names):
        prim = stage.GetPrimAtPath(f"/Room/Geometry/{name}")
        mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        shader = UsdShade.Shader(stage.GetPrimAtPath(f"{mat.GetPath()}/PreviewSurface"))
        rgb = shader.GetInput("diffuseColor").Get()
        np.testing.assert_allclose(rgb, scene.rho[k], rtol=1e-6)
        faces = UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get()
        assert len(faces) == int((scene.mesh.face_polygon == k).sum())

    # The camera: projecting a room corner through the USD camera gives COLMAP's pixel
    cam_prim = stage.GetPrimAtPath("/Room/Cameras/view0")
    gf_cam = UsdGeom.Camera(cam_prim).GetCamera(Usd.TimeCode.Default())
    view = scene.cameras["view0"]
    corner = scene.mesh.vertices[:8]
    expected_px, depth = view.project(corner)
    frustum = gf_cam.frustum
    for point, px, z in zip(corner, expected_px, depth, strict=True):
        if z <= 0.1:
            continue
        ndc = frustum.ComputeViewMatrix().Transform(pxr.Gf.Vec3d(*point))
        ndc = frustum.ComputeProjectionMatrix().Transform(ndc)
        u = (ndc[0] + 1) / 2 * view.width
        v = (1 - ndc[1]) / 2 * view.height
        assert abs(u - px[0]) < 1e-3 and abs(v - px[1]) < 1e-3, (u, v, px)


def _cycles_lookup(reader_ldt, d_local: np.ndarray) -> np.ndarray:
    """What Cycles reads of a file for light-space directions: ``kernel/svm/ies.h`` looks up
    vertical ``acos(-z)`` and horizontal ``atan2(x, y) + pi`` (bilinear here)."""
    from scipy.interpolate import RegularGridInterpolator

    h = np.asarray(reader_ldt.header.c_angles, float)
    g = np.asarray(reader_ldt.header.g_angles, float)
    table = np.asarray(reader_ldt.intensities, float)
    h, table = np.concatenate([h, [360.0]]), np.vstack([table, table[:1]])
    interp = RegularGridInterpolator((h, g), table)
    v = np.degrees(np.arccos(np.clip(-d_local[:, 2], -1, 1)))
    hc = np.mod(np.degrees(np.arctan2(d_local[:, 0], d_local[:, 1]) + np.pi), 360.0)
    return interp(np.stack([hc, v], axis=1))


def test_cycles_ies_file_reads_back_our_asymmetric_table(example_room: Path, tmp_path: Path):
    """The re-indexed file, read by an independent parser (``eulumdat-ies``) and looked up
    as Cycles' kernel does, gives the goniometric's luminance in every direction; the LM-63
    file looked up that way gives the mirror image (the issue's 51 % error)."""
    import warnings

    from relight.core.export.cycles_ies import write_cycles_ies
    from relight.core.goniometric import LUMA_709
    from relight.core.photometry_ies import write_ies

    eulumdat_ies = pytest.importorskip("eulumdat_ies", reason="eulumdat-ies not installed")
    scene = truth_scene(example_room, asymmetry=0.8)
    write_cycles_ies(scene.table, tmp_path / "cycles.ies")
    write_ies(scene.table, tmp_path / "lm63.ies")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        cycles = eulumdat_ies.ies_to_ldt(tmp_path / "cycles.ies")
        lm63 = eulumdat_ies.ies_to_ldt(tmp_path / "lm63.ies")
    rng = np.random.default_rng(3)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[-d[:, 2] > np.cos(np.radians(60))]  # inside the beam, where the light is
    truth = scene.light.goniometric.intensity(d) @ LUMA_709
    units = scene.photo_units_per_candela
    got = _cycles_lookup(cycles, d) * units
    np.testing.assert_allclose(got, truth, rtol=0.02, atol=1e-3 * truth.max())
    mirrored = _cycles_lookup(lm63, d) * units
    assert np.max(np.abs(mirrored - truth)) > 0.3 * truth.max()


def _artifact_dirs(example_room: Path, tmp_path: Path) -> dict[str, Path]:
    """The export stage's inputs, written from the truth scene as the stages write them."""
    import json
    import shutil

    from relight.core.artifacts.geometry import write_geometry

    scene = truth_scene(example_room, asymmetry=0.5)
    dirs = {n: tmp_path / n for n in ("geometry", "light", "materials", "cameras")}
    for d in dirs.values():
        d.mkdir()
    write_geometry(scene.mesh, dirs["geometry"])
    g = scene.light.goniometric
    np.savez(
        dirs["light"] / "goniometric.npz", gamma_deg=g.gamma_deg, phi_deg=g.phi_deg, rgb=g.rgb,
        nearest_sample_deg=np.zeros(g.rgb.shape[:2]), coverage_deg=np.float64(10.0),
        frame=scene.light.luminaire_from_world, position=scene.light.position_in_world,
        extent=scene.light.extent_m,
    )  # fmt: skip
    rho = {n: scene.rho[k].tolist() for k, n in enumerate(scene.mesh.polygon_names)}
    (dirs["materials"] / "materials.json").write_text(json.dumps(rho))
    shutil.copytree(example_room / "bundle" / "cameras", dirs["cameras"], dirs_exist_ok=True)
    return dirs


def test_export_stage_writes_every_format(example_room: Path, tmp_path: Path):
    from pxr import Usd, UsdLux

    from relight.core.export_scene import export_scene
    from relight.pipeline.stage import StageContext, registered_stages

    dirs = _artifact_dirs(example_room, tmp_path)
    out = tmp_path / "scene_export"
    out.mkdir()
    spec = registered_stages()["export_scene"]
    ctx = StageContext(spec, spec.params(), dirs, {"scene_export": out})
    export_scene(ctx)
    import json

    formats = json.loads((out / "formats.json").read_text())
    assert set(formats) == {"usd", "blender"}
    for files in formats.values():
        assert all((out / f).is_file() and (out / f).stat().st_size > 0 for f in files)
    stage = Usd.Stage.Open(str(out / "scene.usda"))
    shaping = UsdLux.ShapingAPI(stage.GetPrimAtPath("/Room/Light"))
    ies = out / shaping.GetShapingIesFileAttr().Get().path
    assert ies.read_text().startswith("IES:LM-63-2019")
    script = (out / "blender_scene.py").read_text()
    compile(script, "blender_scene.py", "exec")  # valid Python, data filled in
    assert "SCENE: dict = json.loads(" in script and "_RELIGHT_CONVENTION" in script
    assert ctx.figures["polygons"] == 11 and ctx.figures["cameras"] == 1


def test_usd_camera_with_off_centre_principal_point(example_room: Path, tmp_path: Path):
    """A view whose principal point is off the image centre (and fx != fy) projects through
    the USD camera
    (``Gf.Frustum`` of ``UsdGeom.Camera``) where COLMAP's model puts it."""
    import dataclasses

    from pxr import Gf, Usd, UsdGeom

    scene = truth_scene(example_room)
    view = scene.cameras["view0"]
    shifted = dataclasses.replace(view, params=np.array([251.0, 262.0, 141.0, 131.5]))
    scene = dataclasses.replace(scene, cameras={"view0": shifted})
    write_usd(scene, tmp_path / "room.usda")
    stage = Usd.Stage.Open(str(tmp_path / "room.usda"))
    gf_cam = UsdGeom.Camera(stage.GetPrimAtPath("/Room/Cameras/view0")).GetCamera(0)
    frustum = gf_cam.frustum
    corner = scene.mesh.vertices
    expected, depth = shifted.project(corner)
    tested = 0
    for point, px, z in zip(corner, expected, depth, strict=True):
        if z <= 0.1:
            continue
        ndc = frustum.ComputeProjectionMatrix().Transform(
            frustum.ComputeViewMatrix().Transform(Gf.Vec3d(*point))
        )
        u, v = (ndc[0] + 1) / 2 * shifted.width, (1 - ndc[1]) / 2 * shifted.height
        assert abs(u - px[0]) < 1e-3 and abs(v - px[1]) < 1e-3, (u, v, px)
        tested += 1
    assert tested >= 10
