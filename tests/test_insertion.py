"""Tests of object insertion (relight.insertion: differential rendering, the Pixel Data Array,
shadow rays, anti-aliasing, and the ``pixel_data`` and ``insert_objects`` stages).

The main test inserts the example room's sphere with the room's TRUE light (truth.json: a
Mitsuba spot) and TRUE reflectances and compares the composite with Mitsuba's own render of
the room with the sphere in it (``truth_with_object.exr``); Mitsuba's noise floor is the
difference of two renders of the photo with different seeds.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage as ndi
import trimesh

import relight.insertion.shadow_segments as shadow_segments_module
from relight.core.artifacts.pixel_data import load_pixel_data, save_pixel_data
from relight.core.cameras import ViewCamera, load_cameras
from relight.core.goniometric import Goniometric
from relight.core.imageio import read_image
from relight.core.light import Isotropic, Light
from relight.core.mesh_io import PolygonMesh, load_polygon_mesh
from relight.core.sampling import LightSampler, stratified_triangle_points
from relight.insertion.antialias import SubpixelHits, resolve
from relight.insertion.differential import insert_objects
from relight.insertion.direct_visibility import direct_visibility
from relight.insertion.indirect_change import SceneRadiosity
from relight.insertion.inserted_object import InsertedObject, InsertionError, build_instances
from relight.insertion.pixel_data_array import pixel_data_from_render
from relight.insertion.request import InsertionSettings
from relight.insertion.shadow_rays import direct_change
from relight.insertion.shadow_segments import light_points, light_sample_index
from relight.transport.direct_light import direct_irradiance
from relight.transport.form_factor_sampling import form_factors
from relight.transport.indirect import patch_solution
from relight.transport.patch_split import make_patches
from relight.transport.radiosity_solver import solve_radiosity
from relight.transport.raycast import CompositeCaster, RayCaster
from relight.transport.render_view import render_view

PATCH_SIZE_M = 1.0  # coarse patches keep the fixture fast; the gathers carry the detail
RAY_OFFSET_M = 1e-4
NOISE_FACTOR = 3.0  # the issue: MAE on changed pixels <= 3x Mitsuba's noise floor
OBJECT_REL_TOL = 0.10  # the issue: the object's own pixels within 10%
OTHER_REL_TOL = 0.002  # the issue: every other pixel equal to the photo within 0.2%
BLUR_PX = 7  # box blur that lifts a real change above Mitsuba's per-pixel noise
SIGNIFICANT_SIGMA = 5.0  # a blurred change this many noise sigmas is a real change
EXACT_TOL = 1e-12  # float64 round-off of two ways to compute the same sum
SPOT_BOX_TOL = 1e-3  # the spot's relative change across its 2 cm box (its profile is flat there)


def true_light(truth: dict):
    """The Mitsuba spot of truth.json as a goniometric: full intensity inside beam_deg of the
    axis, falling linearly in angle to 0 at cutoff_deg; returns (Goniometric, frame)."""
    axis = np.asarray(truth["light_axis"], np.float64)
    z = -axis / np.linalg.norm(axis)  # the luminaire's nadir (gamma = 0) is the beam axis
    x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    frame = np.stack([x, np.cross(z, x), z])
    beam, cutoff = truth["beam_deg"], truth["cutoff_deg"]
    gamma = np.unique(np.concatenate([np.linspace(0.0, 180.0, 181), [beam, cutoff]]))
    profile = np.clip((cutoff - gamma) / (cutoff - beam), 0.0, 1.0)
    rgb = profile[:, None, None] * np.asarray(truth["light_rgb_on_axis"])[None, None, :]
    return Goniometric.from_table(gamma, [0.0], rgb), frame


@dataclasses.dataclass(frozen=True)
class ExampleRoom:
    """The example room's model with its TRUE light and reflectances (truth.json), and the
    bundle's sphere to insert; ``bench/insert.py`` reads it too."""

    bundle: Path
    truth: dict
    manifest: dict
    camera: ViewCamera
    mesh: PolygonMesh
    scene: RayCaster
    light: Light
    """The true light (position, the bundle's extent, goniometric and frame; no sampler)."""
    rho_poly: np.ndarray
    """True reflectance (n_polygons, 3) of every polygon."""
    sphere: InsertedObject


