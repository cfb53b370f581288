"""Tests of relight.transport.render_view, indirect and final_gather against closed forms.

- A point light over a large plane: the plane shows exactly L = rho/pi I cos(theta) / r^2 and
  no indirect light (nothing else to see).
- A closed box of uniform albedo rho in a uniform field of irradiance E (a light that gives E
  everywhere): B = rho E / (1 - rho) on every patch, so every pixel shows L = B / pi, with
  form factors and the radiosity solve of the shared modules and with every indirect method.
- Buffers, masks, bad input, determinism.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from relight.core.cameras import ViewCamera
from relight.core.light import Isotropic, Light
from relight.core.mesh_io import PolygonMesh
from relight.transport.direct_light import DirectModel, DirectResult
from relight.transport.final_gather import GatherLight, gather_indirect
from relight.transport.form_factor_sampling import form_factors
from relight.transport.image_errors import ImageCompareError, image_errors
from relight.transport.indirect import IndirectError, PatchSolution, patch_solution
from relight.transport.patch_split import make_patches
from relight.transport.radiosity_solver import solve_radiosity
from relight.transport.raycast import RayCaster
from relight.transport.render_view import render_view
from relight.transport.view_samples import RenderError

PLANE_RTOL = 1e-5  # point light over a plane: float32 hit points only
BOX_RHO = 0.6
BOX_E = 2.0
ROWSUM_ATOL = 5e-3  # closed box: Monte Carlo error of the rows of F (1 exactly)
GATHER_BOX_RTOL = 1e-9  # a uniform field gathers the same B from every direction
RERENDER_NOISE_FACTOR = 2.5  # re-render vs a render of the same scene: noise of both
RERENDER_BLOCK_TOL = 0.02  # the same on 8x8 blocks (a closed box: indirect light everywhere)


def camera_looking_down(height: float, width_px: int = 24, height_px: int = 18, f: float = 20.0):
    """A pinhole camera at (0, 0, height) looking down -z (image x = world +x)."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    center = np.array([0.0, 0.0, height])
    return ViewCamera(
        name="down",
        model="PINHOLE",
        width=width_px,
        height=height_px,
        params=np.array([f, f, width_px / 2, height_px / 2]),
        R_cam_from_world=R,
        t_cam_from_world=-R @ center,
    )


def camera_at(center, forward, up, width_px=20, height_px=16, f=10.0) -> ViewCamera:
    """A pinhole camera at ``center`` looking along ``forward`` (image up ~ ``up``)."""
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return ViewCamera(
        "cam",
        "PINHOLE",
        width_px,
        height_px,
        np.array([f, f, width_px / 2, height_px / 2]),
        R,
        -R @ np.asarray(center, float),
    )


def plane_mesh(half: float = 50.0) -> PolygonMesh:
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    return PolygonMesh(v, np.array([[0, 1, 2], [0, 2, 3]]), np.zeros(2, np.int64), ("plane",))


def box_mesh(size: float = 1.0) -> PolygonMesh:
    """A closed cube [0, size]^3 with every face's normal pointing inwards, one polygon/side."""
    s = size
    quads = {
        "floor": [(0, 0, 0), (0, s, 0), (s, s, 0), (s, 0, 0)],
        "ceiling": [(0, 0, s), (s, 0, s), (s, s, s), (0, s, s)],
        "x0": [(0, 0, 0), (0, 0, s), (0, s, s), (0, s, 0)],
        "x1": [(s, 0, 0), (s, s, 0), (s, s, s), (s, 0, s)],
        "y0": [(0, 0, 0), (s, 0, 0), (s, 0, s), (0, 0, s)],
        "y1": [(0, s, 0), (0, s, s), (s, s, s), (s, s, 0)],
    }
    verts, faces, poly = [], [], []
    for k, corners in enumerate(quads.values()):
        base = len(verts)
        verts += corners
        faces += [(base, base + 2, base + 1), (base, base + 3, base + 2)]
        poly += [k, k]
    mesh = PolygonMesh(
        np.array(verts, float), np.array(faces, np.int64), np.array(poly, np.int64), tuple(quads)
    )
    # Check the orientation: every normal points to the centre
    caster = RayCaster(mesh.vertices, mesh.faces)
    centers = mesh.vertices[mesh.faces].mean(axis=1)
    to_center = np.full(3, s / 2) - centers
    assert (np.einsum("ij,ij->i", caster.face_normals, to_center) > 0).all()
    return mesh


