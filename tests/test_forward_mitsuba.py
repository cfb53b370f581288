"""The forward render agrees with an independent renderer (issue 3, first "Done when").

Scenes rendered by Mitsuba 3 (path tracing, 24 bounces, a ``spot`` light whose profile,
intensity and position are in ``truth.json``) are rendered here from their bundle with the true
light and reflectances: patches, form factors, the patch-averaged direct light, the radiosity
solve and the view render of the shared modules, nothing fitted to the scene. Compared with
Mitsuba's photo (:func:`relight.transport.image_errors.image_errors`; relative error
|a - b| / max(b, floor) over values above 1% of the photo's 99th percentile):

- per pixel: within ``PIXEL_FACTOR`` x Mitsuba's own noise floor, the same measure between the
  photo and a render of it with another seed;
- 8 x 8-pixel block means: within ``BLOCK_TOL`` on average, ``LIT_FLOOR_TOL`` on the blocks of
  the directly lit floor.

Mitsuba's spot is a point light, so the light's box is not used here (extent 0). Scenes: the
shared ``example-room`` and the project's own ``examples/demo-room`` (made by
``examples.mitsuba_scene``; its per-pixel check needs ``truth_photo_second_seed.exr`` and is
reported without a bound when that file is absent).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from relight.core.cameras import load_cameras
from relight.core.imageio import read_image
from relight.core.light import Light
from relight.core.mesh_io import load_polygon_mesh
from relight.transport.form_factor_sampling import form_factors
from relight.transport.forward_solution import reflectance_per_patch, solve_forward
from relight.transport.image_errors import image_errors
from relight.transport.patch_split import make_patches
from relight.transport.raycast import RayCaster
from relight.transport.render_view import render_view

PIXEL_FACTOR = 1.3  # per-pixel error / Mitsuba's noise floor (issue 3)
BLOCK_TOL = 0.01  # mean relative error of 8x8 block means (issue 3)
LIT_FLOOR_TOL = 0.005  # the same on the directly lit floor (issue 3)
BLOCK = 8
PATCH_SIZE_M = 0.5  # patches of the radiosity solution (coarse: final gathering hides it)
SAMPLES_NEAR = 16  # form-factor points per near pair (module default 64: the same errors here)
SUPERSAMPLE = 2
SEED = 0

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_ROOM = REPO_ROOT / "examples" / "demo-room"


def spot_intensity(truth: dict):
    """I(w) of Mitsuba's spot from a truth.json: full inside ``beam_deg`` of the axis, linear
    in angle to 0 at ``cutoff_deg``, times ``light_rgb_on_axis`` (a projected texture, when
    the truth has one, through :func:`examples.spot_profile.true_intensity`)."""
    if truth.get("light_texture") is not None:
        from examples.spot_profile import true_intensity

        return lambda d: true_intensity(truth, d)
    axis = np.asarray(truth["light_axis"], float)
    axis /= np.linalg.norm(axis)
    rgb = np.asarray(truth["light_rgb_on_axis"], float)
    beam, cutoff = np.radians(truth["beam_deg"]), np.radians(truth["cutoff_deg"])

    def intensity(d: np.ndarray) -> np.ndarray:
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        theta = np.arccos(np.clip(d @ axis, -1.0, 1.0))
        falloff = np.where(theta <= beam, 1.0, np.clip((cutoff - theta) / (cutoff - beam), 0, 1))
        return falloff[:, None] * rgb

    return intensity


class TrueSpot:
    """The truth's spot as the light's intensity table (world directions; no frame)."""

    def __init__(self, truth: dict) -> None:
        self.intensity = spot_intensity(truth)

    def intensity_world(self, dir_in_world: np.ndarray, luminaire_from_world) -> np.ndarray:
        return self.intensity(dir_in_world)


def forward_render(root: Path) -> dict:
    """Render a Mitsuba scene's first view with the true light and reflectances."""
    t0 = time.perf_counter()
    bundle = root / "bundle"
    manifest = json.loads((bundle / "scene.json").read_text())
    truth = json.loads((root / "truth.json").read_text())
    view = manifest["views"][0]
    camera = load_cameras(bundle / manifest["cameras"])[view["name"]]
    mesh = load_polygon_mesh(bundle / manifest["geometry"])
    caster = RayCaster(mesh.vertices, mesh.faces)
    rho = np.array([truth["reflectances"][name] for name in mesh.polygon_names], float)
    light = Light.make(np.asarray(truth["light_position"], float), None, TrueSpot(truth))
    rng = np.random.default_rng(SEED)

    # Radiosity with the shared modules: patches, form factors, direct light, solve
    patches = make_patches(mesh, PATCH_SIZE_M)
    patch_caster = RayCaster(patches.vertices, patches.triangles)
    ff = form_factors(
        patches.vertices[patches.triangles],
        patch_caster,
        rng=rng,
        normals=patches.normals,
        samples_near=SAMPLES_NEAR,
    )
    rho_p = reflectance_per_patch(patches, mesh.polygon_names, rho)
    fs = solve_forward(patches, ff.F, rho_p, light, caster, rng=rng, tol=1e-6)
    sol, ps = fs.report, fs.solution
    t1 = time.perf_counter()

    # The view, by final gathering (the default) and by the paper's vertex interpolation
    render = render_view(
        camera, mesh, caster, rho, light, ps, rng=rng, supersample=SUPERSAMPLE, shadow_rays=1
    )
    vertex = render_view(
        camera,
        mesh,
        caster,
        rho,
        light,
        ps,
        rng=rng,
        supersample=SUPERSAMPLE,
        shadow_rays=1,
        indirect="vertex",
    )
    photo = read_image(bundle / view["hdr"], rgb=True)
    second = root / "truth_photo_second_seed.exr"
    floor_id = mesh.polygon_names.index("floor")
    lit_floor = (
        (render.per_pixel(render.polygon) == floor_id).all(axis=2)
        & (render.per_pixel(render.visibility) > 0.999).all(axis=2)
        & (render.per_pixel(render.E_direct[..., 1]) > 0).all(axis=2)
    )
    out = {
        "name": root.name,
        "render": render,
        "errors": image_errors(
            render.radiance, photo, block=BLOCK, valid=render.covered, mask=lit_floor
        ),
        "vertex_errors": image_errors(
            vertex.radiance, photo, block=BLOCK, valid=vertex.covered, mask=lit_floor
        ),
        "noise": None,
        "patches": len(patches),
        "solve": sol,
        "seconds_radiosity": t1 - t0,
    }
    if second.is_file():
        out["noise"] = image_errors(
            read_image(second, rgb=True), photo, block=BLOCK, mask=lit_floor
        )
    return out


