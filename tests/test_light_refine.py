"""Tests of the photometric light refinement (``relight/light/refine.py``).

Scenes: the shared Mitsuba example room (its light is 2 of 3 directions determined by its
visible shadow, see the module docstring), the shipped ``examples/demo-room``, and the
``asym-room`` (an asymmetric, textured spot) and ``small-room`` presets, rendered here by
Mitsuba. Each starts from the annotation fit the ``light_position`` stage makes (Grosch,
Müller, Kresse 2003, section 2.4; its 3D fit polished in the image) and its covariance.
Printed numbers: ``pytest -s``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from relight.core.cameras import load_cameras
from relight.core.imageio import read_image
from relight.core.mesh_io import PolygonMesh, load_polygon_mesh
from relight.light.refine import (
    LightRefineError,
    LightRefinement,
    RefineOptions,
    refine_light_position,
)
from relight.light.visibility import lit_fraction, visible
from relight.transport.raycast import RayCaster, offset_origins

REPO_ROOT = Path(__file__).resolve().parents[1]
POSITION_TOL_M = 0.02
"""Issue 4's target: the light within 2 cm."""
SMALL_ROOM_TOL_M = 0.04
"""Small-room preset (160 x 120, 32 spp): measured 2.7 cm."""
CHI2_3_99 = 11.34
"""99 % quantile of χ² with 3 dof: the error against the reported covariance."""
DETERMINED_TOL_M = 0.01
"""Example room: error across the undetermined direction (measured ~5 mm)."""
NULL_RATIO = 0.1
"""Example room: the shadows' information along the corner line / the prior's (measured 0.01;
exactly 0 for the point light, the rest finite differences)."""
ALIGNED_COS = 0.99
"""Example room: the reported weak direction is the line from the corner to the light."""
EXACT_EDGE_TOL = 2e-3
"""Lit fraction of a pixel cut by a straight shadow edge: multisection to 1/4096 px, float32."""
CORNER_TOL = 0.03
"""Lit fraction of a pixel holding a shadow corner, split twice as the objective does near the
shadow of a mesh vertex (measured 0.023; unsplit such a pixel can be off by 0.2)."""


def _scene(root: Path):
    """Cameras, mesh, caster, views, annotation windows, the annotation fit and the truth."""
    from relight.light.annotation_fit import fit_annotations
    from relight.light.shadow_annotations import AnnotationScene, constraint_candidates

    bundle = root / "bundle"
    spec = json.loads((bundle / "scene.json").read_text())
    mesh = load_polygon_mesh(bundle / spec["geometry"])
    cams = load_cameras(bundle / spec["cameras"])
    light = spec["light"]
    lines, planes = constraint_candidates(light, AnnotationScene(mesh, cams), 0.5)
    fit = fit_annotations(lines, planes, "huber", 0.5)
    views, windows = [], []
    for view in spec["views"]:
        views.append((cams[view["name"]], read_image(bundle / view["hdr"], rgb=True)))
        mine = [
            e for e in light["shadow_lines"] + light["shadow_planes"] if e["view"] == view["name"]
        ]
        windows.append([np.array(e.get("shadow_pixels", [e.get("shadow_pixel")])) for e in mine])
    truth = np.array(json.loads((root / "truth.json").read_text())["light_position"])
    caster = RayCaster(mesh.vertices, mesh.faces)
    return dict(mesh=mesh, caster=caster, views=views, windows=windows, fit=fit, truth=truth,
                extent=light.get("extent"))  # fmt: skip


def _refine(s: dict, **kw) -> LightRefinement:
    return refine_light_position(
        s["fit"].position, s["fit"].covariance, s["views"], s["caster"], s["mesh"],
        s["extent"], s["windows"], np.random.default_rng(0), **kw,
    )  # fmt: skip


def _report(name: str, s: dict, r: LightRefinement) -> float:
    err = float(np.linalg.norm(r.position - s["truth"]))
    print(
        f"\n{name}: annotation fit {np.linalg.norm(s['fit'].position - s['truth']) * 100:.1f} cm"
        f" -> refined {err * 100:.2f} cm; std {np.round(r.std_m * 100, 2).tolist()} cm; "
        f"{r.determined_directions} of 3 determined; {r.edge_groups} edge groups, "
        f"{r.pixels_used} px, χ²/dof {r.reduced_chi2:.2f}, {r.rays_cast / 1e6:.1f} M rays; "
        f"{r.why}"
    )
    return err