def isotropic(rgb, position, extent=None) -> Light:
    """A light of the same RGB intensity in every direction at ``position`` (box ``extent``)."""
    return Light.make(position, extent, Isotropic(tuple(float(c) for c in rgb)))


class NanIntensity:
    """An intensity table that gives NaN in every direction (a broken light)."""

    def intensity_world(self, dir_in_world, luminaire_from_world):
        return np.full((len(dir_in_world), 3), np.nan)


def uniform_field(E: float) -> DirectModel:
    """A light that gives irradiance E everywhere (no shadows, no error)."""

    def shade(points, normals, n_samples, keys):
        full = np.full((len(points), 3), E)
        return DirectResult(full, full.copy(), np.ones(len(points)), np.zeros_like(full))

    return DirectModel(shade)


# -- point light over a plane ------------------------------------------------------------


def test_point_light_over_plane_is_I_cos_over_r2():
    mesh = plane_mesh()
    caster = RayCaster(mesh.vertices, mesh.faces)
    cam = camera_looking_down(3.0)
    rho = np.array([[0.5, 0.4, 0.3]])
    I0 = np.array([2.0, 3.0, 4.0])
    x_L = np.array([0.3, -0.2, 1.0])
    r = render_view(
        cam,
        mesh,
        caster,
        rho,
        isotropic(I0, x_L),
        None,
        rng=np.random.default_rng(1),
        shadow_rays=4,
    )
    # Closed form at each pixel centre's hit point
    origins, dirs = cam.pixel_rays(cam.pixel_centers(1))
    t = -origins[:, 2] / dirs[:, 2]
    p = origins + t[:, None] * dirs
    to_light = x_L - p
    dist = np.linalg.norm(to_light, axis=1)
    cos = to_light[:, 2] / dist
    expected = (rho[0] / math.pi * I0 * (cos / dist**2)[:, None]).reshape(cam.height, cam.width, 3)
    np.testing.assert_allclose(r.radiance, expected, rtol=PLANE_RTOL)
    assert r.covered.all() and r.hit.all()
    np.testing.assert_allclose(r.visibility, 1.0)
    np.testing.assert_array_equal(r.E_indirect, 0.0)
    np.testing.assert_array_equal(r.polygon, 0)
    np.testing.assert_allclose(r.normal.reshape(-1, 3), [[0, 0, 1]] * (cam.width * cam.height))
    assert r.indirect_method == "none"


def test_plane_gathers_no_indirect_light_and_box_light_is_within_its_error():
    mesh = plane_mesh()
    caster = RayCaster(mesh.vertices, mesh.faces)
    patches = make_patches(mesh, 10.0)
    B = np.full((len(patches), 3), 5.0)  # bright patches that no ray from the plane can see
    sol = PatchSolution(patches, B, np.zeros_like(B), np.full_like(B, 0.5))
    cam = camera_looking_down(3.0)
    rho = np.array([[0.5, 0.5, 0.5]])
    x_L = np.array([0.0, 0.0, 1.0])
    extent = np.array([0.2, 0.2, 0.1])
    r = render_view(
        cam,
        mesh,
        caster,
        rho,
        isotropic([1.0, 1.0, 1.0], x_L, extent),
        sol,
        rng=np.random.default_rng(2),
        shadow_rays=16,
        gather_strata=3,
    )
    np.testing.assert_array_equal(r.E_indirect, 0.0)
    assert r.rays["gather"] == 9 * cam.width * cam.height
    # The box light's mean irradiance is the point's up to second order in extent / r
    origins, dirs = cam.pixel_rays(cam.pixel_centers(1))
    t = -origins[:, 2] / dirs[:, 2]
    p = origins + t[:, None] * dirs
    d = x_L - p
    dist = np.linalg.norm(d, axis=1)
    E_point = (d[:, 2] / dist**3).reshape(cam.height, cam.width)
    E = r.E_direct[..., 0]
    se = r.E_direct_stderr[..., 0]
    assert (se > 0).all()
    z = (E - E_point) / se
    assert np.abs(z).max() < 5.0, f"box light off its point value by {np.abs(z).max():.1f} stderr"


