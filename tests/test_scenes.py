"""The Mitsuba-rendered test scenes are what they claim: valid bundles, a COLMAP camera that
matches Mitsuba's, a light whose true intensity is known exactly, annotations that point at
the light. (Test data for relight, Grosch, Müller, Kresse 2003.)

Independent oracles: pycolmap reads the COLMAP model, Mitsuba itself renders the positions
and the direct light, and the geometry is read back from the bundle's OBJ and ray-cast here
with a plain Möller-Trumbore, not with the generator's caster.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from examples import mitsuba_render
from examples.bundle_files import camera_response
from examples.geometry import (
    icosphere,
    pinhole_model,
    qvec_from_rotation,
    rotation_from_qvec,
    shadow_annotations,
)
from examples.mitsuba_scene import generate_scene, true_intensity
from examples.presets import PRESETS, asym_room, preset, small_room
from examples.scene_description import Quad, SceneDescriptionError, SpotLight
from relight.pipeline.manifest import Manifest
from tests.scenes import REPO_ROOT, render_scene

pytest.importorskip("mitsuba")
pycolmap = pytest.importorskip("pycolmap")

CORNER_TOL_PX = 0.5
"""The brief's bound for COLMAP vs Mitsuba corner positions (measured: ~1e-5 px)."""
PROFILE_TOL_REL = 0.01
"""Direct light vs ρ/π I cos θ / r² (measured: ~3e-5, float32 rendering)."""
LINE_TOL_M = 1e-3
"""Noise-free shadow lines / planes pass this close to the light (measured: ~1e-6 m)."""
NOISY_LINE_TOL_M = 0.15
"""With 0.5 px annotation noise, lines still pass within this of the light."""
DEMO_BUNDLE = REPO_ROOT / "examples" / "demo-room" / "bundle"


# --------------------------------------------------------------------------------------------
# Fixtures and independent helpers


@pytest.fixture(scope="module")
def small() -> Path:
    return render_scene("small-room")


@pytest.fixture(scope="module")
def asym() -> Path:
    return render_scene("asym-room", spp=4, brackets=False)


def _truth(scene: Path) -> dict:
    return json.loads((scene / "truth.json").read_text())


def _colmap(bundle: Path):
    rec = pycolmap.Reconstruction(str(bundle / "cameras"))
    return rec, rec.images[1]


def _read_obj_triangles(path: Path) -> tuple[np.ndarray, list[str]]:
    """Triangles (T, 3, 3) and their group names from an OBJ with ``g``/``v``/``f`` lines."""
    verts, tris, groups, group = [], [], [], ""
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "g":
            group = parts[1]
        elif parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            tris.append([int(p.split("/")[0]) - 1 for p in parts[1:4]])
            groups.append(group)
    return np.array(verts)[np.array(tris)], groups


def _first_hit(tris: np.ndarray, origin: np.ndarray, d: np.ndarray) -> tuple[float, int]:
    """Möller-Trumbore over all triangles: nearest t > 0 along a ray, and which triangle."""
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("tk,tk->t", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = origin - tris[:, 0]
        u = np.einsum("tk,tk->t", s, p) / det
        q = np.cross(s, e1)
        v = (q @ d) / det
        t = np.einsum("tk,tk->t", e2, q) / det
    ok = (np.abs(det) > 1e-12) & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 1e-9)
    t = np.where(ok, t, np.inf)
    k = int(np.argmin(t))
    return float(t[k]), k


def _back_project(bundle: Path, pixel) -> np.ndarray:
    """The surface point seen at ``pixel``: pycolmap's camera ray, cast on the bundle's OBJ."""
    rec, image = _colmap(bundle)
    camera = rec.cameras[image.camera_id]
    xy = camera.cam_from_img(np.asarray(pixel, float))
    R = image.cam_from_world().rotation.matrix()
    d = R.T @ np.array([xy[0], xy[1], 1.0])
    centre = image.projection_center()
    tris, _ = _read_obj_triangles(bundle / "geometry" / "scene.obj")
    t, _ = _first_hit(tris, centre, d)
    assert np.isfinite(t), f"pixel {pixel} sees nothing"
    return centre + t * d


def _line_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = (b - a) / np.linalg.norm(b - a)
    return float(np.linalg.norm(np.cross(point - a, d)))


def _plane_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    n = np.cross(b - a, c - a)
    return float(abs((point - a) @ n) / np.linalg.norm(n))


