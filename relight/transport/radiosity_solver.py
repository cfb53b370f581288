"""Radiosity solver: B = rho (E + F B) per RGB channel, with a true error bound.

The forward half of Grosch, Müller, Kresse 2003 ("Inverse lighting for photorealistic object
insertion", section 2.1): every patch's radiosity is its reflectance times the irradiance it
receives, directly from the light (``E``, :mod:`relight.transport.direct_light`) and from
every other patch through the form factors ``F``. In the bundle's radiance convention a
diffuse patch shows L = rho/pi (I cos(theta) / r^2 + E_indirect), so with
B = pi L and E_indirect = sum_j F_ij B_j::

    B = rho (E + F B)   <=>   (I - diag(rho) F) B = rho E          (one system per channel)

=====================  ===================================================================
``F``                  float (P, P), F[i, j] = form factor from patch i to patch j, rows <= 1
``rho``                float (P, 3), (P,) or scalar: diffuse albedo in [0, 1)
``E``                  float (P, 3), (P,) or scalar: direct irradiance, photo radiance units
``B``                  float64 (P, 3), radiosity = pi x radiance, photo radiance units
``tol``                relative accuracy asked for: ``error_bound <= tol * max|B|``
=====================  ===================================================================

Error bound
-----------
The step size of an iteration (or GMRES's own residual test relative to ``b``) understates the
error of a nearly closed, nearly white scene by about 1/(1 - rho). This module bounds the true
error instead: with ``q = max_i rho_i * sum_j F_ij < 1`` the Neumann series gives
``||(I - diag(rho) F)^-1||_inf <= 1 / (1 - q)``, so for any approximation B~ with residual
``r = rho E - (I - diag(rho) F) B~``::

    ||B~ - B||_inf <= ||r||_inf / (1 - q)

and the solvers iterate until that bound is at most ``tol * ||B~||_inf``. Both the direct
(LU) and the iterative (GMRES, Jacobi) paths report it.

Solvers
-------
``direct`` (LU of I - diag(rho) F, float64) while P <= ``direct_max_patches``; ``gmres``
(matrix-free, restarted, warm-startable) beyond; ``jacobi`` (B <- rho (E + F B)) as the simple
reference (both in :mod:`relight.transport.radiosity_iterative`). :func:`update_radiosity`
re-solves a changed system (patches appended, E or F changed) by GMRES started from the cached
solution, to the same true error bound.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from relight.transport.radiosity_iterative import Channel, error_bound, solve_gmres, solve_jacobi

logger = logging.getLogger(__name__)

DIRECT_MAX_PATCHES = 6000
"""Default largest system solved by LU (3 LUs of a 6000^2 float64 matrix: ~0.3 GB each)."""

ROWSUM_TOLERANCE = 1e-3
"""A row of F may sum to at most 1 + this (Monte Carlo noise); more is an input error."""

GMRES_RESTART = 100
"""Krylov subspace size between GMRES restarts."""


class RadiosityInputError(ValueError):
    """The radiosity system is malformed (shapes, NaN, albedo outside [0, 1), rows of F > 1)."""


class RadiositySolverError(ValueError):
    """The solver stopped before its error bound reached the tolerance asked for.

    Attributes
    ----------
    solution : RadiositySolution
        The best approximation reached, with its residual and (too large) error bound.
    """

    def __init__(self, message: str, solution: RadiositySolution) -> None:
        super().__init__(message)
        self.solution = solution


@dataclass(frozen=True)
class RadiositySolution:
    """A solved (or partly solved) radiosity system.

    Attributes
    ----------
    B : float64 (P, 3)
        Radiosity (pi x radiance) per patch and RGB channel, photo radiance units.
    residual : float64 (3,)
        ``||rho E - (I - diag(rho) F) B||_inf`` per channel, recomputed in float64.
    error_bound : float64 (3,)
        Bound on ``||B - B_exact||_inf`` per channel: ``residual / (1 - q)``.
    relative_error_bound : float64 (3,)
        ``error_bound / ||B||_inf`` per channel (0 where B is 0 and the bound is 0).
    q : float64 (3,)
        ``max_i rho_i sum_j F_ij`` per channel: the Neumann contraction factor (< 1).
    iterations : int64 (3,)
        Iterations per channel (GMRES inner iterations, Jacobi sweeps, 0 for LU).
    matvecs : int64 (3,)
        Products with F per channel (0 for LU).
    converged : bool
        Every channel's relative error bound is <= ``tol``.
    method : str
        ``"direct"``, ``"gmres"`` or ``"jacobi"``.
    tol : float
        The relative tolerance asked for.
    """

    B: np.ndarray
    residual: np.ndarray
    error_bound: np.ndarray
    relative_error_bound: np.ndarray
    q: np.ndarray
    iterations: np.ndarray
    matvecs: np.ndarray
    converged: bool
    method: str
    tol: float


@dataclass(frozen=True)
class RadiosityUpdate:
    """The re-solved system of :func:`update_radiosity` and its change from the cached one.

    Attributes
    ----------
    solution : RadiositySolution
        The new system's solution, with its own error bound.
    dB : float64 (P_new, 3)
        ``solution.B - [B_old; 0]``: the change of radiosity (appended patches: their whole B).
    """

    solution: RadiositySolution
    dB: np.ndarray


def _where(i: int, polygon_of_patch: np.ndarray | None, polygon_names: Sequence[str] | None) -> str:
    """'patch 12 (polygon 3 'floor')' for messages."""
    if polygon_of_patch is None:
        return f"patch {i}"
    k = int(polygon_of_patch[i])
    name = f" {polygon_names[k]!r}" if polygon_names is not None and k < len(polygon_names) else ""
    return f"patch {i} (polygon {k}{name})"


def _per_channel(name: str, value: np.ndarray, p: int) -> np.ndarray:
    """A scalar, (P,), (P, 1) or (P, 3) as float64 (P, 3)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full((p, 1), float(arr))
    if arr.ndim == 1 and arr.shape[0] == p:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] != p or arr.shape[1] not in (1, 3):
        raise RadiosityInputError(f"{name} must have shape ({p},) or ({p}, 3), got {arr.shape}")
    return np.ascontiguousarray(np.broadcast_to(arr, (p, 3)))