def test_pixels_that_see_nothing_are_zero_and_masked():
    mesh = plane_mesh(half=0.93)  # edges inside pixels, not on their borders
    caster = RayCaster(mesh.vertices, mesh.faces)
    cam = camera_looking_down(1.0, width_px=40, height_px=30, f=10.0)  # sees past the edges
    r = render_view(
        cam,
        mesh,
        caster,
        np.array([[0.5, 0.5, 0.5]]),
        isotropic([1, 1, 1], np.array([0.0, 0.0, 0.5])),
        None,
        rng=np.random.default_rng(0),
        supersample=2,
    )
    assert r.covered.any() and not r.covered.all()
    np.testing.assert_array_equal(r.radiance[~r.covered], 0.0)
    assert (r.radiance[r.covered].sum(axis=1) > 0).all()
    miss = ~r.hit
    for buf in (r.point, r.E_direct, r.E_indirect, r.reflectance):
        np.testing.assert_array_equal(buf[miss], 0.0)
    np.testing.assert_array_equal(r.polygon[miss], -1)
    np.testing.assert_array_equal(r.patch[miss], -1)
    # Partly covered pixels average their sub-pixels (misses count as 0)
    frac = r.per_pixel(r.hit).mean(axis=2)
    partial = (frac > 0) & (frac < 1)
    assert partial.any()


# -- closed box in a uniform field -------------------------------------------------------


@pytest.fixture(scope="module")
def box_solution():
    mesh = box_mesh()
    patches = make_patches(mesh, 0.5)
    tri = patches.vertices[patches.triangles]
    pc = RayCaster(patches.vertices, patches.triangles)
    ff = form_factors(tri, pc, rng=np.random.default_rng(0), normals=patches.normals)
    rho = np.full((len(patches), 3), BOX_RHO)
    sol = solve_radiosity(ff.F, rho, np.full((len(patches), 3), BOX_E), tol=1e-6)
    return mesh, patch_solution(patches, sol.B, ff.F, rho), ff


def box_rtol(ff) -> float:
    """Relative error of B in the closed box from the rows of F: a row sum 1 - e changes B by
    at most rho e / (1 - rho) relative (Neumann series), plus the solver's 1e-6."""
    e = float(np.abs(1.0 - ff.F.sum(axis=1, dtype=np.float64)).max())
    assert e < ROWSUM_ATOL
    return BOX_RHO * e / (1 - BOX_RHO) + 1e-5


def test_closed_box_radiosity_is_rho_E_over_one_minus_rho(box_solution):
    _, sol, ff = box_solution
    B_exact = BOX_RHO * BOX_E / (1 - BOX_RHO)
    np.testing.assert_allclose(sol.B, B_exact, rtol=box_rtol(ff))
    np.testing.assert_allclose(sol.E_indirect, B_exact, rtol=box_rtol(ff))