# --------------------------------------------------------------------------------------------
# Bundles


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_writes_a_valid_bundle(name: str) -> None:
    scene = render_scene(name, spp=2, max_depth=3, brackets=(name == "small-room"))
    bundle = scene / "bundle"
    manifest = Manifest.model_validate(json.loads((bundle / "scene.json").read_text()))
    missing = [rel for _, rel in manifest.referenced_files() if not (bundle / rel).is_file()]
    assert missing == []
    assert (bundle / "cameras" / "points3D.txt").is_file()
    truth = _truth(scene)
    example_keys = {
        "light_position",
        "light_axis",
        "light_rgb_on_axis",
        "cutoff_deg",
        "beam_deg",
        "profile",
        "reflectances",
        "camera_check_px",
        "spp",
        "size",
        "sphere",
    }
    assert example_keys <= set(truth)
    _, groups = _read_obj_triangles(bundle / "geometry" / "scene.obj")
    assert set(groups) == set(truth["reflectances"])
    assert manifest.known_reflectance.polygon in truth["reflectances"]


def test_shipped_demo_bundle_is_valid_and_small() -> None:
    if not (DEMO_BUNDLE / "scene.json").is_file():
        pytest.skip("examples/demo-room/bundle not generated")
    manifest = Manifest.model_validate(json.loads((DEMO_BUNDLE / "scene.json").read_text()))
    missing = [rel for _, rel in manifest.referenced_files() if not (DEMO_BUNDLE / rel).is_file()]
    assert missing == []
    size = sum(p.stat().st_size for p in DEMO_BUNDLE.rglob("*") if p.is_file())
    assert size < 2_000_000
    from relight.pipeline.bundle import open_bundle

    open_bundle(DEMO_BUNDLE, deep=True)  # the project's own file-level checks accept it
    truth = json.loads((DEMO_BUNDLE.parent / "truth.json").read_text())
    assert truth["scene"] == "demo-room"
    assert truth["direct_light_check"]["max_rel_err"] < PROFILE_TOL_REL


def test_brackets_carry_their_exposure_times(small: Path) -> None:
    from relight.core.imageio import exposure_time_from_metadata, read_ldr_u8

    manifest = json.loads((small / "bundle" / "scene.json").read_text())
    exposures = manifest["views"][0]["exposures"]
    times = [e["exposure_time"] for e in exposures]
    assert len(times) == 5 and times == sorted(times)
    means = []
    for e in exposures:
        path = small / "bundle" / e["file"]
        assert exposure_time_from_metadata(path) == pytest.approx(e["exposure_time"], rel=1e-6)
        means.append(read_ldr_u8(path).mean())
    assert np.all(np.diff(means) > 0)  # longer exposure, brighter image


def test_render_scene_caches_by_parameters(small: Path, tmp_path: Path) -> None:
    truth_mtime = (small / "truth.json").stat().st_mtime_ns
    assert render_scene("small-room") == small
    assert (small / "truth.json").stat().st_mtime_ns == truth_mtime
    copy = render_scene("small-room", tmp_path / "copy")
    assert (copy / "bundle" / "scene.json").read_bytes() == (
        small / "bundle" / "scene.json"
    ).read_bytes()


def test_generation_is_deterministic(tmp_path: Path) -> None:
    from relight.core.imageio import read_image

    first = render_scene("small-room", spp=2, max_depth=3)  # the same as the preset test's
    again = generate_scene(
        small_room().replace(spp=2, max_depth=3), tmp_path, with_object=False, second_seed=False
    )
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        if rel.suffix in (".exr", ".png"):
            assert np.array_equal(read_image(first / rel), read_image(again / rel)), rel
        else:
            assert (first / rel).read_bytes() == (again / rel).read_bytes(), rel


# --------------------------------------------------------------------------------------------
# Camera


def test_qvec_round_trip_matches_pycolmap() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = rotation_from_qvec(q)
        ours = qvec_from_rotation(R)
        assert np.allclose(ours, q if q[0] >= 0 else -q, atol=1e-12)
        theirs = pycolmap.Rotation3d(R).quat  # (x, y, z, w)
        assert np.allclose(np.abs(ours @ np.roll(theirs, 1)), 1.0, atol=1e-12)