def validate_system(
    F: np.ndarray,
    rho: np.ndarray,
    E: np.ndarray,
    polygon_of_patch: np.ndarray | None = None,
    polygon_names: Sequence[str] | None = None,
    rowsum_tolerance: float = ROWSUM_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check a radiosity system and return it as float64 arrays.

    Parameters
    ----------
    F : float array (P, P), form factors, finite, >= 0, rows summing to <= 1 + tolerance
    rho : float array (P, 3) or (P,), albedo in [0, 1)
    E : float array (P, 3) or (P,), direct irradiance, finite
    polygon_of_patch : optional int array (P,), for messages
    polygon_names : optional names of the polygons, for messages

    Returns
    -------
    F float64 (P, P), rho (P, 3), E (P, 3), q float64 (3,) the Neumann factor per channel.

    Raises
    ------
    RadiosityInputError
        Naming the first offending patch (and polygon): wrong shapes, NaN/inf, rho >= 1 or < 0,
        negative F, a row of F summing to more than 1 + ``rowsum_tolerance``.
    """
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[0] != F.shape[1]:
        raise RadiosityInputError(f"F must be a square (P, P) matrix, got shape {F.shape}")
    p = F.shape[0]
    if p == 0:
        raise RadiosityInputError("the radiosity system has no patches")
    F = np.asarray(F, dtype=np.float64)
    rho = _per_channel("rho", rho, p)
    E = _per_channel("E", E, p)
    loc = lambda i: _where(i, polygon_of_patch, polygon_names)  # noqa: E731

    # Reject non-finite input before anything is computed from it
    for name, arr in (("F", F), ("rho", rho), ("E", E)):
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.argwhere(bad)[0][0])
            raise RadiosityInputError(f"{name} has NaN or inf at {loc(i)}: {arr[i]}")
    if (rho < 0).any():
        i, c = np.argwhere(rho < 0)[0]
        raise RadiosityInputError(f"albedo rho < 0 at {loc(int(i))}, channel {c}: {rho[i, c]}")
    if (rho >= 1).any():
        i, c = np.argwhere(rho >= 1)[0]
        raise RadiosityInputError(
            f"albedo rho >= 1 at {loc(int(i))}, channel {c}: {rho[i, c]} (a diffuse surface "
            "reflects less than it receives; rho = 1 in a closed scene has no finite solution)"
        )
    if (F < 0).any():
        i, j = np.argwhere(F < 0)[0]
        raise RadiosityInputError(f"form factor F[{i}, {j}] = {F[i, j]} < 0 at {loc(int(i))}")
    rowsum = F.sum(axis=1)
    if (rowsum > 1 + rowsum_tolerance).any():
        i = int(np.argmax(rowsum))
        raise RadiosityInputError(
            f"form factors of {loc(i)} sum to {rowsum[i]:.6f} > 1 + {rowsum_tolerance}: "
            "overlapping patches or a form-factor error"
        )
    q = (rho * rowsum[:, None]).max(axis=0)
    if (q >= 1).any():
        c = int(np.argmax(q))
        i = int(np.argmax(rho[:, c] * rowsum))
        raise RadiosityInputError(
            f"rho * rowsum(F) = {q[c]:.6f} >= 1 at {loc(i)}, channel {c}: "
            "the system has no error bound (rows of F summing to > 1 with rho near 1)"
        )
    return F, rho, E, q


def solve_radiosity(
    F: np.ndarray,
    rho: np.ndarray,
    E: np.ndarray,
    *,
    method: str = "auto",
    tol: float = 1e-6,
    max_iter: int = 2000,
    direct_max_patches: int = DIRECT_MAX_PATCHES,
    restart: int = GMRES_RESTART,
    B0: np.ndarray | None = None,
    polygon_of_patch: np.ndarray | None = None,
    polygon_names: Sequence[str] | None = None,
    raise_on_failure: bool = True,
) -> RadiositySolution:
    """Solve B = rho (E + F B) per RGB channel, to a guaranteed relative accuracy.

    Parameters
    ----------
    F : float array (P, P)
        Form factors (patch i to patch j), >= 0, rows summing to <= 1.
    rho : float array (P, 3) or (P,)
        Diffuse albedo in [0, 1) per patch and channel.
    E : float array (P, 3) or (P,)
        Direct irradiance per patch, photo radiance units.
    method : "auto", "direct", "gmres" or "jacobi"
        "auto" is "direct" for P <= ``direct_max_patches``, else "gmres". A channel whose
        rho, E (and B0) equal an earlier channel's is solved once and copied.
    tol : float
        Relative accuracy: stop when ``error_bound <= tol * max|B|`` in every channel.
    max_iter : int
        Most iterations per channel (GMRES inner iterations or Jacobi sweeps).
    restart : int
        GMRES restart length.
    B0 : optional float array (P, 3)
        Starting guess for the iterative methods (a cached solution); default rho E.
    polygon_of_patch, polygon_names : optional, to name patches in error messages.
    raise_on_failure : bool
        Raise :class:`RadiositySolverError` when the bound misses ``tol`` (else return the
        solution with ``converged=False``).

    Returns
    -------
    RadiositySolution

    Raises
    ------
    RadiosityInputError
        Malformed system (see :func:`validate_system`).
    RadiositySolverError
        The iteration limit was reached before the error bound met ``tol``.
    """
    _check_options(tol, max_iter)
    F, rho, E, q = validate_system(F, rho, E, polygon_of_patch, polygon_names)
    p = F.shape[0]
    if method == "auto":
        method = "direct" if p <= direct_max_patches else "gmres"
    if method not in ("direct", "gmres", "jacobi"):
        raise RadiosityInputError(f"method must be auto, direct, gmres or jacobi, got {method!r}")
    b = rho * E
    solution = _solve_channels(
        F, rho, b, q, _start_guess(B0, b, p), _Solver(method, tol, max_iter, restart)
    )
    _report(solution, p, raise_on_failure)
    return solution


@dataclass(frozen=True)
class _Solver:
    """How each channel is solved: ``method`` (direct, gmres, jacobi), the relative tolerance,
    the iteration limit and GMRES's restart length."""

    method: str
    tol: float
    max_iter: int
    restart: int


def _solve_channels(
    F: np.ndarray, rho: np.ndarray, b: np.ndarray, q: np.ndarray, B0: np.ndarray, solver: _Solver
) -> RadiositySolution:
    """Solve the three channels (a channel equal to an earlier one is copied) and bound
    each one's true error from its recomputed residual."""
    p = F.shape[0]
    B = np.empty((p, 3))
    iterations = np.zeros(3, np.int64)
    matvecs = np.zeros(3, np.int64)
    residual = np.zeros(3)
    bound = np.zeros(3)
    rel = np.zeros(3)
    for c in range(3):
        # A channel identical to an earlier one (grey albedo and light) is that solution
        k = _same_channel(rho, b, B0, c)
        if k is not None:
            B[:, c], iterations[c], matvecs[c] = B[:, k], iterations[k], matvecs[k]
            residual[c], bound[c], rel[c] = residual[k], bound[k], rel[k]
            continue
        ch = Channel(F, rho[:, c], b[:, c], q[c])
        B[:, c], iterations[c], matvecs[c] = _solve_channel(ch, B0[:, c], solver)
        residual[c], bound[c], rel[c] = error_bound(ch, B[:, c])
    return RadiositySolution(
        B=B,
        residual=residual,
        error_bound=bound,
        relative_error_bound=rel,
        q=q,
        iterations=iterations,
        matvecs=matvecs,
        converged=bool((rel <= solver.tol).all()),
        method=solver.method,
        tol=float(solver.tol),
    )


def _check_options(tol: float, max_iter: int) -> None:
    """:class:`RadiosityInputError` for a tolerance or iteration limit out of range."""
    if not (tol > 0 and math.isfinite(tol)):
        raise RadiosityInputError(f"tol must be a positive finite number, got {tol}")
    if max_iter < 1:
        raise RadiosityInputError(f"max_iter must be >= 1, got {max_iter}")


def _start_guess(B0: np.ndarray | None, b: np.ndarray, p: int) -> np.ndarray:
    """The iterative methods' start, float64 (P, 3): ``B0`` if given, else rho E."""
    if B0 is None:
        return b.copy()
    B0 = np.asarray(B0, dtype=np.float64)
    if B0.shape != (p, 3) or not np.isfinite(B0).all():
        raise RadiosityInputError(f"B0 must be a finite ({p}, 3) array, got {B0.shape}")
    return B0


def _same_channel(rho: np.ndarray, b: np.ndarray, B0: np.ndarray, c: int) -> int | None:
    """The first channel before ``c`` whose rho, rho E and start equal channel c's, or None."""
    for k in range(c):
        if (
            np.array_equal(rho[:, k], rho[:, c])
            and np.array_equal(b[:, k], b[:, c])
            and np.array_equal(B0[:, k], B0[:, c])
        ):
            return k
    return None


def _solve_channel(ch: Channel, x0: np.ndarray, solver: _Solver) -> tuple[np.ndarray, int, int]:
    """One channel by LU, GMRES or Jacobi: (x, iterations, matvecs)."""
    if solver.method == "direct":
        A = np.eye(ch.b.shape[0]) - ch.rho[:, None] * ch.F
        return scipy.linalg.lu_solve(scipy.linalg.lu_factor(A, check_finite=False), ch.b), 0, 0
    if solver.method == "gmres":
        return solve_gmres(ch, x0, solver.tol, solver.max_iter, solver.restart)
    return solve_jacobi(ch, x0, solver.tol, solver.max_iter)


def _report(solution: RadiositySolution, p: int, raise_on_failure: bool) -> None:
    """Log the solve; :class:`RadiositySolverError` if it missed its tolerance and should
    raise."""
    method, rel, tol = solution.method, solution.relative_error_bound, solution.tol
    q, iterations, residual = solution.q, solution.iterations, solution.residual
    logger.info(
        "radiosity %s: P=%d, q=%s, iterations=%s, relative error bound=%s",
        method,
        p,
        np.round(q, 6),
        iterations,
        rel,
    )
    if not solution.converged and raise_on_failure:
        raise RadiositySolverError(
            f"radiosity ({method}, P={p}) did not converge: relative error bound {rel} > tol "
            f"{tol} after {iterations} iterations (residual {residual}, Neumann factor q={q}; "
            "raise max_iter, or albedo near 1 makes the system slow)",
            solution,
        )


def update_radiosity(
    B_old: np.ndarray,
    F: np.ndarray,
    rho: np.ndarray,
    E: np.ndarray,
    *,
    tol: float = 1e-6,
    max_iter: int = 2000,
    restart: int = GMRES_RESTART,
    polygon_of_patch: np.ndarray | None = None,
    polygon_names: Sequence[str] | None = None,
    raise_on_failure: bool = True,
) -> RadiosityUpdate:
    """Re-solve a changed radiosity system starting from a cached solution.

    The new system may append patches after the old ones (an inserted object), change E of
    some patches (new shadows) and change entries of F (occlusion by the object). GMRES is
    started from ``[B_old; B0_new]``, i.e. it solves (I - diag(rho) F') dB = residual of the old
    solution in the new system, to the same true error bound as :func:`solve_radiosity`;
    the appended patches start from one gather of the cached solution,
    B0_new = rho (E + F[new, old] B_old). A warm start saves about log(|B| / |dB|) / log(rate)
    GMRES iterations, a few at most: GMRES's early iterations are not a fixed-rate
    contraction, so a small residual still needs most of the Krylov space (measured: 12-13
    matrix-vector products warm vs 13-14 cold on a 120-patch box). The product count is the
    cost; at a few thousand patches a cold solve is itself well under a second.

    Parameters
    ----------
    B_old : float array (P_old, 3)
        The cached solution of the old system (its first P_old patches are the new system's).
    F, rho, E : the new system, (P, P), (P, 3)|(P,), (P, 3)|(P,) with P >= P_old.
    tol, max_iter, restart, polygon_of_patch, polygon_names, raise_on_failure :
        As in :func:`solve_radiosity`.

    Returns
    -------
    RadiosityUpdate
    """
    B_old = np.asarray(B_old, dtype=np.float64)
    p = np.asarray(F).shape[0]
    if B_old.ndim != 2 or B_old.shape[1] != 3 or B_old.shape[0] > p:
        raise RadiosityInputError(
            f"B_old must be (P_old, 3) with P_old <= {p} new patches, got {B_old.shape}"
        )
    p_old = B_old.shape[0]
    rho3 = _per_channel("rho", rho, p)
    E3 = _per_channel("E", E, p)
    # Start appended patches from one gather of the cached radiosity: rho (E + F B_old)
    F_new_old = np.asarray(F[p_old:, :p_old], dtype=np.float64)
    B0_new = rho3[p_old:] * (E3[p_old:] + F_new_old @ B_old)
    if not np.isfinite(B0_new).all():
        raise RadiosityInputError("E, rho or F of the appended patches is not finite")
    B0 = np.concatenate([B_old, B0_new], axis=0)
    solution = solve_radiosity(
        F,
        rho3,
        E3,
        method="gmres",
        tol=tol,
        max_iter=max_iter,
        restart=restart,
        B0=B0,
        polygon_of_patch=polygon_of_patch,
        polygon_names=polygon_names,
        raise_on_failure=raise_on_failure,
    )
    dB = solution.B.copy()
    dB[:p_old] -= B_old
    return RadiosityUpdate(solution=solution, dB=dB)