@pytest.mark.parametrize(
    "method, secondary, interpolation",
    [
        ("gather", "light", "vertex"),
        ("gather", "radiosity", "vertex"),
        ("gather", "radiosity", "constant"),
        ("vertex", "light", "vertex"),
        ("constant", "light", "vertex"),
    ],
)
def test_closed_box_renders_B_over_pi(box_solution, method, secondary, interpolation):
    mesh, sol, ff = box_solution
    caster = RayCaster(mesh.vertices, mesh.faces)
    rho = np.full((len(mesh.polygon_names), 3), BOX_RHO)
    cam = camera_at([0.5, 0.2, 0.45], [0.3, 1.0, 0.1], [0, 0, 1])
    r = render_view(
        cam,
        mesh,
        caster,
        rho,
        uniform_field(BOX_E),
        sol,
        rng=np.random.default_rng(3),
        indirect=method,
        secondary=secondary,
        gather_interpolation=interpolation,
        supersample=2,
    )
    B_exact = BOX_RHO * BOX_E / (1 - BOX_RHO)
    assert r.covered.all()
    np.testing.assert_allclose(r.radiance, B_exact / math.pi, rtol=box_rtol(ff))
    np.testing.assert_allclose(r.E_direct, BOX_E)
    # Every sample found its patch (of the polygon it is on)
    assert (r.patch >= 0).all()
    np.testing.assert_array_equal(sol.patches.polygon[r.patch], r.polygon)


def test_gather_of_a_uniform_radiosity_is_exact_and_its_error_zero(box_solution):
    _, sol, _ = box_solution
    uniform = PatchSolution(
        sol.patches, np.full_like(sol.B, 3.0), np.full_like(sol.B, 3.0), sol.reflectance
    )
    rng = np.random.default_rng(4)
    pts = rng.uniform(0.2, 0.8, (50, 3))
    pts[:, 2] = 0.0  # on the floor, gathering upwards
    nrm = np.tile([0.0, 0.0, 1.0], (50, 1))
    g = gather_indirect(pts, nrm, uniform, rng=rng, strata=4, secondary="radiosity")
    np.testing.assert_allclose(g.E, 3.0, rtol=GATHER_BOX_RTOL)
    np.testing.assert_allclose(g.stderr, 0.0, atol=1e-9)
    np.testing.assert_array_equal(g.rays, 16)


def test_gather_deals_strata_over_valid_points_only(box_solution):
    _, sol, _ = box_solution
    rng = np.random.default_rng(5)
    pts = np.zeros((6, 4, 3)) + [0.5, 0.5, 0.0]
    nrm = np.zeros((6, 4, 3)) + [0.0, 0.0, 1.0]
    valid = np.ones((6, 4), bool)
    valid[0] = False  # a pixel with no hit
    valid[1, 1:] = False  # a pixel with one valid sub-pixel
    light = GatherLight(direct=lambda p, n, r: np.full((len(p), 3), BOX_E))
    g = gather_indirect(pts, nrm, sol, rng=rng, strata=3, valid=valid, light=light)
    np.testing.assert_array_equal(g.rays[0], 0)
    np.testing.assert_array_equal(g.rays[1], [9, 0, 0, 0])
    assert g.rays[2:].sum(axis=1).tolist() == [9] * 4
    assert set(g.rays[2:].ravel().tolist()) <= {2, 3}
    np.testing.assert_array_equal(g.E[~valid], 0.0)


# -- buffers, determinism, bad input -----------------------------------------------------


def test_buffers_reproduce_the_radiance_and_rendering_is_deterministic(box_solution):
    mesh, sol, _ = box_solution
    caster = RayCaster(mesh.vertices, mesh.faces)
    rho = np.array(
        [
            [0.2, 0.4, 0.6],
            [0.5, 0.5, 0.5],
            [0.7, 0.3, 0.1],
            [0.3, 0.3, 0.3],
            [0.6, 0.6, 0.2],
            [0.1, 0.8, 0.4],
        ]
    )
    cam = camera_at([0.2, 0.3, 0.4], [1.0, 1.0, 0.2], [0, 0, 1])
    x_L = np.array([0.5, 0.5, 0.9])
    kw = dict(rng=np.random.default_rng(7), supersample=2, shadow_rays=4, gather_strata=3)
    ext = np.array([0.05, 0.05, 0.02])
    r = render_view(cam, mesh, caster, rho, isotropic([1, 2, 3], x_L, ext), sol, **kw)
    s = 2
    assert r.hit.shape == (cam.height * s, cam.width * s)
    assert r.point.shape == r.E_direct.shape == (cam.height * s, cam.width * s, 3)
    L = r.reflectance / np.pi * (r.E_direct + r.E_indirect)
    np.testing.assert_allclose(r.per_pixel(L).mean(axis=2), r.radiance, rtol=1e-5)
    np.testing.assert_allclose(rho[r.polygon], r.reflectance, rtol=1e-6)
    assert (r.radiance_stderr > 0).all() and np.isfinite(r.radiance_stderr).all()
    again = render_view(
        cam,
        mesh,
        caster,
        rho,
        isotropic([1, 2, 3], x_L, ext),
        sol,
        **{**kw, "rng": np.random.default_rng(7)},
    )
    np.testing.assert_array_equal(again.radiance, r.radiance)
    other = render_view(
        cam,
        mesh,
        caster,
        rho,
        isotropic([1, 2, 3], x_L, ext),
        sol,
        **{**kw, "rng": np.random.default_rng(8)},
    )
    assert not np.array_equal(other.radiance, r.radiance)


