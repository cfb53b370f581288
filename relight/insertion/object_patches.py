"""The inserted objects as radiosity patches: their triangles, grouped when there are many.

Grosch, Müller, Kresse 2003, section 3: the objects' triangles join the cached radiosity
system as patches (:mod:`relight.insertion.indirect_change`). This module makes those patches
(a triangle each, or groups of neighbouring triangles in Morton order when the objects have
more than a budget) and the area-weighted means between triangles, patches and vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relight.insertion.inserted_object import InsertedObject


@dataclass(frozen=True)
class ObjectPatches:
    """The inserted objects' triangles (world frame) and the radiosity patches they form.

    Every triangle is its own patch unless the objects have more than ``max_patches``
    triangles: then each object's triangles are grouped, in Morton order of their centroids,
    into patches of neighbouring triangles (one radiosity per group).

    Attributes
    ----------
    triangles : float64 (K, 3, 3) metres; normals : float64 (K, 3) unit, outward
    areas : float64 (K,) m^2; albedo : float64 (K, 3)
    start : int64 (M + 1,): object m owns triangles start[m]:start[m+1] (its faces in order)
    group : int64 (K,): the patch of each triangle; ``group_area`` (G,) m^2 and
        ``group_albedo`` (G, 3) per patch
    """

    triangles: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    albedo: np.ndarray
    start: np.ndarray
    group: np.ndarray
    group_area: np.ndarray
    group_albedo: np.ndarray

    def __len__(self) -> int:
        return int(self.areas.shape[0])

    @property
    def groups(self) -> int:
        return int(self.group_area.shape[0])


def _morton_groups(centroids: np.ndarray, n_groups: int) -> np.ndarray:
    """Group labels (K,) in [0, n_groups): runs of the Morton order of the centroids."""
    lo, hi = centroids.min(axis=0), centroids.max(axis=0)
    q = ((centroids - lo) / np.maximum(hi - lo, 1e-12) * 1023).astype(np.uint64)
    code = np.zeros(len(centroids), np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    label = np.empty(len(centroids), np.int64)
    for g, chunk in enumerate(np.array_split(np.argsort(code, kind="stable"), n_groups)):
        label[chunk] = g
    return label


def object_patches(objects: list[InsertedObject], max_patches: int = 4000) -> ObjectPatches:
    """The objects' triangles and patches (zero-area triangles are kept with area 0)."""
    tri = np.concatenate([o.world_triangles for o in objects], axis=0)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, length[:, None], out=np.zeros_like(cross), where=length[:, None] > 0)
    albedo = np.concatenate([np.repeat(o.albedo[None], len(o.faces), 0) for o in objects])
    counts = [len(o.faces) for o in objects]
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    areas = 0.5 * length
    K = int(start[-1])
    group = np.arange(K)
    if K > max_patches:
        # Group each object's triangles, as many groups as its share of the budget
        group = np.empty(K, np.int64)
        offset = 0
        for m, n in enumerate(counts):
            n_groups = max(1, min(n, int(max_patches * n / K)))
            sl = slice(start[m], start[m + 1])
            group[sl] = offset + _morton_groups(tri[sl].mean(axis=1), n_groups)
            offset += n_groups
    n_groups = int(group.max()) + 1
    group_area = np.bincount(group, weights=areas, minlength=n_groups)
    first = np.unique(group, return_index=True)[1]
    return ObjectPatches(tri, normals, areas, albedo, start, group, group_area, albedo[first])


def group_mean(op: ObjectPatches, values: np.ndarray) -> np.ndarray:
    """Area-weighted mean (G, C) over each object patch of per-triangle values (K, C)."""
    w = op.areas[:, None] * values
    out = np.stack(
        [
            np.bincount(op.group, weights=w[:, c], minlength=op.groups)
            for c in range(values.shape[1])
        ],
        axis=1,
    )
    return out / np.maximum(op.group_area, 1e-300)[:, None]


def vertex_average(
    faces: np.ndarray, areas: np.ndarray, values: np.ndarray, n_vertices: int
) -> np.ndarray:
    """Area-weighted average of per-face values (F, C) at the vertices, float64 (V, C)."""
    w = np.repeat(np.asarray(areas, dtype=np.float64), 3)
    idx = np.asarray(faces).ravel()
    total = np.bincount(idx, weights=w, minlength=n_vertices)
    vals = np.repeat(np.asarray(values, dtype=np.float64), 3, axis=0)
    out = np.stack(
        [
            np.bincount(idx, weights=w * vals[:, c], minlength=n_vertices)
            for c in range(vals.shape[1])
        ],
        axis=1,
    )
    return np.divide(out, total[:, None], out=np.zeros_like(out), where=total[:, None] > 0)