def load_example_room(root: Path) -> ExampleRoom:
    """The model of ``../shared/data/scenes/example-room`` (its ``bundle/`` and ``truth.json``)."""
    bundle = root / "bundle"
    truth = json.loads((root / "truth.json").read_text())
    manifest = json.loads((bundle / "scene.json").read_text())
    mesh = load_polygon_mesh(bundle / "geometry" / "scene.obj")
    gonio, frame = true_light(truth)
    spec = manifest["render"]["objects"][0]
    sphere = trimesh.load(bundle / spec["mesh"], force="mesh")
    return ExampleRoom(
        bundle=bundle,
        truth=truth,
        manifest=manifest,
        camera=load_cameras(bundle / "cameras")["view0"],
        mesh=mesh,
        scene=RayCaster(mesh.vertices, mesh.faces),
        light=Light.make(truth["light_position"], manifest["light"]["extent"], gonio, frame),
        rho_poly=np.array([truth["reflectances"][n] for n in mesh.polygon_names]),
        sphere=InsertedObject(
            np.asarray(sphere.vertices),
            np.asarray(sphere.faces),
            np.asarray(spec["albedo"]),
            np.asarray(spec["transform"]),
            "sphere",
        ),
    )


def room_radiosity(
    room: ExampleRoom, light: Light, patch_size_m: float, rng: np.random.Generator
) -> SceneRadiosity:
    """The room's radiosity solution (patches of ``patch_size_m``, their form factors and
    direct light, B), as an insertion reads it from the cache."""
    patches = make_patches(room.mesh, patch_size_m)
    tri = patches.vertices[patches.triangles]
    F = form_factors(
        tri, RayCaster(patches.vertices, patches.triangles), rng=rng, normals=patches.normals
    ).F
    x = stratified_triangle_points(tri, 2, rng)
    E = (
        direct_irradiance(
            x.reshape(-1, 3),
            np.repeat(patches.normals, 4, axis=0),
            light.intensity_world,
            light.sampler,
            room.scene,
            8,
        )
        .E.reshape(len(patches), 4, 3)
        .mean(axis=1)
    )
    rho = room.rho_poly[patches.polygon]
    B = solve_radiosity(F, rho, E).B
    return SceneRadiosity(patch_solution(patches, B, F, rho), F, E)


@pytest.fixture(scope="module")
def room(example_room):
    """The example room's model with the true light and reflectances, its Pixel Data Array
    and cached radiosity solution, and the sphere to insert."""
    model = load_example_room(example_room)
    cam, mesh, scene, rho_poly = model.camera, model.mesh, model.scene, model.rho_poly
    rng = np.random.default_rng(0)
    light = model.light.with_sampler(256, rng)
    radiosity = room_radiosity(model, light, PATCH_SIZE_M, rng)

    # The Pixel Data Array from the forward renderer
    render = render_view(
        cam,
        mesh,
        scene,
        rho_poly,
        model.light,
        radiosity.solution,
        rng=rng,
        shadow_rays=4,
        indirect="vertex",
        ray_offset_m=RAY_OFFSET_M,
    )
    pixel_data = pixel_data_from_render(
        render, model.light, shadow_rays=4, ray_offset_m=RAY_OFFSET_M, scene=scene
    )
    return {
        "camera": cam,
        "mesh": mesh,
        "scene": scene,
        "light": light,
        "rho_poly": rho_poly,
        "radiosity": radiosity,
        "pixel_data": pixel_data,
        "object": model.sphere,
        "photo": read_image(model.bundle / "photos" / "view0.exr").astype(np.float64),
        "truth": read_image(example_room / "truth_with_object.exr").astype(np.float64),
        "second": read_image(example_room / "truth_photo_second_seed.exr").astype(np.float64),
    }


