"""How well a reconstructed mesh explains the photos and the points it was made from.

:func:`view_coverage` is the share of each view's pixels whose ray hits the mesh (a closed room
explains every pixel), :func:`point_distances` the distances of the points to it (how far the
polygons are from the surfaces they stand for). Both are figures of ``reconstruct_geometry``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh


def view_coverage(
    mesh: PolygonMesh, cameras: Mapping[str, ViewCamera], stride_px: int = 4
) -> dict[str, float]:
    """Share of each view's pixels (every ``stride_px``-th row and column) whose ray hits."""
    from relight.transport.raycast import RayCaster

    caster = RayCaster(mesh.vertices, mesh.faces)
    shares = {}
    for name, cam in cameras.items():
        u = np.arange(stride_px / 2, cam.width, stride_px)
        v = np.arange(stride_px / 2, cam.height, stride_px)
        uu, vv = np.meshgrid(u, v)
        origins, dirs = cam.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
        shares[name] = float(np.isfinite(caster.intersect(origins, dirs).t).mean())
    return shares


def point_distances(mesh: PolygonMesh, points: np.ndarray) -> dict[str, float]:
    """Unsigned distances of points to the mesh: median, 90th percentile, max (metres)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
    return {
        "median_m": float(np.median(d)),
        "p90_m": float(np.percentile(d, 90)),
        "max_m": float(d.max()),
        "points": int(len(d)),
    }