@pytest.fixture(scope="module")
def example(example_room: Path) -> dict:
    return _scene(example_room)


@pytest.fixture(scope="module")
def example_refined(example: dict) -> LightRefinement:
    return _refine(example)


def test_example_room_determines_two_directions_and_says_which_not(
    example: dict, example_refined: LightRefinement
) -> None:
    r, truth = example_refined, example["truth"]
    err = _report("example-room", example, r)
    assert r.converged, r.why
    # The visible shadow edges are planes through the line from corner (2.5, 2.4, 0.5)
    corner_line = truth - np.array([2.5, 2.4, 0.5])
    corner_line /= np.linalg.norm(corner_line)
    assert r.determined_directions == 2
    assert abs(float(r.weak_directions[0] @ corner_line)) >= ALIGNED_COS
    # no shadow moves along it (see the next test): the shadows' Fisher information is ~0
    assert r.information_ratio[0] < NULL_RATIO < r.information_ratio[1]
    assert abs(float(r.information_axes[0] @ corner_line)) >= ALIGNED_COS
    delta = r.position - truth
    along = float(delta @ corner_line)
    across = float(np.linalg.norm(delta - along * corner_line))
    print(f"  across the corner line {across * 1000:.1f} mm, along it {along * 100:.1f} cm")
    assert across <= DETERMINED_TOL_M
    # Along it the prior decides: no worse than the annotation fit, and the std says so
    assert err <= float(np.linalg.norm(example["fit"].position - truth))
    std_along = float(np.sqrt(corner_line @ r.covariance @ corner_line))
    assert abs(along) <= 2.0 * std_along
    assert any("determine only 2 of 3" in w for w in r.warnings)


def test_example_room_shadows_do_not_move_along_the_corner_line(example: dict) -> None:
    # Why the third direction is the prior's: every visible shadow edge is cast by an edge
    # through corner (2.5, 2.4, 0.5) (the top edge x = 2.5, and the face y = 2.4 edge-on to
    # the light); the corners whose shadows would move (2.5, 2.9, 0.5), (2.0, 2.9, 0.5) cast
    # them behind the box. A light 10 cm along the corner line lights no pixel differently.
    from relight.light.visibility import CORNERS, surface_hits

    cam = example["views"][0][0]
    mesh, caster, truth = example["mesh"], example["caster"], example["truth"]
    u, v = np.meshgrid(np.arange(170, 262) + 0.5, np.arange(140, 200) + 0.5)
    centres = np.stack([u.ravel(), v.ravel()], axis=1)
    polygon = surface_hits(cam, centres, caster, mesh.face_polygon)[2]
    corners, same = [], np.ones(len(centres), dtype=bool)
    for offset in CORNERS:
        p, n, poly = surface_hits(cam, centres + offset, caster, mesh.face_polygon)
        corners.append(offset_origins(p, n, 1e-4))
        same &= poly == polygon
    corners = np.stack(corners, axis=1)[same]
    line = truth - np.array([2.5, 2.4, 0.5])
    line /= np.linalg.norm(line)

    def lit(light):
        return lit_fraction(corners, np.tile(light, (len(corners), 1)), caster)[0]

    at_truth = lit(truth)
    assert np.sum((at_truth > 0.01) & (at_truth < 0.99)) > 20  # the visible shadow edges
    for step in (-0.1, 0.1):
        assert np.abs(lit(truth + step * line) - at_truth).max() < 1e-3
    across = np.cross(line, [0.0, 0.0, 1.0])
    assert np.abs(lit(truth + 0.01 * across / np.linalg.norm(across)) - at_truth).max() > 0.05


def test_example_room_result_is_json(example_refined: LightRefinement) -> None:
    block = json.loads(json.dumps(example_refined.to_json()))
    assert block["converged"] is True
    assert len(block["weak_directions"]) == 1
    assert np.allclose(block["covariance_m2"], example_refined.covariance)