def insert(room, objects, indirect=True, **settings):
    return insert_objects(
        room["pixel_data"],
        room["photo"],
        room["camera"],
        room["mesh"],
        room["scene"],
        room["light"],
        objects,
        room["rho_poly"],
        room["radiosity"] if indirect else None,
        rng=np.random.default_rng(1),
        settings=InsertionSettings(**settings),
    )


def test_composite_matches_mitsuba_with_the_sphere(room):
    res = insert(room, [room["object"]], shadow_rays=16, supersample=3)
    photo, truth, second = room["photo"], room["truth"], room["second"]
    C = res.composite.astype(np.float64)
    on_object = res.object_coverage > 0
    changed = res.changed & ~on_object
    # Pixels the object changes (its shadow, its indirect light): MAE <= 3x the noise floor
    mae = np.abs(C - truth).mean(axis=2)
    floor = np.abs(photo - second).mean(axis=2)
    assert changed.sum() > 2000
    assert mae[changed].mean() <= NOISE_FACTOR * floor[changed].mean()
    shadow = changed & (res.dL.mean(axis=2) < -0.2 * photo.mean(axis=2))
    assert shadow.sum() > 300  # the sphere's shadow is in the view ...
    assert mae[shadow].mean() <= NOISE_FACTOR * floor[shadow].mean()  # ... and right
    # The object's own pixels within 10%
    full = res.object_coverage == 1
    assert full.sum() > 1000
    rel = np.abs(C - truth).sum(axis=2) / truth.sum(axis=2)
    assert rel[full].mean() <= OBJECT_REL_TOL
    assert rel[on_object].mean() <= OBJECT_REL_TOL
    # Every other pixel is the photo
    other = ~res.changed
    assert other.sum() > 1000
    assert (np.abs(C - photo)[other] <= OTHER_REL_TOL * photo[other]).all()
    # ... and no real change was left out: where Mitsuba's blurred change stands out of its
    # noise, the composite changed the pixel
    blur = lambda a: ndi.uniform_filter(a.mean(axis=2), BLUR_PX)  # noqa: E731
    sigma = blur(second - photo).std()
    significant = np.abs(blur(truth - photo)) > SIGNIFICANT_SIGMA * sigma
    assert significant.sum() > 1000
    assert (significant & ~res.changed).mean() < 0.002
    # The figures the report carries
    f = res.figures
    assert f["pixels_recomputed"] < 0.1 * photo.shape[0] * photo.shape[1]
    assert f["supersample"] == 3 and f["shadow_rays"] > 0 and f["shaft_tests"] > 0
    assert 0 < f["error_estimate"]["mean_stderr"] < floor[changed].mean()


@pytest.mark.parametrize("uniform", [True, False])
def test_direct_change_is_the_difference_of_two_direct_renders(room, uniform):
    """dE of the fused object-first pass equals E(scene + object) - E(scene) with the same
    light samples: exactly for a light of uniform intensity, to the intensity's change over
    the 2 cm light box for the spot (dE takes it toward the box's centre); and dE is exactly
    0 where the object blocks nothing."""
    pd, scene = room["pixel_data"], room["scene"]
    light = room["light"]
    if uniform:
        light = dataclasses.replace(light, goniometric=Isotropic((9.0, 10.0, 11.0)))
    idx = np.flatnonzero(np.asarray(pd.valid).ravel())[::7]
    x = np.asarray(pd.point).reshape(-1, 3)[idx]
    n = np.asarray(pd.normal, np.float64).reshape(-1, 3)[idx]
    inst = build_instances([room["object"]])
    d = direct_change(x, n, idx, 16, light, inst, scene, RAY_OFFSET_M)
    both = CompositeCaster(scene, inst)
    kw = dict(pixel_index=idx, ray_offset_m=RAY_OFFSET_M)
    E_with = direct_irradiance(x, n, light.intensity_world, light.sampler, both, 16, **kw).E
    E_without = direct_irradiance(x, n, light.intensity_world, light.sampler, scene, 16, **kw).E
    assert d.changed.sum() > 50
    tol = EXACT_TOL if uniform else SPOT_BOX_TOL * np.abs(E_without).max()
    np.testing.assert_allclose(d.dE, E_with - E_without, rtol=0, atol=tol)
    assert (d.dE[~d.changed] == 0).all() and (d.stderr[~d.changed] == 0).all()
    assert d.object_rays == idx.size * 16 and d.scene_rays < d.object_rays / 10


