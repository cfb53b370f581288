"""Split every polygon of a mesh into radiosity patches no larger than a target size.

The radiosity solution of Grosch, Müller, Kresse 2003 works on patches: small surface
elements of one polygon (hence of one reflectance) over which radiosity is taken constant,
and its final gathering interpolates radiosity at patch vertices. This module makes them:

* every triangle of a polygon is cut into an ``n x n`` grid of similar triangles (each edge
  into ``n`` equal parts), ``n = ceil(longest edge / target_size_m)``, so no patch edge
  exceeds the target and the polygon's area is kept (up to rounding);
* one ``n`` per polygon keeps its patches conforming (no T-junctions: neighbouring
  triangles split a shared edge at the same points, merged into one vertex). Where that
  would make more than :data:`NONCONFORMING_RATIO` times the patches of a per-triangle
  ``n``, the per-triangle ``n`` is used instead and the polygon is listed in
  ``Patches.nonconforming_polygons``;
* polygons never share vertices, so radiosity interpolated at vertices does not bleed
  across a crease between two polygons;
* zero-area patches (from zero-area input triangles) are dropped and counted.

Every patch triangle keeps the orientation of the triangle it came from. The patches are a
:class:`relight.core.artifacts.patches.Patches` (saved and loaded there); patch values are
carried to their vertices and interpolated by :mod:`relight.transport.patch_interpolation`.

==================  =========================================================
``target_size_m``   longest allowed patch edge, metres (> 0)
``max_patches``     refuse to make more patches than this (memory guard)
==================  =========================================================
"""

from __future__ import annotations

import logging

import numpy as np

from relight.core.artifacts.patches import PatchError, Patches
from relight.core.mesh_io import PolygonMesh

logger = logging.getLogger(__name__)

NONCONFORMING_RATIO = 2.0
"""Use per-triangle grids where one grid size per polygon would make this many times more."""

DEFAULT_MAX_PATCHES = 2_000_000
"""Default limit on the number of patches."""

ZERO_AREA_REL = 1e-12
"""A patch with area <= this x (mesh bounding-box diagonal)^2 counts as zero-area."""

EDGE_SLACK = 1e-9
"""Relative slack on ``target_size_m`` so an edge of exactly k x target splits into k."""


