"""Direct light: the jittered light grid, closed forms, convergence, shadows, degenerate cases."""

from __future__ import annotations

import numpy as np
import pytest

from relight.core.light import MIN_DISTANCE_M
from relight.core.sampling import LightSampler, SamplingError
from relight.transport.direct_light import direct_irradiance
from relight.transport.raycast import RayCaster

POINT_LIGHT_RTOL = 1e-12
"""A point light has no sampling error: E = I cos / r^2 to rounding."""

Z_MAX = 4.0
"""Standard errors allowed between a Monte Carlo estimate and its reference."""

RGB = np.array([1.0, 2.0, 3.0])


def constant_intensity(d: np.ndarray) -> np.ndarray:
    return np.tile(RGB, (len(d), 1))


def quad(lo, du, dv) -> tuple[np.ndarray, np.ndarray]:
    """A parallelogram as a 2-triangle mesh (vertices, faces)."""
    lo, du, dv = (np.asarray(a, dtype=np.float64) for a in (lo, du, dv))
    return np.array([lo, lo + du, lo + du + dv, lo + dv]), np.array([[0, 1, 2], [0, 2, 3]])


def plane_points(n: int = 7) -> tuple[np.ndarray, np.ndarray]:
    x = np.linspace(-2.0, 2.0, n)
    pts = np.stack(np.meshgrid(x, x, indexing="ij"), -1).reshape(-1, 2)
    pts = np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1))


def box_light_reference(sampler: LightSampler, point: np.ndarray, m=(96, 48, 24)) -> float:
    """Midpoint-rule average of I cos / r^2 (red channel) over the light's box."""
    axes = [
        sampler.position[a] + sampler.extent[a] * ((np.arange(m[a]) + 0.5) / m[a] - 0.5)
        for a in range(3)
    ]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    d = grid - point
    r2 = (d * d).sum(axis=1)
    return float((RGB[0] * np.maximum(d[:, 2], 0) / np.sqrt(r2) / r2).mean())


def test_point_light_over_plane_matches_closed_form() -> None:
    light = LightSampler([0.3, -0.2, 1.5], None, 0, 1, np.random.default_rng(0))
    pts, nrm = plane_points()
    d = direct_irradiance(pts, nrm, constant_intensity, light, None, 16)
    r = np.linalg.norm(light.position - pts, axis=1)
    expected = RGB * (light.position[2] / r)[:, None] / (r**2)[:, None]  # I cos / r^2
    print(f"point light: max rel error {np.abs(d.E / expected - 1).max():.1e}")
    assert d.E == pytest.approx(expected, rel=POINT_LIGHT_RTOL)
    assert d.n_samples == 1 and (d.stderr == 0).all() and (d.visibility == 1).all()
    assert not d.near_light.any()