def test_scene_free_pixels_change_nothing_on_random_placements(room):
    """Skipping the scene rays of the Pixel Data Array's scene_free pixels gives exactly the
    direct change of casting them all, on random placements of spheres (small and large,
    shadows on the floor, the box and the walls), at 1 and 4 rays; and it skips most of them.
    """
    pd, scene, light = room["pixel_data"], room["scene"], room["light"]
    free = pd.scene_free_for(scene, RAY_OFFSET_M, light_points(light.sampler))
    assert free is not None and free.mean() > 0.8
    idx = np.flatnonzero(np.asarray(pd.valid).ravel())
    x = np.asarray(pd.point).reshape(-1, 3)[idx]
    n = np.asarray(pd.normal, np.float64).reshape(-1, 3)[idx]
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    rng = np.random.default_rng(11)
    skipped = cast = 0
    for _ in range(6):
        t = rng.uniform(0.2, 0.8)
        centre = light.sampler.position + t * (
            rng.uniform([0.3, 0.3, 0.0], [3.3, 3.9, 0.6]) - light.sampler.position
        )
        m = np.diag([*[rng.uniform(0.05, 0.5)] * 3, 1.0])
        m[:3, 3] = centre
        obj = InsertedObject(sphere.vertices, sphere.faces, np.full(3, 0.5), m, "ball")
        inst = build_instances([obj])
        for rays in (1, 4):
            full = direct_change(x, n, idx, rays, light, inst, scene, RAY_OFFSET_M)
            fast = direct_change(x, n, idx, rays, light, inst, scene, RAY_OFFSET_M, free[idx])
            for name in ("dE", "stderr", "changed", "n_samples"):
                np.testing.assert_array_equal(getattr(fast, name), getattr(full, name))
            assert fast.object_rays == full.object_rays
            skipped += full.scene_rays - fast.scene_rays
            cast += full.scene_rays
    assert skipped > 0.8 * cast > 0
    # Another scene, offset or light box: nothing is skipped
    other = RayCaster(scene.vertices + [0.0, 0.0, 1e-3], scene.faces)
    assert pd.scene_free_for(other, RAY_OFFSET_M, light_points(light.sampler)) is None
    assert pd.scene_free_for(scene, 2 * RAY_OFFSET_M, light_points(light.sampler)) is None
    assert pd.scene_free_for(scene, RAY_OFFSET_M, light.sampler.position + [0.0, 0.0, 0.1]) is None


def _reference_sample_points(sampler: LightSampler, n: int, keys: np.ndarray) -> np.ndarray:
    """The sampler's hash written out plainly (SplitMix64 of (key, level, cell) picks the
    finest cell under each cell, its SplitMix64 the point in it): (N, n, 3) world metres."""
    mask = np.uint64(0xFFFFFFFFFFFFFFFF)

    def mix(z):
        z = (z + np.uint64(0x9E3779B97F4A7C15)) & mask
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & mask
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & mask
        return z ^ (z >> np.uint64(31))

    level, cell = sampler._cut(n)
    span = np.left_shift(1, sampler.levels - level)
    key = (keys.astype(np.uint64)[:, None] * np.uint64(0x100000001B3)) ^ (
        (level.astype(np.uint64) << np.uint64(40)) | cell.astype(np.uint64)
    )[None, :]
    h = mix(key & mask)
    leaf = cell * span + (h % span.astype(np.uint64)).astype(np.int64)
    which = (mix(h) % np.uint64(sampler.points_per_cell)).astype(np.int64)
    return sampler.points[leaf, which]