def test_colmap_camera_reprojects_box_corners_where_mitsuba_puts_them(small: Path) -> None:
    truth = _truth(small)
    rec, image = _colmap(small / "bundle")
    assert image.name == "view0"
    mi = mitsuba_render.select_variant()
    desc = small_room()
    model_sensor = mi.load_dict(
        mitsuba_render.sensor_dict(
            mi, pinhole_model(desc.camera), desc.camera.fov_x_deg, {"type": "independent"}
        )
    )
    w, h = truth["size"]
    fx = truth["camera"]["fx"]
    errors = []
    for box in desc.boxes:
        for corner in box.top_corners():
            pixel = np.asarray(image.project_point(corner))
            assert 0 < pixel[0] < w and 0 < pixel[1] < h
            ray, _ = model_sensor.sample_ray(
                0.0, 0.5, mi.Point2f(float(pixel[0] / w), float(pixel[1] / h)), mi.Point2f(0.5, 0.5)
            )
            o = np.array(ray.o, float).ravel()
            d = np.array(ray.d, float).ravel()
            depth = (corner - o) @ d / np.linalg.norm(d)
            errors.append(_line_distance(corner, o, o + d) / depth * fx)
    assert max(errors) < CORNER_TOL_PX
    # The in-render check over every pixel (Mitsuba's first-hit positions), recorded in truth
    assert truth["camera_check_px"] < 0.01
    assert truth["camera"]["camera_check_pixels"] == w * h


def test_mitsuba_positions_reproject_onto_pixel_centres_with_pycolmap(small: Path) -> None:
    _, image = _colmap(small / "bundle")
    positions = mitsuba_render.render_positions(small_room())
    h, w = positions.shape[:2]
    rng = np.random.default_rng(1)
    for v, u in zip(rng.integers(0, h, 40), rng.integers(0, w, 40), strict=True):
        pixel = np.asarray(image.project_point(positions[v, u]))
        assert np.linalg.norm(pixel - (u + 0.5, v + 0.5)) < 0.01


# --------------------------------------------------------------------------------------------
# Light profile and intensity


def test_spot_profile_matches_direct_light_render(small: Path, asym: Path) -> None:
    for scene in (small, asym):
        check = _truth(scene)["direct_light_check"]
        assert check["max_rel_err"] < PROFILE_TOL_REL
        assert check["floor_pixels"] > 500


def test_true_intensity_closed_form_plain_spot(small: Path) -> None:
    truth = _truth(small)
    axis = np.array(truth["light_axis"])
    rows = np.array(truth["light_frame_rows"])
    I0 = np.array(truth["light_intensity_param"])
    beam, cutoff = np.radians(truth["beam_deg"]), np.radians(truth["cutoff_deg"])

    def at(theta: float) -> np.ndarray:
        return true_intensity(truth, np.cos(theta) * axis + np.sin(theta) * rows[0])

    assert np.allclose(true_intensity(truth, 3.0 * axis), I0)
    assert np.allclose(at(0.999 * beam), I0)
    assert np.allclose(at((beam + cutoff) / 2), 0.5 * I0)
    assert np.allclose(at(1.001 * cutoff), 0.0)
    assert true_intensity(truth, np.stack([axis, -axis])).shape == (2, 3)


def test_true_intensity_of_textured_spot_against_mitsuba(asym: Path) -> None:
    """Invert a direct-light Mitsuba render of the floor, I = L π r² / (ρ cos θ), and compare
    with true_intensity() read from truth.json; and the luminaire is really asymmetric."""
    truth = _truth(asym)
    desc = asym_room()
    mi = mitsuba_render.select_variant()
    scene = mi.load_dict(
        mitsuba_render.scene_dict(
            mi,
            desc,
            integrator={"type": "path", "max_depth": 2},
            sampler={"type": "stratified", "sample_count": 1, "jitter": False},
        )
    )
    image = np.array(mi.render(scene, spp=1), dtype=float)[..., :3]
    h, w = image.shape[:2]
    light = np.array(truth["light_position"])
    rho = np.array(truth["reflectances"]["floor"])
    pixels = [(u, v) for v in range(int(0.55 * h), h - 2, 9) for u in range(3, w - 3, 13)]
    compared = 0
    for u, v in pixels:
        point = _back_project(asym / "bundle", (u + 0.5, v + 0.5))
        if abs(point[2]) > 1e-6:
            continue  # not the floor
        to_light = light - point
        r = np.linalg.norm(to_light)
        expected = true_intensity(truth, -to_light)
        if expected.min() < 0.05 * np.max(truth["light_intensity_param"]):
            continue  # outside the cone, or in a box's shadow region near the cone's edge
        implied = image[v, u] * np.pi * r**2 / (rho * (to_light[2] / r))
        if implied.min() <= 0.0:
            continue  # in a shadow
        assert np.allclose(implied, expected, rtol=PROFILE_TOL_REL), (u, v)
        compared += 1
    assert compared > 30
    rows = np.array(truth["light_frame_rows"])
    tilt = np.radians(25.0)
    plus = true_intensity(truth, np.cos(tilt) * rows[2] + np.sin(tilt) * rows[0])
    minus = true_intensity(truth, np.cos(tilt) * rows[2] - np.sin(tilt) * rows[0])
    assert plus.sum() > 1.2 * minus.sum()