def test_demo_room_within_2_cm() -> None:
    s = _scene(REPO_ROOT / "examples" / "demo-room")
    r = _refine(s)
    err = _report("demo-room", s, r)
    assert r.converged, r.why
    assert r.determined_directions == 3
    assert err <= POSITION_TOL_M
    assert err <= 3.0 * float(np.linalg.norm(r.std_m))  # the std is honest


def test_asym_room_within_2_cm() -> None:
    from tests.scenes import render_scene

    s = _scene(render_scene("asym-room", spp=32, brackets=False))
    r = _refine(s)
    err = _report("asym-room (32 spp)", s, r)
    assert r.converged, r.why
    assert r.determined_directions == 3
    assert err <= POSITION_TOL_M
    assert err <= 3.0 * float(np.linalg.norm(r.std_m))


def test_small_room_all_three_directions() -> None:
    # 160 x 120, 32 spp: from the image fit's prior its weakest direction (~55 × the prior's
    # information) is determined only when the inverse square's change with the light stays
    # out of χ² (light_objective: 14 ×, 8 cm and 2 of 3 with it). The χ² minimum is ~2.6 cm
    # from the truth over annotation draws (the truth at Δχ² ≈ 3), within its std.
    from tests.scenes import render_scene

    s = _scene(render_scene("small-room", brackets=False))
    r = _refine(s)
    err = _report("small-room", s, r)
    assert r.converged, r.why
    assert r.determined_directions == 3
    assert err <= SMALL_ROOM_TOL_M
    d = r.position - s["truth"]
    assert float(d @ np.linalg.solve(r.covariance, d)) <= CHI2_3_99


