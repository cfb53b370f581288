"""Radiosity solver: iterative vs direct, true error bounds, closed-box closed form, updates."""

from __future__ import annotations

import numpy as np
import pytest

from relight.transport.form_factor_sampling import form_factors
from relight.transport.radiosity_solver import (
    RadiosityInputError,
    RadiositySolverError,
    solve_radiosity,
    update_radiosity,
)
from tests.triangle_meshes import box, caster_of

ITERATIVE_VS_DIRECT_RTOL = 1e-4
"""The brief: GMRES within 1e-4 (relative to max B) of the LU solution, rho up to 0.999."""

SOLVER_TOL = 1e-6
"""Relative error bound asked of the iterative solvers."""

Z_MAX = 4.0
"""Standard errors allowed between an estimate and its closed form."""


@pytest.fixture(scope="module")
def closed_box():
    """Form factors of a closed unit box, 3 x 3 squares (18 triangles) per face."""
    tri = box(3)
    return tri, form_factors(tri, caster_of(tri), rng=np.random.default_rng(11))


@pytest.fixture(scope="module")
def box_with_object():
    """The closed box of ``closed_box`` plus a small closed box standing inside (appended)."""
    tri = np.concatenate([box(3), box(1, lo=(0.4, 0.4, 0.0), size=0.25, inward=False)])
    return tri, form_factors(tri, caster_of(tri), rng=np.random.default_rng(12))