@pytest.mark.parametrize("levels, per_cell", [(8, 8), (5, 3), (0, 1)])
def test_light_sample_index_names_the_samplers_points(levels, per_cell):
    """The flat indices the shadow-ray passes gather from are the points of the sampler's
    hash written out plainly, for power-of-two and other sample counts, points per cell, and
    the large keys of sub-pixels; a point light's only point is its position."""
    rng = np.random.default_rng(4)
    sampler = LightSampler(
        np.array([1.0, 2.0, 2.5]), np.array([0.1, 0.06, 0.02]), levels, per_cell, rng
    )
    keys = np.concatenate([rng.integers(0, 10**6, 500), (1 << 46) + rng.integers(0, 10**6, 50)])
    for n in sorted({1, 3, 16, 37, sampler.max_samples} & set(range(1, sampler.max_samples + 1))):
        index = light_sample_index(sampler, n, keys)
        assert index.shape == (keys.size, n)
        expected = _reference_sample_points(sampler, n, keys)
        np.testing.assert_array_equal(sampler.points.reshape(-1, 3)[index], expected)
        np.testing.assert_array_equal(sampler.samples(n, keys), expected)
    point = LightSampler(np.array([1.0, 2.0, 2.5]), None, 4, 2, rng)
    assert (light_sample_index(point, 1, keys) == 0).all()


def test_direct_visibility_casts_segments_as_the_caster_would(room):
    """The fused segment casts (scene, then each object in its frame) see what the
    caster's own ``occluded`` sees: the same visibility from a wrapper that only has it."""
    pd, light = room["pixel_data"], room["light"]
    idx = np.flatnonzero(np.asarray(pd.valid).ravel())[::11]
    x = np.asarray(pd.point).reshape(-1, 3)[idx]
    n = np.asarray(pd.normal, np.float64).reshape(-1, 3)[idx]
    both = CompositeCaster(room["scene"], build_instances([room["object"]]))

    class OnlyOccluded:
        def occluded(self, *args):
            return both.occluded(*args)

    fused = direct_visibility(x, n, idx, 8, light, both, RAY_OFFSET_M)
    plain = direct_visibility(x, n, idx, 8, light, OnlyOccluded(), RAY_OFFSET_M)
    assert fused[2] == plain[2] > 0
    assert (fused[0] < direct_visibility(x, n, idx, 8, light, room["scene"], RAY_OFFSET_M)[0]).any()
    np.testing.assert_allclose(fused[0], plain[0], rtol=0, atol=EXACT_TOL)
    np.testing.assert_allclose(fused[1], plain[1], rtol=0, atol=EXACT_TOL)


def test_direct_change_from_a_thread_of_its_own_pool(room):
    """Called from a thread of the pool its chunks run on, direct_change runs them there
    (it does not wait on the pool it occupies) and gives the same change."""
    pd, light = room["pixel_data"], room["light"]
    idx = np.flatnonzero(np.asarray(pd.valid).ravel())[::3]
    x = np.asarray(pd.point).reshape(-1, 3)[idx]
    n = np.asarray(pd.normal, np.float64).reshape(-1, 3)[idx]
    args = (x, n, idx, 16, light, build_instances([room["object"]]), room["scene"], RAY_OFFSET_M)
    jobs = [shadow_segments_module.POOL.submit(direct_change, *args) for _ in range(2)]
    here = direct_change(*args)
    for job in jobs:
        there = job.result(timeout=120)
        np.testing.assert_array_equal(there.dE, here.dE)
        assert there.rays == here.rays
    assert here.changed.sum() > 50


def test_object_out_of_sight_and_light_leaves_the_photo(room):
    """A sphere outside the room (behind the back wall) changes nothing: composite == photo."""
    far = room["object"].moved(
        np.array([[1, 0, 0, 1.8], [0, 1, 0, 6.0], [0, 0, 1, 1.0], [0, 0, 0, 1.0]])
    )
    res = insert(room, [far], supersample=1)
    assert not res.changed.any()
    np.testing.assert_array_equal(res.composite, room["photo"].astype(np.float32))
    assert res.figures["pixels_recomputed"] == 0