def test_bad_input_is_rejected_with_clear_errors(box_solution):
    mesh, sol, _ = box_solution
    caster = RayCaster(mesh.vertices, mesh.faces)
    cam = camera_at([0.5, 0.2, 0.45], [0.3, 1.0, 0.1], [0, 0, 1])
    rho = np.full((6, 3), 0.5)
    args = (isotropic([1, 1, 1], np.array([0.5, 0.5, 0.9])), sol)
    rng = np.random.default_rng(0)
    with pytest.raises(RenderError, match="reflectance_per_polygon must be"):
        render_view(cam, mesh, caster, rho[:5], *args, rng=rng)
    bad = rho.copy()
    bad[2, 1] = 1.5
    with pytest.raises(RenderError, match="'x0'"):
        render_view(cam, mesh, caster, bad, *args, rng=rng)
    other = RayCaster(plane_mesh().vertices, plane_mesh().faces)
    with pytest.raises(RenderError, match="build the caster from this mesh"):
        render_view(cam, mesh, other, rho, *args, rng=rng)
    with pytest.raises(RenderError, match="indirect must be"):
        render_view(cam, mesh, caster, rho, *args, rng=rng, indirect="photon")
    with pytest.raises(RenderError, match=">= 1"):
        render_view(cam, mesh, caster, rho, *args, rng=rng, supersample=0)
    nan_light = Light.make(np.array([0.5, 0.5, 0.9]), None, NanIntensity())
    with pytest.raises(ValueError, match="NaN"):
        render_view(cam, mesh, caster, rho, nan_light, *args[1:], rng=rng)
    B = sol.B.copy()
    B[3, 0] = np.nan
    with pytest.raises(IndirectError, match="patch 3"):
        PatchSolution(sol.patches, B, sol.E_indirect, sol.reflectance)
    with pytest.raises(IndirectError, match="needs a GatherLight"):
        gather_indirect(
            np.zeros((1, 3)) + 0.5, np.array([[0, 0, 1.0]]), sol, rng=rng, secondary="light"
        )


def test_image_errors_measures_relative_error_robustly():
    rng = np.random.default_rng(0)
    ref = rng.uniform(1.0, 2.0, (16, 16, 3))
    img = ref * 1.02
    e = image_errors(img, ref, block=8)
    assert e.pixel == pytest.approx(0.02, rel=1e-9)
    assert e.block == pytest.approx(0.02, rel=1e-9)
    assert e.block_signed == pytest.approx(0.02, rel=1e-9)
    # Values below the floor (1% of the 99th percentile) are not compared
    ref[0, 0] = 1e-6
    img[0, 0] = 1.0
    assert image_errors(img, ref).pixel == pytest.approx(0.02, rel=1e-9)
    mask = np.zeros((16, 16), bool)
    mask[:8, :8] = True
    assert image_errors(img, ref, mask=mask).masked_blocks == 1
    with pytest.raises(ImageCompareError, match="black"):
        image_errors(img, np.zeros_like(ref))