@pytest.mark.parametrize("rho", [0.5, 0.9, 0.99, 0.999])
def test_gmres_matches_direct_solve_in_closed_box(closed_box, rho: float) -> None:
    tri, ff = closed_box
    p = len(tri)
    rng = np.random.default_rng(0)
    E = np.zeros((p, 3))
    E[: p // 6] = rng.random((p // 6, 3)) * [1.0, 2.0, 3.0]  # light on one face only
    albedo = np.full((p, 3), rho) * [1.0, 0.99, 0.98]
    direct = solve_radiosity(ff.F, albedo, E, method="direct")
    iterative = solve_radiosity(ff.F, albedo, E, method="gmres", tol=SOLVER_TOL)
    jacobi_needed = np.log(SOLVER_TOL * (1 - rho)) / np.log(rho)
    err = np.abs(iterative.B - direct.B).max(axis=0) / np.abs(direct.B).max(axis=0)
    print(
        f"rho={rho}: GMRES {iterative.iterations} iterations ({iterative.matvecs} matvecs), "
        f"bound {iterative.relative_error_bound}, error vs LU {err}, q={iterative.q}; "
        f"Jacobi would need ~{jacobi_needed:.0f} sweeps"
    )
    assert iterative.converged and iterative.method == "gmres"
    assert (err <= ITERATIVE_VS_DIRECT_RTOL).all()
    # The bound is a true bound: the actual error does not exceed it
    assert (
        np.abs(iterative.B - direct.B).max(axis=0) <= iterative.error_bound * 1.001 + 1e-12
    ).all()
    assert (direct.relative_error_bound <= SOLVER_TOL).all()


def test_jacobi_true_bound_where_the_step_size_test_lies(closed_box) -> None:
    tri, ff = closed_box
    E = np.ones(len(tri))
    E[::2] = 0.0
    rho = 0.95
    direct = solve_radiosity(ff.F, rho, E, method="direct")
    scale = np.abs(direct.B).max()
    # The naive test: stop when the step is below tol * |B|
    F = ff.F.astype(np.float64)
    b = rho * E
    x = b.copy()
    naive_sweeps = 0
    while True:
        x_next = b + rho * (F @ x)
        step = np.abs(x_next - x).max()
        x = x_next
        naive_sweeps += 1
        if step <= SOLVER_TOL * np.abs(x).max():
            break
    naive_err = np.abs(x - direct.B[:, 0]).max() / scale
    early = solve_radiosity(
        ff.F, rho, E, method="jacobi", max_iter=naive_sweeps, raise_on_failure=False
    )
    jac = solve_radiosity(ff.F, rho, E, method="jacobi", tol=SOLVER_TOL, max_iter=10_000)
    err = np.abs(jac.B - direct.B).max() / scale
    print(
        f"rho={rho}: step-size test stops after {naive_sweeps} sweeps with true error "
        f"{naive_err:.2e} (tol {SOLVER_TOL}); the bound there says "
        f"{early.relative_error_bound[0]:.2e}; "
        f"bounded Jacobi: {jac.iterations[0]} sweeps, bound {jac.relative_error_bound[0]:.2e}, "
        f"error {err:.2e}"
    )
    assert naive_err > 3 * SOLVER_TOL  # the step size understates the error ~ 1/(1 - rho)
    assert not early.converged and early.relative_error_bound[0] >= naive_err
    assert jac.converged and err <= SOLVER_TOL


def test_reports_non_convergence(closed_box) -> None:
    tri, ff = closed_box
    E = np.zeros(len(tri))
    E[:10] = 1.0
    with pytest.raises(RadiositySolverError, match="did not converge") as info:
        solve_radiosity(ff.F, 0.99, E, method="gmres", max_iter=2)
    sol = info.value.solution
    print(f"max_iter=2: {info.value}")
    assert not sol.converged
    assert (sol.iterations <= 2).all()
    assert (sol.relative_error_bound > SOLVER_TOL).all()
    assert np.isfinite(sol.B).all()
    quiet = solve_radiosity(ff.F, 0.99, E, method="jacobi", max_iter=2, raise_on_failure=False)
    assert not quiet.converged and (quiet.iterations == 2).all()


@pytest.mark.parametrize("rho", [0.3, 0.9])
def test_closed_box_uniform_albedo_textbook_closed_form(closed_box, rho: float) -> None:
    # Uniform E in a closed box of uniform albedo: B = rho E / (1 - rho) (every row sums to 1)
    tri, ff = closed_box
    E = np.full((len(tri), 3), [1.0, 0.5, 2.0])
    sol = solve_radiosity(ff.F, rho, E)
    expected = rho * E / (1 - rho)
    rel = np.abs(sol.B / expected - 1).max()
    # Allowed: the form factors' reported row-sum error, amplified by rho / (1 - rho)
    rowsum_err = np.abs(ff.F.sum(axis=1, dtype=np.float64) - 1).max() + Z_MAX * ff.row_stderr.max()
    allowed = rho / (1 - rho) * rowsum_err
    print(f"rho={rho}: max relative deviation {rel:.2e} (allowed {allowed:.2e}), {sol.method}")
    assert rel <= allowed


def test_rejects_bad_albedo_and_nan(closed_box) -> None:
    tri, ff = closed_box
    p = len(tri)
    names = ("floor", "walls")
    poly = np.where(np.arange(p) < 18, 0, 1)
    E = np.ones(p)
    rho = np.full(p, 0.5)
    rho[20] = 1.0
    with pytest.raises(RadiosityInputError, match=r"patch 20 \(polygon 1 'walls'\)"):
        solve_radiosity(ff.F, rho, E, polygon_of_patch=poly, polygon_names=names)
    rho[20] = -0.1
    with pytest.raises(RadiosityInputError, match="rho < 0 at patch 20"):
        solve_radiosity(ff.F, rho, E)
    with pytest.raises(RadiosityInputError, match="E has NaN"):
        solve_radiosity(ff.F, 0.5, np.where(np.arange(p) == 3, np.nan, 1.0))
    F = ff.F.copy()
    F[5, 7] = np.inf
    with pytest.raises(RadiosityInputError, match="F has NaN or inf at patch 5"):
        solve_radiosity(F, 0.5, E)
    F = ff.F.copy()
    F[5] *= 1.1
    with pytest.raises(RadiosityInputError, match="sum to 1.1"):
        solve_radiosity(F, 0.5, E)
    with pytest.raises(RadiosityInputError, match="square"):
        solve_radiosity(ff.F[:, :5], 0.5, E)
    with pytest.raises(RadiosityInputError, match="method"):
        solve_radiosity(ff.F, 0.5, E, method="cg")


def test_albedo_zero_and_nearly_one_are_bounded(closed_box) -> None:
    tri, ff = closed_box
    E = np.ones(len(tri))
    zero = solve_radiosity(ff.F, 0.0, E)
    assert (zero.B == 0).all() and zero.converged
    near_one = solve_radiosity(ff.F, 0.9999, E, method="gmres", tol=SOLVER_TOL)
    print(f"rho=0.9999: B mean {near_one.B.mean():.1f}, bound {near_one.relative_error_bound}")
    assert np.isfinite(near_one.B).all() and near_one.converged


def test_update_after_inserting_an_object(box_with_object) -> None:
    tri, ff = box_with_object
    p_new = len(tri)
    p_old = p_new - 12  # the object's 12 triangles are appended last
    # The old system: the room without the object's patches
    F_old = ff.F[:p_old, :p_old]
    E_old = np.zeros((p_old, 3))
    E_old[p_old // 6 : p_old // 3] = [3.0, 2.0, 1.0]  # light on one wall
    rho_old = np.full((p_old, 3), 0.8)
    old = solve_radiosity(F_old, rho_old, E_old, method="gmres", tol=SOLVER_TOL)
    # The new one: the object appended (own albedo and light), a shadow on 4 floor patches,
    # and some form factors changed
    E_new = np.concatenate([E_old, np.full((p_new - p_old, 3), 0.5)])
    E_new[:4] *= 0.5
    rho_new = np.concatenate([rho_old, np.full((p_new - p_old, 3), [0.2, 0.5, 0.8])])
    F_new = ff.F.copy()
    F_new[:6, p_old // 6 : p_old // 3] *= 0.9
    upd = update_radiosity(old.B, F_new, rho_new, E_new, tol=SOLVER_TOL)
    cold = solve_radiosity(F_new, rho_new, E_new, method="gmres", tol=SOLVER_TOL)
    ref = solve_radiosity(F_new, rho_new, E_new, method="direct")
    err = np.abs(upd.solution.B - ref.B).max() / np.abs(ref.B).max()
    print(
        f"update: {upd.solution.matvecs} matvecs warm vs {cold.matvecs} cold; error {err:.2e}; "
        f"max |dB| {np.abs(upd.dB[:p_old]).max():.3f} of max B {np.abs(ref.B).max():.3f}"
    )
    assert err <= ITERATIVE_VS_DIRECT_RTOL and upd.solution.converged
    assert upd.dB.shape == (p_new, 3)
    assert np.allclose(upd.dB[:p_old], upd.solution.B[:p_old] - old.B)
    assert np.allclose(upd.dB[p_old:], upd.solution.B[p_old:])
    assert upd.solution.matvecs.sum() <= cold.matvecs.sum()
    # A small change (a shadow on one patch only): correct, and no more products than cold
    E_shadow = E_old.copy()
    E_shadow[p_old // 6] *= 0.5
    small = update_radiosity(old.B, F_old, rho_old, E_shadow, tol=SOLVER_TOL)
    small_cold = solve_radiosity(F_old, rho_old, E_shadow, method="gmres", tol=SOLVER_TOL)
    print(f"one shadowed patch: {small.solution.matvecs} warm vs {small_cold.matvecs} cold")
    assert small.solution.converged
    assert small.solution.matvecs.sum() <= small_cold.matvecs.sum()
    ref_small = solve_radiosity(F_old, rho_old, E_shadow, method="direct")
    assert np.abs(small.solution.B - ref_small.B).max() <= SOLVER_TOL * np.abs(ref_small.B).max()
    with pytest.raises(RadiosityInputError, match="B_old"):
        update_radiosity(np.zeros((p_new + 1, 3)), F_new, rho_new, E_new)
