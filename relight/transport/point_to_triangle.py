"""The analytic form factor from a differential area to a triangle (Lambert's contour integral).

Near patch pairs of the form factors of Grosch, Müller, Kresse 2003 (section 2.1) are
estimated with the exact unoccluded form factor from each sample point x on patch i to the
whole triangle j (times the visibility of a point y on j), because the point-to-point kernel
cos cos / (pi r^2) is nearly singular there. For a polygon P seen from x with unit normal n,
Lambert's formula is::

    F(x -> P) = |sum over the edges (a, b) of P of  n . unit(R_a x R_b) angle(R_a, R_b)| / (2 pi)

with R the vertices relative to x. A triangle that crosses the tangent plane of x is first
clipped to the half-space above it (Sutherland-Hodgman), the clip edge becoming part of the
contour. Patches are one-sided: a point behind the triangle's plane sees its back and gets 0.
"""

from __future__ import annotations

import math

import numpy as np


def _edge_term(Ra: tuple, Rb: tuple, n: tuple) -> np.ndarray:
    """n . unit(Ra x Rb) x angle(Ra, Rb): one edge of Lambert's contour integral.

    Ra, Rb, n: tuples of three float64 (K,) component arrays. Returns (K,).
    """
    cx = Ra[1] * Rb[2] - Ra[2] * Rb[1]
    cy = Ra[2] * Rb[0] - Ra[0] * Rb[2]
    cz = Ra[0] * Rb[1] - Ra[1] * Rb[0]
    length = np.sqrt(cx * cx + cy * cy + cz * cz)
    angle = np.arctan2(length, Ra[0] * Rb[0] + Ra[1] * Rb[1] + Ra[2] * Rb[2])
    ok = length > 1e-30
    return (
        np.where(ok, (n[0] * cx + n[1] * cy + n[2] * cz) / np.where(ok, length, 1.0), 0.0) * angle
    )


def _clip_to_hemisphere(R: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Triangles clipped to h > 0 (Sutherland-Hodgman), as quads (K, 4, 3) relative vertices.

    R: float64 (K, 3, 3) vertices relative to the points; h: (K, 3) heights above the tangent
    planes, at least one > 0. A clipped triangle keeps 3 vertices (the 4th repeats the 1st,
    a zero-length edge) or gets 4.
    """
    k = R.shape[0]
    slots = np.zeros((k, 6, 3))
    valid = np.zeros((k, 6), bool)
    inside = h > 0
    for a in range(3):
        b = (a + 1) % 3
        ia, ib = inside[:, a], inside[:, b]
        dh = h[:, a] - h[:, b]
        t = np.where(ia != ib, h[:, a] / np.where(dh != 0, dh, 1.0), 0.0)
        slots[:, 2 * a] = R[:, a]
        valid[:, 2 * a] = ia
        slots[:, 2 * a + 1] = R[:, a] + t[:, None] * (R[:, b] - R[:, a])
        valid[:, 2 * a + 1] = ia != ib
    # Compact the emitted vertices, in order, into the first slots
    order = np.argsort(~valid, axis=1, kind="stable")[:, :4]
    quad = np.take_along_axis(slots, order[:, :, None], axis=1)
    three = valid.sum(axis=1) == 3
    quad[three, 3] = quad[three, 0]
    return quad


def _contour(P: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Lambert's contour sum over closed polygons P (K, V, 3) seen from the origin. (K,)"""
    total = np.zeros(P.shape[0])
    nc = tuple(n[:, c] for c in range(3))
    for a in range(P.shape[1]):
        b = (a + 1) % P.shape[1]
        total += _edge_term(
            tuple(P[:, a, c] for c in range(3)), tuple(P[:, b, c] for c in range(3)), nc
        )
    return total


def _point_in_quad(origin: np.ndarray, quad: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform point (K, 3) in each quad (K, 4, 3) of vertices relative to ``origin``
    (K, 3), in the frame of ``origin`` (its fan triangles 012, 023 chosen by area)."""
    a1 = 0.5 * np.linalg.norm(np.cross(quad[:, 1] - quad[:, 0], quad[:, 2] - quad[:, 0]), axis=1)
    a2 = 0.5 * np.linalg.norm(np.cross(quad[:, 2] - quad[:, 0], quad[:, 3] - quad[:, 0]), axis=1)
    u = rng.random((quad.shape[0], 3))
    second = u[:, 0] * (a1 + a2) < a2
    v1 = np.where(second[:, None], quad[:, 2], quad[:, 1])
    v2 = np.where(second[:, None], quad[:, 3], quad[:, 2])
    s = np.sqrt(u[:, 1:2])
    return origin + (1 - s) * quad[:, 0] + s * (1 - u[:, 2:]) * v1 + s * u[:, 2:] * v2


def point_to_triangle_with_targets(
    x: np.ndarray,
    nx: np.ndarray,
    tri: np.ndarray,
    tri_normals: np.ndarray,
    y: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Point-to-triangle form factors, and shadow-ray targets inside what each point sees.

    Parameters
    ----------
    x, nx : float64 (K, 3), the points (metres) and their unit normals
    tri : float64 (K, 3, 3) metres; tri_normals : float64 (K, 3) their unit normals
    y : optional float64 (K, 3), visibility targets on the triangles; where a triangle
        crosses the tangent plane of x, its target is redrawn (with ``rng``) inside the part
        above the plane, so that the shadow ray tests the part the form factor counts
    rng : numpy Generator, needed with ``y``

    Returns
    -------
    f : float64 (K,) in [0, 1]
    y : float64 (K, 3) (a copy where targets were redrawn), or None without ``y``
    """
    R = tri - x[:, None, :]
    h = np.einsum("kvj,kj->kv", R, nx)
    above = h > 0
    whole = above.all(axis=1)
    total = np.where(whole, _contour(R, nx), 0.0)
    # Triangles crossing the tangent plane: clip them to the hemisphere first
    cut = np.flatnonzero(~whole & above.any(axis=1))
    if cut.size:
        quad = _clip_to_hemisphere(R[cut], h[cut])
        total[cut] = _contour(quad, nx[cut])
        if y is not None:
            # Aim the shadow rays inside the clipped part
            y = y.copy()
            y[cut] = _point_in_quad(x[cut], quad, rng)
    # One-sided: a point behind the triangle's plane sees its back
    facing = -np.einsum("kj,kj->k", R[:, 0], tri_normals) > 0
    f = np.where(facing, np.minimum(np.abs(total) / (2.0 * math.pi), 1.0), 0.0)
    return f, y


def point_to_triangle_form_factor(
    points: np.ndarray, normals: np.ndarray, triangles: np.ndarray, triangle_normals: np.ndarray
) -> np.ndarray:
    """Unoccluded form factor from differential areas to triangles (Lambert's formula).

    F = |sum_edges n . unit(R_a x R_b) angle(R_a, R_b)| / (2 pi) over the triangle clipped
    to the half-space above the point's tangent plane (the clip edge included); 0 when the
    point is behind the triangle's plane (one-sided patches).

    Parameters
    ----------
    points : float (K, 3) metres; normals : float (K, 3) unit normals at the points
    triangles : float (K, 3, 3) metres; triangle_normals : float (K, 3) their unit normals

    Returns
    -------
    float64 (K,) in [0, 1].
    """
    f, _ = point_to_triangle_with_targets(
        np.asarray(points, dtype=np.float64),
        np.asarray(normals, dtype=np.float64),
        np.asarray(triangles, dtype=np.float64),
        np.asarray(triangle_normals, dtype=np.float64),
    )
    return f