def test_sampler_is_stratified_for_any_count() -> None:
    s = LightSampler([1.0, 2.0, 3.0], [0.4, 0.2, 0.1], 6, 4, np.random.default_rng(1))
    lo = s.position - s.extent / 2
    assert s.max_samples == 64 and s.points.shape == (64, 4, 3)
    for n in (1, 2, 3, 5, 7, 16, 33, 64):
        w = s.weights(n)
        p = s.samples(n, 17)
        assert p.shape == (n, 3) and w.shape == (n,) and w.sum() == pytest.approx(1.0)
        assert ((p >= lo - 1e-12) & (p <= lo + s.extent + 1e-12)).all()
    # n = 2^k: one point in every cell of level k (cells are congruent boxes)
    p = s.samples(16, 5)
    leaf = np.argmin(np.linalg.norm(s.points.reshape(-1, 3)[None] - p[:, None], axis=2), axis=1)
    assert sorted(leaf // 4 // 4) == list(range(16))  # 64 leaves, 4 per level-4 cell
    # The same pixel always gets the same points, different pixels different ones
    assert np.array_equal(s.samples(16, 5), s.samples(16, 5))
    many = s.samples(16, np.arange(50))
    assert many.shape == (50, 16, 3)
    assert len({tuple(np.round(q.ravel(), 12)) for q in many}) == 50
    with pytest.raises(SamplingError, match="65 samples"):
        s.samples(65, 0)


def test_box_light_converges_with_reported_error() -> None:
    rng = np.random.default_rng(2)
    light = LightSampler([0.0, 0.0, 0.6], [0.5, 0.3, 0.2], 12, 8, rng)
    point = np.array([[0.2, 0.1, 0.0]])
    normal = np.array([[0.0, 0.0, 1.0]])
    ref = box_light_reference(light, point[0])
    counts = (16, 64, 256, 1024)
    z, err = [], []
    for n in counts:
        keys = np.arange(200)  # 200 independent pixels' worth of sample sets
        pts, nrm = np.repeat(point, 200, 0), np.repeat(normal, 200, 0)
        d = direct_irradiance(pts, nrm, constant_intensity, light, None, n, pixel_index=keys)
        z.append((d.E[:, 0] - ref) / d.stderr[:, 0])
        err.append(d.stderr[:, 0].mean())
        print(
            f"n={n}: E={d.E[0, 0]:.5f} (ref {ref:.5f}), mean stderr {err[-1]:.2e}, "
            f"rms error {np.sqrt(((d.E[:, 0] - ref) ** 2).mean()):.2e}"
        )
    ratios = np.array(err[:-1]) / np.array(err[1:])
    print(f"stderr ratio per 4x samples: {ratios} (1/sqrt(n): 2)")
    assert np.allclose(ratios, 2.0, rtol=0.15)
    for zn in z:
        assert np.mean(np.abs(zn) < Z_MAX) >= 0.99
    # The estimate is unbiased: the mean over pixels is within its own error of the reference
    assert abs(np.mean(z[-1])) < Z_MAX / np.sqrt(len(z[-1])) * 3


def test_occluder_casts_a_shadow() -> None:
    v, f = quad([-0.5, -0.5, 0.5], [1.0, 0, 0], [0, 1.0, 0])  # a plate at z = 0.5
    caster = RayCaster(v, f)
    pts = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    nrm = np.tile([0.0, 0.0, 1.0], (2, 1))
    light = LightSampler([0.0, 0.0, 1.0], None, 0, 1, np.random.default_rng(3))
    d = direct_irradiance(pts, nrm, constant_intensity, light, caster, 1)
    assert (d.E[0] == 0).all() and d.visibility[0] == 0 and (d.E_unoccluded[0] > 0).all()
    assert d.visibility[1] == 1 and np.allclose(d.E[1], d.E_unoccluded[1])
    # An extended light half hidden by an edge: partial visibility, penumbra
    v, f = quad([-5.0, -5.0, 0.5], [5.0, 0, 0], [0, 10.0, 0])  # plate over x < 0
    box = LightSampler([0.0, 0.0, 1.0], [0.4, 0.4, 0.0], 8, 4, np.random.default_rng(4))
    d = direct_irradiance(pts[:1], nrm[:1], constant_intensity, box, RayCaster(v, f), 64)
    print(f"penumbra: visibility {d.visibility[0]:.3f}, E {d.E[0, 0]:.4f} +- {d.stderr[0, 0]:.4f}")
    assert 0.3 < d.visibility[0] < 0.7
    assert 0 < d.E[0, 0] < d.E_unoccluded[0, 0]


def test_light_a_millimetre_away_is_bounded_and_flagged() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    nrm = np.tile([0.0, 0.0, 1.0], (2, 1))
    for z in (1e-3, 2e-4):  # 1 mm, and closer than the clamp
        point = LightSampler([0.0, 0.0, z], None, 0, 1, np.random.default_rng(5))
        d = direct_irradiance(pts, nrm, constant_intensity, point, None, 1)
        print(f"point light {z * 1e3} mm away: E {d.E[0]}, near_light {d.near_light[0]}")
        assert np.isfinite(d.E).all()
        assert d.E[0, 0] == pytest.approx(RGB[0] / max(z, MIN_DISTANCE_M) ** 2)
        assert d.near_light.all() == (z < MIN_DISTANCE_M)
    box = LightSampler([0.0, 0.0, 1e-3], [0.1, 0.1, 0.1], 6, 4, np.random.default_rng(6))
    d = direct_irradiance(pts, nrm, constant_intensity, box, None, 32)
    print(f"box light around the point: E {d.E[0]}, r_min {d.min_distance_m} m")
    assert d.min_distance_m == pytest.approx(0.05)
    assert np.isfinite(d.E).all() and np.isfinite(d.stderr).all() and d.near_light.all()
    assert (d.E <= RGB / 0.05**2).all()
    # A light exactly on the surface point: finite, zero (no direction to it)
    on = LightSampler([0.0, 0.0, 0.0], None, 0, 1, np.random.default_rng(7))
    d = direct_irradiance(pts, nrm, constant_intensity, on, None, 1)
    assert (d.E == 0).all() and d.near_light.all()


def test_grazing_and_back_facing_light_give_zero() -> None:
    light = LightSampler([1.0, 0.0, 0.0], None, 0, 1, np.random.default_rng(8))
    pts = np.zeros((3, 3))
    nrm = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # grazing, away, facing
    d = direct_irradiance(pts, nrm, constant_intensity, light, None, 1)
    assert (d.E[:2] == 0).all() and (d.visibility[:2] == 0).all()
    assert d.E[2] == pytest.approx(RGB)
    assert (d.E >= 0).all()


def test_bad_input_is_refused() -> None:
    light = LightSampler([0.0, 0.0, 1.0], [0.1, 0.1, 0.1], 4, 2, np.random.default_rng(9))
    pts, nrm = plane_points(2)
    with pytest.raises(SamplingError, match="normals are zero"):
        direct_irradiance(pts, np.zeros_like(nrm), constant_intensity, light, None, 4)
    with pytest.raises(SamplingError, match="NaN, inf or negative"):
        direct_irradiance(pts, nrm, lambda d: np.full((len(d), 3), np.nan), light, None, 4)
    with pytest.raises(SamplingError, match="shape"):
        direct_irradiance(pts, nrm, lambda d: np.ones(len(d)), light, None, 4)
    with pytest.raises(SamplingError, match="n_samples >= 2"):
        direct_irradiance(pts, nrm, constant_intensity, light, None, 1)
    with pytest.raises(SamplingError, match="extent"):
        LightSampler([0.0, 0.0, 1.0], [0.1, -0.1, 0.1], 4, 2, np.random.default_rng(0))
    with pytest.raises(SamplingError, match="position"):
        LightSampler([0.0, np.nan, 1.0], None, 4, 2, np.random.default_rng(0))
