"""Patch values at patch vertices, and their linear interpolation at points on the patches.

The final gathering of Grosch, Müller, Kresse 2003 interpolates the radiosity of the patches
(constant over each) at points on the surfaces: each vertex gets the area-weighted mean of
the patches around it (:func:`vertex_radiosity`, polygons never share vertices, so nothing
bleeds across a crease), and a point on a patch the barycentric mix of its three vertices
(:func:`interpolate_at`, with Embree's barycentrics of a hit).
"""

from __future__ import annotations

import numpy as np

from relight.core.artifacts.patches import PatchError, Patches


def vertex_radiosity(patches: Patches, patch_values: np.ndarray) -> np.ndarray:
    """Area-weighted average of patch values at each vertex (for final-gathering interpolation).

    Parameters
    ----------
    patch_values : float array (P,) or (P, C), e.g. radiosity per RGB channel

    Returns
    -------
    float64 array (P_v,) or (P_v, C); vertices no patch touches get 0.
    """
    values = np.asarray(patch_values, dtype=np.float64)
    if values.shape[:1] != (len(patches),) or values.ndim > 2:
        raise PatchError(
            f"patch_values must be ({len(patches)},) or ({len(patches)}, C), got {values.shape}"
        )
    if not np.isfinite(values).all():
        raise PatchError("patch_values has non-finite entries")
    return patches.vertex_adjacency() @ values


def interpolate_at(
    patches: Patches,
    tri_index: np.ndarray,
    bary_u: np.ndarray,
    bary_v: np.ndarray,
    vertex_values: np.ndarray,
) -> np.ndarray:
    """Linear interpolation of vertex values at points on patches (Embree barycentrics).

    Parameters
    ----------
    tri_index : int array (N,), patch index (e.g. ``Hits.prim_id`` of a caster built on
        ``patches.vertices, patches.triangles``); must be a valid patch (no misses)
    bary_u, bary_v : float arrays (N,); the point is (1-u-v) v0 + u v1 + v v2
    vertex_values : float array (P_v,) or (P_v, C)

    Returns
    -------
    float64 array (N,) or (N, C).
    """
    idx = np.asarray(tri_index)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise PatchError(f"tri_index must be a 1-D integer array, got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(patches)):
        raise PatchError(
            f"tri_index must lie in [0, {len(patches)}), got [{idx.min()}, {idx.max()}]"
            " (misses, prim_id -1, must be removed first)"
        )
    u = np.asarray(bary_u, dtype=np.float64)
    v = np.asarray(bary_v, dtype=np.float64)
    if u.shape != idx.shape or v.shape != idx.shape:
        raise PatchError(f"bary_u, bary_v must have shape {idx.shape}, got {u.shape}, {v.shape}")
    values = np.asarray(vertex_values, dtype=np.float64)
    if values.shape[:1] != (patches.vertices.shape[0],):
        raise PatchError(
            f"vertex_values must have {patches.vertices.shape[0]} rows, got {values.shape}"
        )
    corner = np.asarray(patches.triangles)[idx]
    w = np.stack([1.0 - u - v, u, v], axis=1)
    if values.ndim == 1:
        return np.einsum("nk,nk->n", w, values[corner])
    return np.einsum("nk,nkc->nc", w, values[corner])