# -- the radiosity and rerender_check stage bodies ---------------------------------------


def _write_colmap(directory, cam: ViewCamera) -> None:
    from scipy.spatial.transform import Rotation

    directory.mkdir()
    x, y, z, w = Rotation.from_matrix(cam.R_cam_from_world).as_quat()
    t = cam.t_cam_from_world
    fx, fy, cx, cy = cam.params
    (directory / "cameras.txt").write_text(
        f"1 PINHOLE {cam.width} {cam.height} {fx} {fy} {cx} {cy}\n"
    )
    (directory / "images.txt").write_text(
        f"1 {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 1 {cam.name}\n\n"
    )
    (directory / "points3D.txt").write_text("")


def test_radiosity_and_rerender_stage_bodies(box_solution, tmp_path):
    """The stage bodies read their artifacts, solve, re-render and report the error."""
    import json
    from types import SimpleNamespace

    import relight.dag  # noqa: F401
    from relight.core.artifacts.patches import save_patches
    from relight.core.artifacts.radiosity import load_radiosity
    from relight.core.goniometric import Goniometric
    from relight.core.imageio import read_image, write_exr
    from relight.core.mesh_io import write_polygon_ply
    from relight.pipeline.stage import StageContext, registered_stages
    from relight.transport.radiosity import radiosity as run_radiosity
    from relight.transport.rerender_check import rerender_check as run_rerender_check

    mesh, sol, ff = box_solution
    rho = {name: [0.3 + 0.1 * k, 0.5, 0.4] for k, name in enumerate(mesh.polygon_names)}
    x_L = [0.5, 0.5, 0.8]
    cam = camera_at([0.5, 0.2, 0.45], [0.3, 1.0, 0.1], [0, 0, 1])
    cam = ViewCamera(
        "view0",
        cam.model,
        cam.width,
        cam.height,
        cam.params,
        cam.R_cam_from_world,
        cam.t_cam_from_world,
    )
    d = {
        k: tmp_path / k
        for k in (
            "geometry",
            "patches",
            "form_factors",
            "light",
            "materials",
            "light_position",
            "hdr",
            "views",
        )
    }
    for path in d.values():
        path.mkdir()
    write_polygon_ply(mesh, d["geometry"] / "geometry.ply")
    save_patches(sol.patches, d["patches"])
    np.save(d["form_factors"] / "F.npy", ff.F)
    np.savez(
        d["light"] / "goniometric.npz",
        gamma_deg=np.array([0.0, 180.0]),
        phi_deg=np.array([0.0]),
        rgb=np.ones((2, 1, 3)) * [1.0, 2.0, 3.0],
        nearest_sample_deg=np.zeros((2, 1)),
        coverage_deg=np.float64(5.0),
        frame=np.eye(3),
        position=np.array(x_L),
        extent=np.zeros(3),
    )
    (d["materials"] / "materials.json").write_text(json.dumps({**rho, "uncertain": {}}))
    (d["light_position"] / "light_position.json").write_text(
        json.dumps({"position": x_L, "extent": None})
    )
    _write_colmap(tmp_path / "cameras", cam)
    (d["views"] / "views.json").write_text(json.dumps({"views": [{"name": "view0"}]}))

    # The radiosity stage: its B is the solve of the same system
    out = tmp_path / "radiosity"
    out.mkdir()
    params = SimpleNamespace(
        tolerance=1e-6, direct_solve_max_patches=6000, seed=0, patch_strata=4, shadow_rays=4
    )
    spec = registered_stages()["radiosity"]
    inputs = {**d, "light_position": d["light_position"]}
    run_radiosity(StageContext(spec, params, inputs, {"radiosity": out}))
    report = json.loads((out / "radiosity.json").read_text())
    assert report["converged"] and max(report["relative_error_bound"]) <= 1e-6
    stored = load_radiosity(out, sol.patches)
    rho_p = np.array([rho[n] for n in mesh.polygon_names])[sol.patches.polygon]
    E = np.load(out / "E_direct.npy")
    lhs = stored.B
    rhs = rho_p * (E + ff.F.astype(np.float64) @ stored.B)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-5, atol=1e-9)

    # A "photograph" rendered with the same light: the re-render check agrees to its noise
    caster = RayCaster(mesh.vertices, mesh.faces)
    rho_poly = np.array([rho[n] for n in mesh.polygon_names])
    gonio = Goniometric.from_table([0.0, 180.0], [0.0], np.ones((2, 1, 3)) * [1.0, 2.0, 3.0])
    photo = render_view(
        cam,
        mesh,
        caster,
        rho_poly,
        Light.make(np.array(x_L), None, gonio),
        stored,
        rng=np.random.default_rng(9),
        gather_strata=12,
        supersample=2,
    )
    write_exr(d["hdr"] / "view0.exr", photo.radiance)
    rr = tmp_path / "rerender"
    rr.mkdir()
    params = SimpleNamespace(shadow_rays=4, supersample=2, gather_strata=6, seed=1)
    inputs = {**d, "radiosity": out, "cameras": tmp_path / "cameras"}
    run_rerender_check(
        StageContext(registered_stages()["rerender_check"], params, inputs, {"rerender": rr})
    )
    errors = json.loads((rr / "errors.json").read_text())["view0"]
    # Both images carry gather noise: the check reports it, within a few standard errors
    assert errors["pixel_relative_error"] < RERENDER_NOISE_FACTOR * errors["median_relative_stderr"]
    assert errors["block_relative_error"] < RERENDER_BLOCK_TOL
    again = read_image(rr / "view0.exr", rgb=True)
    assert again.shape == (cam.height, cam.width, 3)
    assert (rr / "view0.png").is_file() and (rr / "view0_error.exr").is_file()