def test_photo_without_shadows_keeps_the_start(example: dict) -> None:
    # The example room's photograph with its shadows removed: every pixel lit as if nothing
    # occluded the light (unshadowed cos θ / r², a smooth indirect term, noise)
    cam, hdr = example["views"][0]
    rays = cam.pixel_rays(cam.pixel_centers())
    hits = example["caster"].intersect(*rays)
    points = hits.points(*rays)
    normals = example["caster"].face_normals[np.maximum(hits.prim_id, 0)]
    d = example["truth"] - points
    r = np.linalg.norm(d, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", normals, d)) / r
    rng = np.random.default_rng(1)
    flat = (0.3 * cos / r**2 + 0.05) * (1 + 0.01 * rng.normal(size=len(r)))
    photo = np.repeat(flat.reshape(cam.height, cam.width, 1), 3, axis=2).astype(np.float32)
    s = dict(example, views=[(cam, photo)])
    result = _refine(s)
    print(f"\nno shadows: {result.why}")
    assert not result.converged
    assert "no significant shadow edge" in result.why
    assert np.array_equal(result.position, example["fit"].position)
    assert np.array_equal(result.covariance, example["fit"].covariance)


def test_geometry_without_occluders_keeps_the_start(example: dict) -> None:
    mesh = example["mesh"]
    room = [i for i, n in enumerate(mesh.polygon_names) if not n.startswith("box")]
    keep = np.isin(mesh.face_polygon, room)
    bare = PolygonMesh(mesh.vertices, mesh.faces[keep], mesh.face_polygon[keep], mesh.polygon_names)
    s = dict(example, mesh=bare, caster=RayCaster(bare.vertices, bare.faces), windows=None)
    result = _refine(s)
    assert not result.converged
    assert "no shadow boundary" in result.why
    assert np.array_equal(result.position, example["fit"].position)


def test_bad_input_is_a_clear_error(example: dict) -> None:
    s = example
    cam, hdr = s["views"][0]
    args = (s["fit"].position, s["fit"].covariance, s["views"], s["caster"], s["mesh"])
    with pytest.raises(LightRefineError, match="positive definite"):
        refine_light_position(args[0], np.diag([0.01, 0.01, -1e-4]), *args[2:])
    with pytest.raises(LightRefineError, match="hdr has shape"):
        refine_light_position(*args[:2], [(cam, hdr[:-1])], *args[3:])
    with pytest.raises(LightRefineError, match="one entry per view"):
        refine_light_position(*args, annotations=[None, None])
    with pytest.raises(LightRefineError, match="initial_position"):
        refine_light_position([1.0, np.nan, 2.0], *args[1:])
    with pytest.raises(TypeError):
        RefineOptions(tiles=3)  # unknown options are an error


HEIGHT_M = 1e-4
"""The test squares lie this far above the floor (as offset shadow-ray origins do)."""


def _plate() -> RayCaster:
    """A square plate at z = 0.5 m over x, y in [0, 1]: it shadows the floor z = 0."""
    v = np.array([[0, 0, 0.5], [1, 0, 0.5], [1, 1, 0.5], [0, 1, 0.5]], dtype=np.float64)
    return RayCaster(v, np.array([[0, 1, 2], [0, 2, 3]]))


def _squares(centres: np.ndarray, half: float, angle: np.ndarray) -> np.ndarray:
    ex = np.stack([np.cos(angle), np.sin(angle), 0 * angle], 1) * half
    ey = np.stack([-np.sin(angle), np.cos(angle), 0 * angle], 1) * half
    return np.stack([centres - ex - ey, centres + ex - ey, centres + ex + ey, centres - ex + ey], 1)


def _clipped_area(square: np.ndarray, x_edge: float) -> float:
    """Exact area fraction of a floor square (4, 3) with x > x_edge (Sutherland-Hodgman)."""
    poly, out = square[:, :2], []
    for p, q in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if p[0] > x_edge:
            out.append(p)
        if (p[0] > x_edge) != (q[0] > x_edge):
            out.append(p + (x_edge - p[0]) / (q[0] - p[0]) * (q - p))
    if len(out) < 3:
        return 0.0
    o = np.array(out)
    area = 0.5 * abs(np.sum(o[:, 0] * np.roll(o[:, 1], -1) - np.roll(o[:, 0], -1) * o[:, 1]))
    full = 0.5 * abs(
        np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    )
    return area / full


def test_lit_fraction_is_exact_for_a_straight_edge() -> None:
    # Seen from (0.3, 0.2, 2), the plate's edge x = 1 shadows the plane z = h up to this x
    caster, light = _plate(), np.array([0.3, 0.2, 2.0])
    x_edge = light[0] + (1.0 - light[0]) * (light[2] - HEIGHT_M) / (light[2] - 0.5)
    rng = np.random.default_rng(2)
    n = 400
    centres = np.stack([x_edge + rng.uniform(-0.02, 0.02, n), rng.uniform(0.3, 0.7, n),
                        np.full(n, HEIGHT_M)], 1)  # fmt: skip
    squares = _squares(centres, 0.01, rng.uniform(0, np.pi, n))
    frac, rays = lit_fraction(squares, np.broadcast_to(light, (n, 3)), caster)
    exact = np.array([_clipped_area(sq, x_edge) for sq in squares])
    cut = (exact > 0) & (exact < 1)
    assert cut.sum() > 100
    assert np.abs(frac - exact).max() <= EXACT_EDGE_TOL
    assert rays > 5 * n


def test_lit_fraction_near_a_shadow_corner() -> None:
    # Squares around the shadow of the plate's corner (1, 1, 0.5), against 128² samples
    caster, light = _plate(), np.array([0.3, 0.2, 2.0])
    corner = light + (np.array([1, 1, 0.5]) - light) * (light[2] - HEIGHT_M) / (light[2] - 0.5)
    rng = np.random.default_rng(3)
    n = 300
    offsets = rng.uniform(-0.03, 0.03, (n, 2))
    centres = np.concatenate([corner[:2] + offsets, np.full((n, 1), HEIGHT_M)], axis=1)
    squares = _squares(centres, 0.02, rng.uniform(0, np.pi, n))
    lights = np.broadcast_to(light, (n, 3))
    frac = lit_fraction(squares, lights, caster, force=np.ones(n, dtype=bool))[0]
    g = (np.arange(128) + 0.5) / 128
    s, t = (a.ravel() for a in np.meshgrid(g, g))
    w = np.stack([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t], 1)  # bilinear weights
    dense = np.array([
        visible(w @ sq, np.broadcast_to(light, (len(w), 3)), caster).mean() for sq in squares
    ])  # fmt: skip
    cut = (dense > 0) & (dense < 1)
    assert cut.sum() > 50
    err = np.abs(frac - dense)[cut]
    print(f"\nshadow-corner squares: max error {err.max():.4f}, rms {np.sqrt(np.mean(err**2)):.4f}")
    assert err.max() <= CORNER_TOL