# --------------------------------------------------------------------------------------------
# Shadow annotations


def test_shadow_lines_and_planes_pass_through_the_light(small: Path) -> None:
    truth = _truth(small)
    bundle = small / "bundle"
    light = np.array(truth["light_position"])
    clean = truth["annotations"]
    manifest = json.loads((bundle / "scene.json").read_text())["light"]
    assert len(clean["shadow_lines"]) >= 2 and len(clean["shadow_planes"]) >= 1
    for line, noisy in zip(clean["shadow_lines"], manifest["shadow_lines"], strict=True):
        vertex = np.array(line["vertex"])
        shadow = _back_project(bundle, line["shadow_pixel"])
        assert _line_distance(light, vertex, shadow) < LINE_TOL_M
        noisy_shadow = _back_project(bundle, noisy["shadow_pixel"])
        assert _line_distance(light, vertex, noisy_shadow) < NOISY_LINE_TOL_M
        offset = np.subtract(noisy["shadow_pixel"], line["shadow_pixel"])
        assert 0 < np.abs(offset).max() < 5 * truth["annotations"]["noise_px"]
    for plane in clean["shadow_planes"]:
        a, b = (np.array(p) for p in plane["edge"])
        s0, s1 = (_back_project(bundle, p) for p in plane["shadow_pixels"])
        assert _plane_distance(light, a, b, s0) < LINE_TOL_M
        assert _plane_distance(s1, a, b, s0) < LINE_TOL_M


def test_shadow_pixels_sit_on_shadow_boundaries_in_the_render(small: Path) -> None:
    """In a direct-light-only Mitsuba render, each clean shadow pixel has both shadowed (zero
    direct light) and lit pixels within 2 px."""
    truth = _truth(small)
    mi = mitsuba_render.select_variant()
    scene = mi.load_dict(
        mitsuba_render.scene_dict(
            mi,
            small_room(),
            integrator={"type": "path", "max_depth": 2},
            sampler={"type": "stratified", "sample_count": 1, "jitter": False},
        )
    )
    lum = np.array(mi.render(scene, spp=1), dtype=float)[..., :3].sum(-1)
    pixels = [line["shadow_pixel"] for line in truth["annotations"]["shadow_lines"]]
    pixels += [p for plane in truth["annotations"]["shadow_planes"] for p in plane["shadow_pixels"]]
    lit = np.percentile(lum[lum > 0], 10)
    for u, v in pixels:
        window = lum[int(v) - 2 : int(v) + 3, int(u) - 2 : int(u) + 3]
        assert window.min() == 0.0 and window.max() > lit, (u, v)


def test_annotations_are_deterministic_for_a_seed() -> None:
    desc = small_room()
    first = shadow_annotations(desc, np.random.default_rng(3))
    again = shadow_annotations(desc, np.random.default_rng(3))
    other = shadow_annotations(desc, np.random.default_rng(4))
    assert first == again
    assert first["shadow_lines"] != other["shadow_lines"]
    assert first["clean"] == other["clean"]


# --------------------------------------------------------------------------------------------
# Building blocks


def test_icosphere_is_closed_and_outward() -> None:
    vertices, faces = icosphere(0.3, 2)
    assert vertices.shape == (162, 3) and faces.shape == (320, 3)
    assert np.allclose(np.linalg.norm(vertices, axis=1), 0.3)
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("tk,tk->t", normals, tri.mean(axis=1)) > 0)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # every edge shared by exactly two faces


def test_camera_response_is_monotone_and_clips() -> None:
    x = np.linspace(0, 2, 2001)
    g = camera_response(x)
    assert g[0] == 0.0 and np.all(np.diff(g[x <= 1]) > 0) and np.all(g[x >= 1] == 1.0)


def test_bad_descriptions_are_rejected() -> None:
    with pytest.raises(SceneDescriptionError, match="parallelogram"):
        Quad("bent", ((0, 0, 0), (1, 0, 0), (1, 1, 0.5), (0, 1, 0)), (0.5, 0.5, 0.5))
    with pytest.raises(SceneDescriptionError, match="albedo"):
        Quad("white", ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)), (1.0, 0.5, 0.5))
    with pytest.raises(SceneDescriptionError, match="beam_deg"):
        SpotLight((0, 0, 2), (0, 0, 0), (1, 1, 1), cutoff_deg=30, beam_deg=40)
    with pytest.raises(SceneDescriptionError, match="known_reflectance"):
        preset("small-room").replace(known_reflectance="window")
    with pytest.raises(ValueError, match="unknown preset"):
        preset("no-such-room")