def _grid_template(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric grid of one triangle cut into n x n.

    Returns integer coefficients (T, 3) of (v0, v1, v2) summing to n for the
    (n+1)(n+2)/2 grid points, and the n^2 sub-triangles (n^2, 3) as indices into them,
    all oriented like (v0, v1, v2).
    """
    index = -np.ones((n + 1, n + 1), dtype=np.int64)
    coefs = []
    for a in range(n + 1):
        for b in range(n + 1 - a):
            index[a, b] = len(coefs)
            coefs.append((n - a - b, a, b))
    tris = []
    for a in range(n):
        for b in range(n - a):
            tris.append((index[a, b], index[a + 1, b], index[a, b + 1]))
            if a + b <= n - 2:
                tris.append((index[a + 1, b], index[a + 1, b + 1], index[a, b + 1]))
    return np.asarray(coefs, dtype=np.int64), np.asarray(tris, dtype=np.int64)


def _cut_triangles(
    vertices: np.ndarray, faces: np.ndarray, n_per_face: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut each face into an n x n grid, merging grid points that coincide exactly.

    A grid point is named by its reduced barycentric combination of input vertex ids
    (``sum c_i V[id_i] / n`` with the ids sorted and ``gcd`` removed), so two faces that
    share an edge and the same ``n`` (or a multiple) produce bitwise-equal vertices there.

    Returns vertices (m, 3), triangles (k, 3) and the source face (k,) of each triangle.
    """
    keys, tris, source = [], [], []
    offset = 0
    for n in np.unique(n_per_face):
        which = np.flatnonzero(n_per_face == n)
        coefs, sub = _grid_template(int(n))
        ids = faces[which]  # (f, 3)
        f, t = len(which), len(coefs)
        c = np.broadcast_to(coefs, (f, t, 3))
        vid = np.where(c > 0, ids[:, None, :], -1)
        # Reduce (c0, c1, c2) / n by their gcd and sort the terms by vertex id
        g = np.gcd.reduce(np.concatenate([c, np.full((f, t, 1), n)], axis=2), axis=2)
        c = c // g[..., None]
        order = np.argsort(np.where(vid < 0, np.iinfo(np.int64).max, vid), axis=2)
        vid = np.take_along_axis(vid, order, axis=2)
        c = np.take_along_axis(c, order, axis=2)
        key = np.concatenate([(n // g)[..., None], vid, c], axis=2).reshape(f * t, 7)
        keys.append(key)
        tris.append((sub[None, :, :] + (offset + np.arange(f) * t)[:, None, None]).reshape(-1, 3))
        source.append(np.repeat(which, len(sub)))
        offset += f * t
    key = np.concatenate(keys)
    unique, inverse = np.unique(key, axis=0, return_inverse=True)
    # Positions from the canonical terms, in canonical order: equal keys, equal bits
    denom, vid, c = unique[:, 0], unique[:, 1:4], unique[:, 4:7]
    points = np.zeros((len(unique), 3))
    for j in range(3):
        points += c[:, j, None] * vertices[np.maximum(vid[:, j], 0)]
    points /= denom[:, None]
    return points, inverse.ravel()[np.concatenate(tris)], np.concatenate(source)


def _grid_sizes(mesh: PolygonMesh, target_size_m: float) -> tuple[np.ndarray, list[str]]:
    """Grid size n (F,) of every face, and the polygons meshed with per-triangle grids.

    ``n = ceil(longest edge / target)`` per face; one ``n`` (the largest) per polygon where
    that costs at most :data:`NONCONFORMING_RATIO` times the patches.
    """
    tri = mesh.vertices[mesh.faces]
    edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # (F, 3)
    n_face = np.maximum(1, np.ceil(edges.max(axis=1) / target_size_m - EDGE_SLACK)).astype(np.int64)
    # Choose one grid size per polygon where that costs few extra patches
    n_used = n_face.copy()
    nonconforming = []
    for k, name in enumerate(mesh.polygon_names):
        sel = mesh.face_polygon == k
        if not sel.any():
            continue
        n_max = n_face[sel].max()
        if sel.sum() * n_max**2 <= NONCONFORMING_RATIO * (n_face[sel] ** 2).sum():
            n_used[sel] = n_max
        else:
            nonconforming.append(name)
    return n_used, nonconforming


def _cut_polygon(
    mesh: PolygonMesh, which: np.ndarray, n_used: np.ndarray, area_eps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Cut the faces ``which`` of one polygon on its own vertices (merged by position).

    Returns the polygon's vertices (m, 3), its non-zero-area triangles (k, 3) as indices into
    them, the mesh face (k,) each was cut from, and the number of zero-area patches dropped.
    """
    used, local = np.unique(mesh.faces[which], return_inverse=True)
    pos, merged = np.unique(mesh.vertices[used], axis=0, return_inverse=True)
    faces_k = merged.ravel()[local.reshape(-1, 3)]
    points, tris, src = _cut_triangles(pos, faces_k, n_used[which])
    corners = points[tris]
    area = 0.5 * np.linalg.norm(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
    )
    good = area > area_eps
    tris, src = tris[good], src[good]
    # Drop the vertices only zero-area patches used
    keep, inverse = np.unique(tris.ravel(), return_inverse=True)
    return points[keep], inverse.reshape(-1, 3), which[src], int((~good).sum())


def make_patches(
    mesh: PolygonMesh, target_size_m: float, max_patches: int = DEFAULT_MAX_PATCHES
) -> Patches:
    """Cut every polygon of ``mesh`` into patches with no edge longer than ``target_size_m``.

    Raises
    ------
    PatchError
        ``target_size_m`` not a positive finite length, or more than ``max_patches``
        patches would be made.
    """
    if not (np.isfinite(target_size_m) and target_size_m > 0):
        raise PatchError(f"target_size_m must be a positive length in metres, got {target_size_m}")
    n_used, nonconforming = _grid_sizes(mesh, target_size_m)
    total = int((n_used**2).sum())
    if total > max_patches:
        raise PatchError(
            f"{total} patches at target_size_m={target_size_m} exceed max_patches={max_patches};"
            " choose a larger target size"
        )
    diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0))) if len(mesh.vertices) else 0.0
    area_eps = ZERO_AREA_REL * diagonal**2

    # Cut each polygon on its own vertices (merged by position within the polygon)
    out_v, out_t, out_src, out_poly, out_vpoly = [], [], [], [], []
    base = 0
    dropped = 0
    for k in range(len(mesh.polygon_names)):
        which = np.flatnonzero(mesh.face_polygon == k)
        if len(which) == 0:
            continue
        points, tris, src, dropped_k = _cut_polygon(mesh, which, n_used, area_eps)
        dropped += dropped_k
        out_v.append(points)
        out_t.append(tris + base)
        out_src.append(src)
        out_poly.append(np.full(len(tris), k))
        out_vpoly.append(np.full(len(points), k))
        base += len(points)
    if dropped:
        logger.warning("dropped %d zero-area patches", dropped)

    vertices = np.vstack(out_v) if out_v else np.zeros((0, 3))
    triangles = (np.vstack(out_t) if out_t else np.zeros((0, 3))).astype(np.int64)
    if len(triangles) == 0:
        raise PatchError("the mesh has no faces with non-zero area: no patches")
    corners = vertices[triangles]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    return Patches(
        vertices=vertices,
        triangles=triangles,
        centers=corners.mean(axis=1),
        normals=cross / double_area[:, None],
        areas=0.5 * double_area,
        polygon=np.concatenate(out_poly).astype(np.int64),
        polygon_names=tuple(mesh.polygon_names),
        vertex_polygon=np.concatenate(out_vpoly).astype(np.int64),
        source_face=np.concatenate(out_src).astype(np.int64),
        target_size_m=float(target_size_m),
        dropped_zero_area=dropped,
        nonconforming_polygons=tuple(nonconforming),
    )
