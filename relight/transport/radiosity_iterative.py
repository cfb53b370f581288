"""The iterative solvers of one channel of (I - diag(rho) F) x = b, and its true error bound.

With ``q = max_i rho_i sum_j F_ij < 1`` the Neumann series bounds the error of any
approximation x~ by its residual: ``||x~ - x||_inf <= ||b - (I - diag(rho) F) x~||_inf /
(1 - q)`` (:mod:`relight.transport.radiosity_solver`, "Error bound"). Both solvers iterate
until that bound is at most ``tol * ||x~||_inf``: restarted, matrix-free GMRES, and Jacobi
sweeps x <- b + rho F x as the simple reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse.linalg import LinearOperator, gmres


@dataclass(frozen=True)
class Channel:
    """One channel's system (I - diag(rho) F) x = b.

    Attributes
    ----------
    F : float64 (P, P), form factors; rho : float64 (P,), albedo; b : float64 (P,), rho E
    q : float, max_i rho_i sum_j F_ij (< 1), the Neumann contraction factor
    """

    F: np.ndarray
    rho: np.ndarray
    b: np.ndarray
    q: float


def error_bound(ch: Channel, B_c: np.ndarray) -> tuple[float, float, float]:
    """(residual_inf, error_bound, relative_error_bound) of an approximation B_c."""
    r = ch.b - (B_c - ch.rho * (ch.F @ B_c))
    residual = float(np.abs(r).max())
    bound = residual / (1.0 - ch.q)
    scale = float(np.abs(B_c).max())
    rel = bound / scale if scale > 0 else (0.0 if bound == 0 else math.inf)
    return residual, bound, rel


def solve_gmres(
    ch: Channel, x0: np.ndarray, tol: float, max_iter: int, restart: int
) -> tuple[np.ndarray, int, int]:
    """GMRES on (I - diag(rho) F) x = b until the Neumann bound <= tol ||x||_inf.

    Returns (x, iterations, matvecs).
    """
    F, rho_c, b_c, q_c = ch.F, ch.rho, ch.b, ch.q
    p = b_c.shape[0]
    counter = {"matvecs": 0, "iterations": 0}

    def matvec(x: np.ndarray) -> np.ndarray:
        counter["matvecs"] += 1
        x = np.ravel(x)
        return x - rho_c * (F @ x)

    A = LinearOperator((p, p), matvec=matvec, dtype=np.float64)
    x = x0.copy()
    atol = math.inf
    while counter["iterations"] < max_iter:
        residual, bound, _rel = error_bound(ch, x)
        scale = float(np.abs(x).max()) or float(np.abs(b_c).max())
        if bound <= tol * float(np.abs(x).max()) or residual == 0.0:
            break
        # Ask GMRES for a 2-norm residual that makes the inf-norm bound hold (||r||_inf <= ||r||_2)
        atol = min(atol, 0.5 * tol * scale * (1.0 - q_c))
        before = counter["iterations"]
        left = max_iter - counter["iterations"]
        m = min(restart, left)

        def count(_pr_norm: float) -> None:
            counter["iterations"] += 1

        x, _info = gmres(
            A,
            b_c,
            x0=x,
            rtol=0.0,
            atol=atol,
            restart=m,
            maxiter=max(1, math.ceil(left / m)),
            callback=count,
            callback_type="pr_norm",
        )
        if counter["iterations"] == before:
            # GMRES's own (recursive) residual met atol but the true one does not: tighten
            atol *= 0.1
            if atol < 1e-300:
                break
    return x, counter["iterations"], counter["matvecs"]


def solve_jacobi(
    ch: Channel, x0: np.ndarray, tol: float, max_iter: int
) -> tuple[np.ndarray, int, int]:
    """Jacobi sweeps x <- b + rho F x until the Neumann bound <= tol ||x||_inf.

    The step x_{k+1} - x_k is the residual of x_k, so the bound costs nothing extra.
    Returns (x, sweeps, matvecs).
    """
    F, rho_c, b_c, q_c = ch.F, ch.rho, ch.b, ch.q
    x = x0.copy()
    for k in range(max_iter):
        x_next = b_c + rho_c * (F @ x)
        step = float(np.abs(x_next - x).max())
        x = x_next
        # Bound of x_{k+1}: its residual is at most q * step, so error <= q step / (1 - q)
        if q_c * step / (1.0 - q_c) <= tol * float(np.abs(x).max()) or step == 0.0:
            return x, k + 1, k + 1
    return x, max_iter, max_iter