def test_adaptive_oracle_spends_rays_on_the_penumbra(room):
    fixed = insert(room, [room["object"]], False, shadow_rays=64, supersample=1)
    adaptive = insert(room, [room["object"]], False, shadow_rays=64, supersample=1, adaptive=True)
    print(
        fixed.figures["shadow_rays"],
        adaptive.figures["shadow_rays"],
        adaptive.figures["shadow_rays_per_pixel"],
    )
    assert adaptive.figures["shadow_rays"] < 0.5 * fixed.figures["shadow_rays"]
    assert adaptive.figures["shadow_rays_per_pixel"] < 64
    # Same picture up to the noise of the estimates
    diff = np.abs(adaptive.composite - fixed.composite).mean(axis=2)
    assert diff[fixed.changed].mean() < 0.5 * np.abs(room["photo"] - room["second"]).mean()


def test_pixel_data_round_trip_is_memory_mapped(room, tmp_path):
    pd = room["pixel_data"]
    save_pixel_data(pd, tmp_path / "pd")
    back = load_pixel_data(tmp_path / "pd")
    assert isinstance(back.point, np.memmap) and not back.point.flags.writeable
    for name, arr in pd.arrays.items():
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), arr)
    assert back.hierarchy.levels == pd.hierarchy.levels
    assert back.bytes_per_pixel == pytest.approx(pd.bytes_per_pixel)
    assert back.scene_digest == pd.scene_digest != ""
    for lo_a, lo_b in zip(pd.hierarchy.level_min, back.hierarchy.level_min, strict=True):
        np.testing.assert_array_equal(lo_a, lo_b)


@dataclasses.dataclass(frozen=True)
class Scaled:
    """Another light's goniometric times a factor."""

    base: object
    factor: float

    def intensity_world(self, dir_in_world, luminaire_from_world):
        return self.factor * self.base.intensity_world(dir_in_world, luminaire_from_world)


def test_kept_light_intensity_serves_only_its_light(room):
    """The Pixel Data Array's intensity toward each pixel is used by an update with the same
    light (the composite then agrees with computing it to float32 round-off) and refused for
    a light of another goniometric or position, or when it was not kept."""
    pd, light = room["pixel_data"], room["light"]
    cand = np.flatnonzero(np.asarray(pd.valid).reshape(-1))[::97]
    kept = pd.light_intensity_for(light, cand)
    want = light.intensity_toward(np.asarray(pd.point).reshape(-1, 3)[cand])
    assert kept is not None and kept.dtype == np.float32
    np.testing.assert_allclose(kept, want, rtol=1e-6, atol=1e-9 * np.abs(want).max())
    brighter = dataclasses.replace(light, goniometric=Scaled(light.goniometric, 1.5))
    assert pd.light_intensity_for(brighter, cand) is None
    moved = Light.make(
        light.position_in_world + [0.0, 0.0, 0.01],
        light.extent_m,
        light.goniometric,
        light.luminaire_from_world,
    ).with_sampler(16, np.random.default_rng(0))
    assert pd.light_intensity_for(moved, cand) is None
    without = dataclasses.replace(
        pd, arrays={k: v for k, v in pd.arrays.items() if k != "light_intensity"}
    )
    assert without.light_intensity_for(light, cand) is None
    # The update with the kept intensity, with it refused, and without it
    runs = [
        insert(dict(room, pixel_data=p, light=lt), [room["object"]], indirect=False, supersample=1)
        for p, lt in ((pd, light), (without, light), (pd, brighter))
    ]
    assert runs[0].figures["pixels_changed"] > 100
    np.testing.assert_array_equal(runs[0].changed, runs[1].changed)
    np.testing.assert_allclose(runs[0].composite, runs[1].composite, rtol=1e-6, atol=1e-7)
    # The brighter light's refused intensity is computed: a deeper shadow, same pixels
    ch = runs[0].changed
    np.testing.assert_allclose(runs[2].dL[ch], 1.5 * runs[1].dL[ch], rtol=1e-5, atol=1e-7)


