"""Triangle soups of simple shapes for the light-transport tests (no test functions here)."""

from __future__ import annotations

import numpy as np

from relight.transport.raycast import RayCaster


def grid_square(n: int, origin, du, dv) -> np.ndarray:
    """A parallelogram origin + [0,1] du + [0,1] dv as 2 n^2 triangles, normal du x dv."""
    origin, du, dv = (np.asarray(a, dtype=np.float64) for a in (origin, du, dv))
    tris = []
    for a in range(n):
        for b in range(n):
            p00 = origin + du * a / n + dv * b / n
            p10, p01, p11 = p00 + du / n, p00 + dv / n, p00 + (du + dv) / n
            tris += [[p00, p10, p11], [p00, p11, p01]]
    return np.array(tris)


def box(n: int, lo=(0.0, 0.0, 0.0), size=1.0, inward=True) -> np.ndarray:
    """The 6 faces of an axis-aligned cube, n x n squares each, normals in (or out)."""
    lo = np.asarray(lo, dtype=np.float64)
    faces = []
    for ax in range(3):
        u, v = np.zeros(3), np.zeros(3)
        u[(ax + 1) % 3], v[(ax + 2) % 3] = size, size
        for side in (0, 1):
            o = lo.copy()
            o[ax] += side * size
            g = grid_square(n, o, u, v)  # normal +ax
            faces.append(g[:, [0, 2, 1]] if (side == 1) == inward else g)
    return np.concatenate(faces)


def caster_of(tri: np.ndarray) -> RayCaster:
    """An Embree caster over a triangle soup (P, 3, 3), prim_id j = triangle j."""
    return RayCaster(tri.reshape(-1, 3), np.arange(tri.shape[0] * 3).reshape(-1, 3))