def report(result: dict) -> str:
    e, v, n, r = result["errors"], result["vertex_errors"], result["noise"], result["render"]
    bound = result["solve"].relative_error_bound.max()
    lines = [
        f"{result['name']}: {result['patches']} patches, radiosity "
        f"{result['seconds_radiosity']:.1f} s (error bound {bound:.1e}), view "
        f"{r.seconds['total']:.1f} s [{r.indirect_method}]",
        f"  per-pixel relative error {e.pixel:.4f}"
        + (f" = {e.pixel / n.pixel:.2f} x noise floor {n.pixel:.4f}" if n else " (no floor)"),
        f"  8x8 blocks: mean {e.block:.4f} (signed {e.block_signed:+.4f}, p90 {e.block_p90:.4f}, "
        f"max {e.block_max:.4f}); lit floor {e.masked_block:.4f} over {e.masked_blocks} blocks"
        + (f"; Mitsuba vs itself {n.block:.4f}" if n else ""),
        f"  paper's vertex interpolation: per-pixel {v.pixel:.4f}, blocks {v.block:.4f} "
        f"(max {v.block_max:.4f}), lit floor {v.masked_block:.4f}",
    ]
    return "\n".join(lines)


@pytest.fixture(scope="module")
def example_result(example_room: Path) -> dict:
    return forward_render(example_room)


@pytest.fixture(scope="module")
def demo_result() -> dict:
    if not (DEMO_ROOM / "bundle" / "photos" / "view0.exr").is_file():
        pytest.skip(f"{DEMO_ROOM} has no rendered photo (python -m examples.mitsuba_scene)")
    return forward_render(DEMO_ROOM)


def check(result: dict) -> None:
    print("\n" + report(result))
    e, n = result["errors"], result["noise"]
    assert e.pixels > 0.9 * result["render"].covered.size
    if n is not None:
        assert e.pixel <= PIXEL_FACTOR * n.pixel, report(result)
    assert e.block <= BLOCK_TOL, report(result)
    assert e.masked_blocks > 0
    assert e.masked_block <= LIT_FLOOR_TOL, report(result)


def test_example_room_matches_mitsuba(example_result: dict):
    assert example_result["noise"] is not None
    assert 0.01 < example_result["noise"].pixel < 0.03  # the shared scene's floor, about 1.7%
    check(example_result)


def test_demo_room_matches_mitsuba(demo_result: dict):
    check(demo_result)