def test_inserted_object_is_shaded_with_its_albedo_and_normals(box_solution):
    """A CompositeCaster's object: its own albedo, world normals, and gathered scene light."""
    from relight.transport.raycast import CompositeCaster, ObjectInstance

    mesh, sol, ff = box_solution
    cube = box_mesh(1.0)
    # The cube's faces point inwards: flip them so the object is seen from outside
    obj = RayCaster(cube.vertices, cube.faces[:, ::-1])
    world_from_object = np.diag([0.2, 0.2, 0.2, 1.0])
    world_from_object[:3, 3] = [0.4, 0.6, 0.1]
    caster = CompositeCaster(
        RayCaster(mesh.vertices, mesh.faces), [ObjectInstance(obj, world_from_object)]
    )
    rho = np.full((len(mesh.polygon_names), 3), BOX_RHO)
    albedo = np.array([[0.2, 0.5, 0.8]])
    cam = camera_at([0.5, 0.2, 0.3], [0.0, 1.0, -0.3], [0, 0, 1], width_px=24, height_px=20)
    r = render_view(
        cam,
        mesh,
        caster,
        rho,
        uniform_field(BOX_E),
        sol,
        rng=np.random.default_rng(3),
        object_reflectance=albedo,
    )
    on_obj = r.geom_id == 1
    assert on_obj.sum() > 20 and (~on_obj & r.hit).sum() > 20
    np.testing.assert_array_equal(r.polygon[on_obj], -1)
    np.testing.assert_array_equal(r.patch[on_obj], -1)
    np.testing.assert_allclose(r.reflectance[on_obj], np.repeat(albedo, on_obj.sum(), 0))
    # Object normals are unit axis vectors facing the camera
    n = r.normal[on_obj]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-6)
    assert (np.abs(n).max(axis=1) > 0.999).all()
    # The scene's radiosity is uniform (B), and the object blocks none of it for the gather
    B_exact = BOX_RHO * BOX_E / (1 - BOX_RHO)
    expected = albedo[0] / np.pi * (BOX_E + B_exact)
    np.testing.assert_allclose(
        r.radiance[on_obj], np.broadcast_to(expected, (on_obj.sum(), 3)), rtol=box_rtol(ff)
    )
