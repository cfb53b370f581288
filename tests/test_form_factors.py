"""Form factors against closed forms, reciprocity, closed-box row sums, occlusion, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relight.transport.form_factor_sampling import (
    FormFactorError,
    dense_memory_bytes,
    form_factors,
)
from relight.transport.point_to_triangle import point_to_triangle_form_factor
from tests.triangle_meshes import box, caster_of, grid_square

CLOSED_FORM_RTOL = 0.02
"""Relative tolerance of the aggregated square-to-square form factors (the brief's 2%)."""

ANALYTIC_RTOL = 1e-3
"""Point-to-triangle analytic formula against brute-force quadrature."""

Z_MAX = 4.0
"""Standard errors allowed between an estimate and its reference."""


def areas_of(tri: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def aggregate(F: np.ndarray, err: np.ndarray, area: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Form factor from patch group a to group b, and its standard error."""
    w = area[a, None] / area[a].sum()
    value = float((w * F[np.ix_(a, b)]).sum())
    stderr = float(np.sqrt(((w * err[np.ix_(a, b)]) ** 2).sum()))
    return value, stderr


def parallel_squares_closed_form(x: float, y: float) -> float:
    """Coaxial parallel rectangles a x b at distance c, X = a/c, Y = b/c (Howell, C-11)."""
    X, Y = x, y
    return (2.0 / (math.pi * X * Y)) * (
        math.log(math.sqrt((1 + X**2) * (1 + Y**2) / (1 + X**2 + Y**2)))
        + X * math.sqrt(1 + Y**2) * math.atan(X / math.sqrt(1 + Y**2))
        + Y * math.sqrt(1 + X**2) * math.atan(Y / math.sqrt(1 + X**2))
        - X * math.atan(X)
        - Y * math.atan(Y)
    )


def perpendicular_closed_form(h: float, w: float) -> float:
    """Perpendicular rectangles with a common edge, H = h/l, W = w/l (Howell, C-14)."""
    H, W = h, w
    hw = H**2 + W**2
    log_arg = (
        ((1 + W**2) * (1 + H**2) / (1 + hw))
        * (W**2 * (1 + hw) / ((1 + W**2) * hw)) ** (W**2)
        * (H**2 * (1 + hw) / ((1 + H**2) * hw)) ** (H**2)
    )
    return (1.0 / (math.pi * W)) * (
        W * math.atan(1 / W)
        + H * math.atan(1 / H)
        - math.sqrt(hw) * math.atan(1 / math.sqrt(hw))
        + 0.25 * math.log(log_arg)
    )


@pytest.mark.parametrize("n", [1, 3])
def test_parallel_unit_squares_match_closed_form(n: int) -> None:
    bottom = grid_square(n, [0, 0, 0], [1, 0, 0], [0, 1, 0])  # normal +z
    top = grid_square(n, [0, 0, 1], [0, 1, 0], [1, 0, 0])  # normal -z
    tri = np.concatenate([bottom, top])
    ff = form_factors(tri, caster_of(tri), rng=np.random.default_rng(1), entry_stderr=True)
    a, b = np.arange(len(bottom)), np.arange(len(bottom), len(tri))
    value, stderr = aggregate(ff.F, ff.entry_stderr, areas_of(tri), a, b)
    exact = parallel_squares_closed_form(1.0, 1.0)
    print(f"parallel squares n={n}: F={value:.5f} +- {stderr:.5f}, closed form {exact:.5f}")
    assert exact == pytest.approx(0.19982, abs=1e-5)
    assert value == pytest.approx(exact, rel=CLOSED_FORM_RTOL)


@pytest.mark.parametrize("n", [1, 3])
def test_perpendicular_squares_sharing_an_edge(n: int) -> None:
    floor = grid_square(n, [0, 0, 0], [1, 0, 0], [0, 1, 0])  # normal +z
    wall = grid_square(n, [0, 0, 0], [0, 1, 0], [0, 0, 1])  # x = 0, normal +x
    tri = np.concatenate([floor, wall])
    ff = form_factors(tri, caster_of(tri), rng=np.random.default_rng(2), entry_stderr=True)
    a, b = np.arange(len(floor)), np.arange(len(floor), len(tri))
    value, stderr = aggregate(ff.F, ff.entry_stderr, areas_of(tri), a, b)
    exact = perpendicular_closed_form(1.0, 1.0)
    print(f"perpendicular squares n={n}: F={value:.5f} +- {stderr:.5f}, closed form {exact:.5f}")
    assert exact == pytest.approx(0.20004, abs=1e-5)
    assert value == pytest.approx(exact, rel=CLOSED_FORM_RTOL)
    assert np.isfinite(ff.F).all() and ff.F.max() <= 1.0


def test_point_to_triangle_matches_quadrature_when_clipped() -> None:
    # A triangle straddling the point's tangent plane, and one wholly above it
    x = np.zeros((2, 3))
    nx = np.tile([0.0, 0.0, 1.0], (2, 1))
    tri = np.array(
        [
            [[1.0, -0.5, -0.4], [1.0, 0.5, -0.4], [1.0, 0.0, 0.8]],  # crosses z = 0
            [[0.3, -0.4, 0.5], [0.6, 0.5, 0.7], [-0.2, 0.3, 0.9]],
        ]
    )
    tn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    tn /= np.linalg.norm(tn, axis=1, keepdims=True)
    tn *= np.sign(np.einsum("ij,ij->i", x - tri[:, 0], tn))[:, None]  # face the point
    analytic = point_to_triangle_form_factor(x, nx, tri, tn)
    # Brute force: midpoint rule on a fine barycentric grid of the kernel cos cos / (pi r^2)
    m = 600
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    keep = i + j < m  # upright sub-triangles; the inverted ones are added below
    b1 = np.concatenate([(i[keep] + 1 / 3) / m, (i[i + j < m - 1] + 2 / 3) / m])
    b2 = np.concatenate([(j[keep] + 1 / 3) / m, (j[i + j < m - 1] + 2 / 3) / m])
    for k in range(2):
        t = tri[k]
        y = t[0] + b1[:, None] * (t[1] - t[0]) + b2[:, None] * (t[2] - t[0])
        d = y - x[k]
        r2 = (d * d).sum(axis=1)
        cos_x = np.maximum(d @ nx[k], 0.0) / np.sqrt(r2)
        cos_y = np.maximum(-(d @ tn[k]), 0.0) / np.sqrt(r2)
        area = 0.5 * np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0]))
        brute = float((cos_x * cos_y / (math.pi * r2)).mean() * area)
        print(f"triangle {k}: analytic {analytic[k]:.6f}, quadrature {brute:.6f}")
        assert analytic[k] == pytest.approx(brute, rel=ANALYTIC_RTOL)


@pytest.fixture(scope="module")
def box_with_occluder():
    """A closed unit box (inward normals) with a small closed box floating inside."""
    outer = box(4)
    inner = box(1, lo=(0.35, 0.35, 0.3), size=0.3, inward=False)
    tri = np.concatenate([outer, inner])
    ff = form_factors(tri, caster_of(tri), rng=np.random.default_rng(3), entry_stderr=True)
    return tri, ff


def test_closed_box_rows_sum_to_one_within_reported_error(box_with_occluder) -> None:
    tri, ff = box_with_occluder
    print(
        f"P={len(tri)}: row sums {ff.row_sum.min():.6f}..{ff.row_sum.max():.6f} "
        f"(stderr <= {ff.row_stderr.max():.4f}); raw pair sums {ff.raw_row_sum.min():.4f}.."
        f"{ff.raw_row_sum.max():.4f} (stderr <= {ff.raw_row_stderr.max():.4f}); "
        f"{ff.rays} rays, {ff.seconds:.2f} s"
    )
    F_sum = ff.F.sum(axis=1, dtype=np.float64)
    assert (F_sum <= 1.0 + 1e-6).all()
    assert np.abs(F_sum - 1.0).max() <= Z_MAX * ff.row_stderr.max()
    # The pair estimates alone, before normalisation, agree with 1 within their own error
    z = np.abs(ff.raw_row_sum - 1.0) / ff.raw_row_stderr
    assert np.mean(z < Z_MAX) >= 0.99
    assert np.isfinite(ff.F).all() and (ff.F >= 0).all()


def test_reciprocity_within_reported_error(box_with_occluder) -> None:
    tri, ff = box_with_occluder
    A = areas_of(tri)
    G = A[:, None] * ff.F.astype(np.float64)
    S = A[:, None] * ff.entry_stderr.astype(np.float64)
    pairs = np.triu(G + G.T > 0, 1)
    diff = (G - G.T)[pairs]
    sigma = np.hypot(S, S.T)[pairs]
    z = np.abs(diff) / np.maximum(sigma, 1e-12 * np.abs(G[pairs]).max())
    rel = np.abs(diff).sum() / G[pairs].sum()
    print(
        f"{pairs.sum()} pairs: median |z| {np.median(z):.2f}, 99th pct {np.quantile(z, 0.99):.2f}"
    )
    print(f"sum |A_i F_ij - A_j F_ji| / sum A_i F_ij = {rel:.4f}")
    assert np.mean(z < Z_MAX) >= 0.99
    assert np.median(z) < 1.5


def test_occluder_blocks_exchange() -> None:
    bottom = grid_square(2, [0, 0, 0], [1, 0, 0], [0, 1, 0])
    top = grid_square(2, [0, 0, 1], [0, 1, 0], [1, 0, 0])
    blocker = grid_square(1, [-2, -2, 0.5], [5, 0, 0], [0, 5, 0])  # big plate in between
    tri = np.concatenate([bottom, top, blocker])
    ff = form_factors(tri, caster_of(tri), rng=np.random.default_rng(4), entry_stderr=True)
    a, b = np.arange(8), np.arange(8, 16)
    blocked, _ = aggregate(ff.F, ff.entry_stderr, areas_of(tri), a, b)
    free = form_factors(tri[:16], caster_of(tri[:16]), rng=np.random.default_rng(4))
    unblocked, _ = aggregate(free.F, np.zeros_like(free.F), areas_of(tri), a, b)
    print(f"bottom->top: {blocked:.5f} with the plate, {unblocked:.5f} without")
    assert blocked == 0.0
    assert unblocked == pytest.approx(parallel_squares_closed_form(1, 1), rel=CLOSED_FORM_RTOL)
    # Without a caster there is no occlusion at all
    none = form_factors(tri, None, rng=np.random.default_rng(4))
    assert aggregate(none.F, none.F, areas_of(tri), a, b)[0] == pytest.approx(
        unblocked, rel=CLOSED_FORM_RTOL
    )


def test_zero_area_patch_gives_zero_row_and_column() -> None:
    tri = box(1)
    sliver = np.array([[[0.2, 0.2, 0.0], [0.4, 0.4, 0.0], [0.6, 0.6, 0.0]]])  # collinear
    tri = np.concatenate([tri, sliver])
    ff = form_factors(tri, caster_of(tri), rng=np.random.default_rng(5), entry_stderr=True)
    assert ff.degenerate.tolist() == [False] * 12 + [True]
    assert (ff.F[-1] == 0).all() and (ff.F[:, -1] == 0).all()
    assert np.isfinite(ff.F).all() and np.isfinite(ff.row_stderr).all()
    assert ff.row_sum[:12] == pytest.approx(1.0)


def test_deterministic_for_a_seed() -> None:
    tri = box(2)
    c = caster_of(tri)
    a = form_factors(tri, c, rng=np.random.default_rng(7))
    b = form_factors(tri, c, rng=np.random.default_rng(7))
    d = form_factors(tri, c, rng=np.random.default_rng(8))
    assert np.array_equal(a.F, b.F)
    assert not np.array_equal(a.F, d.F)


def test_bad_input_is_refused() -> None:
    tri = box(1)
    rng = np.random.default_rng(0)
    with pytest.raises(FormFactorError, match="GB"):
        form_factors(np.zeros((20_001, 3, 3)), None, rng=rng, max_patches=20_000)
    with pytest.raises(FormFactorError, match="hierarchical"):
        form_factors(tri, None, rng=rng, max_patches=5)
    with pytest.raises(FormFactorError, match="integer >= 2"):
        form_factors(tri, None, rng=rng, samples_far=1)
    with pytest.raises(FormFactorError, match="NaN"):
        form_factors(np.where(np.arange(3) == 1, np.nan, tri), None, rng=rng)
    with pytest.raises(FormFactorError, match="caster"):
        form_factors(tri, caster_of(tri[:4]), rng=rng)
    with pytest.raises(FormFactorError, match=r"\(P, 3, 3\)"):
        form_factors(tri[:, :2], None, rng=rng)
    assert dense_memory_bytes(2873) == 2873**2 * 4


def test_any_sample_count_latin_hypercube() -> None:
    # Counts that are not squares use Latin-hypercube strata: same closed form
    bottom = grid_square(3, [0, 0, 0], [1, 0, 0], [0, 1, 0])
    top = grid_square(3, [0, 0, 1], [0, 1, 0], [1, 0, 0])
    tri = np.concatenate([bottom, top])
    ff = form_factors(
        tri, caster_of(tri), rng=np.random.default_rng(9), samples_far=5, samples_near=30
    )
    a, b = np.arange(len(bottom)), np.arange(len(bottom), len(tri))
    value, _ = aggregate(ff.F, ff.F, areas_of(tri), a, b)
    print(f"5 / 30 samples: F={value:.5f}")
    assert value == pytest.approx(parallel_squares_closed_form(1, 1), rel=CLOSED_FORM_RTOL)
