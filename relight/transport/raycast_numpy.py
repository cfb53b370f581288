"""Reference ray caster in pure NumPy (Möller–Trumbore), the test twin of ``raycast.py``.

The Embree caster of :mod:`relight.transport.raycast` is what the pipeline uses (Grosch, Müller,
Kresse 2003: form factors, shadow rays and the view renderer are ray casts); this one
tests every ray against every triangle in float64, slowly and transparently, with the same
interface and conventions (unit-direction ``t`` in metres, Embree's barycentrics
hit = (1-u-v) v0 + u v1 + v v2, no back-face culling, a hit counts if tnear <= t <= tfar).
Both take their interface, argument checks and :class:`~relight.transport.ray_batches.Hits`
from :mod:`relight.transport.ray_batches` (pure NumPy), so this twin imports no ``embreex``.

``edge_tolerance`` (barycentric units, default 0) grows (> 0) or shrinks (< 0) every
triangle: a test casts with +tol and -tol to find the rays that pass within about
``tol`` x (triangle size) of an edge, where two correct casters may disagree.
"""

from __future__ import annotations

import numpy as np

from relight.transport.ray_batches import (
    Hits,
    RayBatch,
    RayQueries,
    face_normals_of,
    validate_mesh,
)

PAIRS_PER_CHUNK = 2_000_000
"""Ray-triangle pairs tested at once (bounds memory to ~0.5 GB of temporaries)."""

DET_EPS = 1e-14
"""|det| below this (m^2 scale) counts the ray parallel to the triangle."""


class NumpyRayCaster(RayQueries):
    """Brute-force Möller–Trumbore ray caster with the interface of ``RayCaster``.

    Parameters
    ----------
    vertices : float array (V, 3), metres
    faces : int array (F, 3)
    edge_tolerance : float, barycentric units; > 0 grows triangles, < 0 shrinks them
    """

    def __init__(
        self, vertices: np.ndarray, faces: np.ndarray, edge_tolerance: float = 0.0
    ) -> None:
        self.vertices, self.faces = validate_mesh(vertices, faces)
        self.face_normals = face_normals_of(self.vertices, self.faces)
        self.edge_tolerance = float(edge_tolerance)
        tri = self.vertices[self.faces]
        self._v0 = tri[:, 0]
        self._e1 = tri[:, 1] - tri[:, 0]
        self._e2 = tri[:, 2] - tri[:, 0]

    def _cast(
        self, o: np.ndarray, d: np.ndarray, tnear: np.ndarray, tfar: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """Nearest hit (t, prim, u, v; float64 / int64) of validated float64 rays."""
        n, f = o.shape[0], self._v0.shape[0]
        t_best = np.full(n, np.inf)
        prim = np.full(n, -1, dtype=np.int64)
        u_best = np.zeros(n)
        v_best = np.zeros(n)
        tol = self.edge_tolerance
        step = max(1, PAIRS_PER_CHUNK // f)
        for s in range(0, n, step):
            oc, dc = o[s : s + step, None, :], d[s : s + step, None, :]
            # Solve o + t d = v0 + u e1 + v e2 by Cramer's rule (Möller–Trumbore)
            p = np.cross(dc, self._e2[None])
            det = np.einsum("fk,rfk->rf", self._e1, p)
            ok = np.abs(det) > DET_EPS
            inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
            sv = oc - self._v0[None]
            u = np.einsum("rfk,rfk->rf", sv, p) * inv
            q = np.cross(sv, self._e1[None])
            v = np.einsum("rfk,rfk->rf", dc, q) * inv
            t = np.einsum("fk,rfk->rf", self._e2, q) * inv
            tn = tnear[s : s + step, None]
            tf = tfar[s : s + step, None]
            ok &= (u >= -tol) & (v >= -tol) & (u + v <= 1.0 + tol) & (t >= tn) & (t <= tf)
            t = np.where(ok, t, np.inf)
            # Keep the nearest hit of each ray
            j = np.argmin(t, axis=1)
            r = np.arange(t.shape[0])
            tj = t[r, j]
            hit = np.isfinite(tj)
            sl = slice(s, s + t.shape[0])
            t_best[sl] = tj
            prim[sl] = np.where(hit, j, -1)
            u_best[sl] = np.where(hit, u[r, j], 0.0)
            v_best[sl] = np.where(hit, v[r, j], 0.0)
        return t_best, prim, u_best, v_best

    def _intersect(self, batch: RayBatch) -> Hits:
        """Closest hit of each ray of a checked batch, every triangle tested in float64."""
        t, prim, u, v = self._cast(*batch.validated())
        return Hits(
            t=t.astype(np.float32),
            prim_id=prim,
            u=u.astype(np.float32),
            v=v.astype(np.float32),
        )

    def _occluded(self, batch: RayBatch) -> np.ndarray:
        """bool (N,): True where a triangle lies on the ray within ``[tnear, tfar]``."""
        return self._intersect(batch).prim_id >= 0


__all__ = ["NumpyRayCaster"]
