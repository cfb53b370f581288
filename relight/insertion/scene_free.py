"""Pixels the real scene cannot shadow: their shadow rays need not be cast at the scene again.

Grosch, Müller, Kresse 2003 (section 3.2) recompute only the pixels an inserted object may
shadow, and cast their shadow rays at the objects and at the real scene. A pixel none of whose
shadow rays to the light's box a scene triangle can meet needs only the rays at the objects:
the scene cannot block them. The triangles are culled down the pixel-shaft hierarchy
(:mod:`relight.insertion.shaft_hierarchy`) with Haines & Wallace's shafts
(:mod:`relight.insertion.shafts`) and, at the pixels, with each pixel's own shaft and the
triangle's plane. Conservative: a pixel is called free only if every triangle is dropped.

=====================  ============================================================
``scene_free_pixels``  bool (H, W): no scene triangle can block a shadow ray of the pixel
=====================  ============================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relight.insertion.shaft_hierarchy import ShaftHierarchy, child_nodes
from relight.insertion.shafts import ShaftError, check_triangles, make_shafts, pairs_outside

PAIRS_PER_BATCH = 50_000
"""(node or pixel, triangle) pairs tested per NumPy batch by :func:`scene_free_pixels`."""


def scene_free_pixels(
    hierarchy: ShaftHierarchy,
    triangles: np.ndarray,
    normals: np.ndarray,
    ray_offset_m: float,
) -> np.ndarray:
    """bool (H, W): pixels none of whose shadow rays to the light's box a triangle can meet.

    A pixel's shadow rays run from ``o = x + ray_offset_m n`` (x its point, n its unit
    normal) to points of the light's box, so a triangle can block one only if it meets the
    hull of the pixel's padded point and the light's padded box. The triangles are walked
    down the hierarchy with the node shafts (a triangle outside a node's shaft is outside its
    pixels' shafts); at the pixels, a triangle is dropped if it lies outside the pixel's own
    shaft, or if its plane has ``o`` and the whole light box strictly on one side (by a
    quarter of the offset: embree's float32 round-off is far smaller), which is how a pixel's
    own polygon (and any surface behind it) leaves it. Conservative: a pixel is free only if
    every triangle is dropped, so the update may skip its scene rays exactly (the insertion,
    :func:`relight.insertion.shadow_rays.direct_change`).

    Parameters
    ----------
    hierarchy : ShaftHierarchy over the pixels' points (its light box and padding)
    triangles : float (T, 3, 3), world metres: the scene's triangles
    normals : float (H, W, 3): the pixels' normals (made unit here, as the update does)
    ray_offset_m : float >= 0, metres, at most the hierarchy's padding: the rays' offset

    Returns
    -------
    bool (H, W), False where the pixel sees nothing.
    """
    tri = check_triangles(triangles, "triangles")
    eps = float(ray_offset_m)
    if not (0 <= eps <= hierarchy.pad_m):
        raise ShaftError(f"ray offset {eps} m must lie in [0, the padding {hierarchy.pad_m} m]")
    H, W = hierarchy.shape
    planes = _TrianglePlanes.of(tri, hierarchy, margin=max(0.25 * eps, 1e-6))
    node, t_idx = _triangles_at_leaves(hierarchy, tri)
    pix, t_idx = _pixel_pairs(hierarchy, node, t_idx)
    blocked = _blocked_pixels(hierarchy, planes, normals, pix, t_idx, eps)
    valid = np.asarray(hierarchy.valid).reshape(-1)
    return (valid & ~blocked).reshape(H, W)


@dataclass(frozen=True)
class _TrianglePlanes:
    """The scene's triangles (T, 3, 3) and their planes ``n . x = d`` (n unit, 0 for a
    degenerate triangle), with the side of each plane the whole light box lies on by more
    than ``margin`` metres (+1, -1, or 0: neither, or no plane)."""

    tri: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    light_side: np.ndarray
    margin: float

    @classmethod
    def of(cls, tri: np.ndarray, hierarchy: ShaftHierarchy, margin: float) -> _TrianglePlanes:
        plane_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.sqrt((plane_n * plane_n).sum(axis=1))
        plane_n = np.divide(
            plane_n, length[:, None], out=np.zeros_like(plane_n), where=length[:, None] > 0
        )
        plane_d = (plane_n * tri[:, 0]).sum(axis=1)
        corners = np.array(
            [
                [(hierarchy.light_min, hierarchy.light_max)[s][a] for a, s in enumerate(c)]
                for c in np.ndindex(2, 2, 2)
            ]
        )
        s_light = corners @ plane_n.T - plane_d  # (8, T)
        light_side = np.where(s_light.min(axis=0) > margin, 1.0, 0.0) - np.where(
            s_light.max(axis=0) < -margin, 1.0, 0.0
        )
        light_side[length <= 0] = 0.0  # a degenerate triangle has no plane to separate with
        return cls(tri, plane_n, plane_d, light_side, margin)


def _triangles_at_leaves(
    hierarchy: ShaftHierarchy, tri: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Walk the triangles (T, 3, 3) down the hierarchy: the (leaf node, triangle) pairs,
    int64 (P,) x 2, whose triangle meets the shaft of the leaf and of every node above it."""
    node = np.zeros(tri.shape[0], np.int64)
    t_idx = np.arange(tri.shape[0])
    for k in range(hierarchy.levels - 1, -1, -1):
        lo = hierarchy.level_min[k].reshape(-1, 3)
        hi = hierarchy.level_max[k].reshape(-1, 3)
        live = np.flatnonzero(lo[node, 0] <= hi[node, 0])
        node, t_idx = node[live], t_idx[live]
        keep = np.zeros(node.size, bool)
        for s in range(0, node.size, PAIRS_PER_BATCH):
            sl = slice(s, s + PAIRS_PER_BATCH)
            shafts = hierarchy.level_shafts(k).take(node[sl])
            keep[sl] = ~pairs_outside(shafts, tri[t_idx[sl]])
        node, t_idx = node[keep], t_idx[keep]
        if k > 0:
            # Pass each pair on to the node's children
            w_k = hierarchy.level_min[k].shape[1]
            child_shape = hierarchy.level_min[k - 1].shape[:2]
            r, c, ok = child_nodes(*np.divmod(node, w_k), child_shape)
            t_idx = np.repeat(t_idx, 4)
            node, t_idx = r[ok] * child_shape[1] + c[ok], t_idx[ok]
    return node, t_idx


def _pixel_pairs(
    hierarchy: ShaftHierarchy, node: np.ndarray, t_idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The (pixel, triangle) pairs of the (leaf, triangle) pairs: every valid pixel of the
    leaf (flat row-major index into (H, W)) with the leaf's triangle, int64 (P,) x 2."""
    H, W = hierarchy.shape
    b = hierarchy.block_size
    w0 = hierarchy.level_min[0].shape[1]
    r, c = np.divmod(node, w0)
    dv, du = np.divmod(np.arange(b * b), b)
    pv = (r[:, None] * b + dv[None]).ravel()
    pu = (c[:, None] * b + du[None]).ravel()
    t_idx = np.repeat(t_idx, b * b)
    ok = (pv < H) & (pu < W)
    pix, t_idx = pv[ok] * W + pu[ok], t_idx[ok]
    ok = np.asarray(hierarchy.valid).reshape(-1)[pix]
    return pix[ok], t_idx[ok]


def _blocked_pixels(
    hierarchy: ShaftHierarchy,
    planes: _TrianglePlanes,
    normals: np.ndarray,
    pix: np.ndarray,
    t_idx: np.ndarray,
    eps: float,
) -> np.ndarray:
    """bool (H * W,): the pixels of the (pixel, triangle) pairs whose triangle neither has
    the ray origin (the point offset by ``eps`` metres along its unit normal, from
    ``normals`` (H, W, 3)) and the light's box apart on two sides of its plane, nor lies
    outside the pixel's own shaft: a shadow ray of the pixel may meet it."""
    H, W = hierarchy.shape
    margin, plane_n, plane_d = planes.margin, planes.normal, planes.offset
    blocked = np.zeros(H * W, bool)
    x_all = np.asarray(hierarchy.points).reshape(-1, 3)
    n_all = np.asarray(normals).reshape(-1, 3)
    for s in range(0, pix.size, PAIRS_PER_BATCH):
        p, t = pix[s : s + PAIRS_PER_BATCH], t_idx[s : s + PAIRS_PER_BATCH]
        x = x_all[p].astype(np.float64)
        n = n_all[p].astype(np.float64)
        n /= np.sqrt((n * n).sum(axis=1))[:, None]
        o = x + eps * n
        s_o = (plane_n[t] * o).sum(axis=1) - plane_d[t]
        side = planes.light_side[t]
        apart = (side != 0) & (side * s_o > margin)
        p, t, x = p[~apart], t[~apart], x[~apart]
        if p.size == 0:
            continue
        pad = hierarchy.pad_m
        shafts = make_shafts(x - pad, x + pad, hierarchy.light_min, hierarchy.light_max)
        blocked[p[~pairs_outside(shafts, planes.tri[t])]] = True
    return blocked