def test_resolve_averages_sub_pixels():
    """Two pixels of 2 x 2 sub-pixels: real, virtual and empty ones (closed form)."""
    geom = np.array([[0, 0, 1, -1], [1, 1, 1, 1]])
    z = np.zeros((2, 4))
    hits = SubpixelHits(
        np.array([0, 1]),
        2,
        geom,
        z.astype(np.int64),
        z,
        z,
        np.zeros((2, 4, 3)),
        np.zeros((2, 4, 3)),
    )
    photo = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    dL = np.full((2, 4, 3), -0.5)
    Lv = np.full((2, 4, 3), 3.0)
    c, se, cov = resolve(hits, photo, dL, Lv)
    np.testing.assert_allclose(c[0], (0.5 + 0.5 + 3.0 + 1.0) / 4)
    np.testing.assert_allclose(c[1], 3.0)
    np.testing.assert_allclose(cov, [0.25, 1.0])
    assert (se == 0).all()


def test_bad_objects_raise():
    v = np.eye(3)
    f = np.array([[0, 1, 2]])
    with pytest.raises(InsertionError, match="albedo"):
        InsertedObject(v, f, np.array([0.5, 1.2, 0.5]), np.eye(4))
    with pytest.raises(InsertionError, match="singular"):
        InsertedObject(v, f, np.full(3, 0.5), np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(InsertionError, match="face indices"):
        InsertedObject(v, np.array([[0, 1, 3]]), np.full(3, 0.5), np.eye(4))


def test_inside_out_mesh_is_turned_outward():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    obj = InsertedObject(sphere.vertices, sphere.faces[:, ::-1], np.full(3, 0.5), np.eye(4))
    tri = obj.world_triangles
    outward = np.einsum(
        "ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), tri.mean(axis=1)
    )
    assert (outward > 0).all()
    assert math.isclose(obj.moved(np.eye(4)).world_vertices.sum(), obj.world_vertices.sum())


def test_stage_bodies_write_the_render(room, example_room, tmp_path):
    """``pixel_data`` then ``insert_objects`` on artifacts in the formats the upstream stages
    write: the exported render is the library's composite (same seed, same settings)."""
    import relight.insertion.insert_objects  # noqa: F401 (registers the stage)
    import relight.insertion.pixel_data  # noqa: F401 (registers the stage)
    from relight.core.artifacts.patches import save_patches
    from relight.core.artifacts.radiosity import save_radiosity
    from relight.core.mesh_io import write_polygon_ply
    from relight.pipeline.stage import StageContext, registered_stages
    from relight.transport.forward_solution import ForwardSolution

    bundle = example_room / "bundle"
    truth = json.loads((example_room / "truth.json").read_text())
    rad = room["radiosity"]
    sol = rad.solution
    d = {
        name: tmp_path / name
        for name in (
            "geometry",
            "patches",
            "form_factors",
            "radiosity",
            "light",
            "materials",
            "view",
            "request",
            "pixel_data",
            "render",
        )
    }
    for path in d.values():
        path.mkdir()
    write_polygon_ply(room["mesh"], d["geometry"] / "geometry.ply")
    save_patches(sol.patches, d["patches"])
    np.save(d["form_factors"] / "F.npy", rad.F)
    report = solve_radiosity(rad.F, sol.reflectance, rad.E_direct)
    save_radiosity(
        ForwardSolution(sol, rad.E_direct, 0 * rad.E_direct, report, 0.0), d["radiosity"]
    )
    gonio, frame = true_light(truth)
    np.savez(
        d["light"] / "goniometric.npz",
        gamma_deg=gonio.gamma_deg,
        phi_deg=gonio.phi_deg,
        rgb=gonio.rgb,
        nearest_sample_deg=np.zeros(gonio.rgb.shape[:2]),
        coverage_deg=np.float64(180.0),
        frame=frame,
        position=np.asarray(truth["light_position"]),
        extent=np.full(3, 0.02),
    )
    materials = {n: truth["reflectances"][n] for n in room["mesh"].polygon_names}
    (d["materials"] / "materials.json").write_text(json.dumps({**materials, "uncertain": {}}))
    (d["view"] / "view.json").write_text(json.dumps({"view": "view0"}))
    spec = json.loads((bundle / "scene.json").read_text())["render"]["objects"][0]
    (d["request"] / "objects").mkdir()
    (d["request"] / "objects" / "sphere.obj").write_bytes((bundle / spec["mesh"]).read_bytes())
    request = {
        "view": "view0",
        "objects": [{**spec, "mesh": "objects/sphere.obj"}],
        "shadow_rays": 16,
        "supersample": 1,
    }
    (d["request"] / "request.json").write_text(json.dumps(request))
    common = {
        "cameras": bundle / "cameras",
        "geometry": d["geometry"],
        "patches": d["patches"],
        "radiosity": d["radiosity"],
        "light": d["light"],
        "materials": d["materials"],
    }
    stages_ = registered_stages()
    spec_pd = stages_["pixel_data"]
    ctx = StageContext(
        spec_pd,
        spec_pd.params(shadow_rays=4, block_size=8, indirect="vertex", gather_strata=2, seed=0),
        {**common, "view": d["view"]},
        {"pixel_data": d["pixel_data"]},
    )
    spec_pd.body(ctx)
    assert ctx.figures["bytes_per_pixel"] > 0
    spec_ins = stages_["insert_objects"]
    ctx = StageContext(
        spec_ins,
        spec_ins.params(
            adaptive=False,
            adaptive_min_rays=4,
            oracle_rel_stderr=0.02,
            object_rays=16,
            gather_rays=16,
            change_threshold=3e-3,
            seed=0,
        ),
        {
            **common,
            "request": d["request"],
            "pixel_data": d["pixel_data"],
            "hdr": bundle / "photos",
            "form_factors": d["form_factors"],
        },
        {"render": d["render"]},
    )
    spec_ins.body(ctx)
    out = read_image(d["render"] / "render.exr")
    for key in (
        "seconds",
        "pixels_recomputed",
        "shaft_tests",
        "shadow_rays",
        "supersample",
        "error_estimate",
    ):
        assert key in ctx.figures
    assert (d["render"] / "render.png").is_file()
    # The render is the photo plus the sphere and its shadow
    photo = room["photo"]
    changed = np.abs(out - photo).max(axis=2) > 0
    assert 1000 < changed.sum() < photo.shape[0] * photo.shape[1]
    mae = np.abs(out - room["truth"]).mean(axis=2)[changed].mean()
    assert mae <= NOISE_FACTOR * np.abs(photo - room["second"]).mean(axis=2)[changed].mean()


def test_point_light_and_two_objects(room):
    """A point light (no extent: one shadow ray, no sampling error) and two objects, one of
    them a mirrored, scaled copy: the shadows of both appear, the hierarchy finds them."""
    spot = room["light"]
    light = Light.make(
        spot.position_in_world, None, spot.goniometric, spot.luminaire_from_world
    ).with_sampler(16, np.random.default_rng(0))
    first = room["object"]
    m = np.diag([-0.6, 0.6, 0.6, 1.0])
    m[:3, 3] = [2.9, 1.6, 0.15]
    second = first.moved(m)
    res = insert_objects(
        room["pixel_data"],
        room["photo"],
        room["camera"],
        room["mesh"],
        room["scene"],
        light,
        [first, second],
        room["rho_poly"],
        None,
        rng=np.random.default_rng(1),
        settings=InsertionSettings(shadow_rays=16, supersample=2),
    )
    assert res.figures["shadow_rays_per_pixel"] == 16  # asked; a point light casts one
    # one ray per pixel and object, plus one at the scene where an object blocks it
    assert res.figures["shadow_rays"] <= 3 * res.figures["pixels_recomputed"]
    assert (res.stderr[res.changed & (res.object_coverage == 0)] == 0).all()
    shadow = res.dL.mean(axis=2) < -0.2 * room["photo"].mean(axis=2)
    # Two separate shadows: label the shadow mask's connected regions
    labels, count = ndi.label(shadow)
    sizes = np.bincount(labels.ravel())[1:]
    assert (sizes > 50).sum() >= 2
    assert set(np.unique(np.round(res.object_coverage[res.object_coverage > 0] * 4))) <= {
        1,
        2,
        3,
        4,
    }
