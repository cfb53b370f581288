"""Benchmark: rays/second of ``RayCaster.intersect`` vs. a bare single-threaded embreex run.

Casts the same 1e6 random rays from inside a closed, finely tessellated room-sized box
(plus a sphere in it) both ways and prints rays/second and the ratio. Run with
``.venv/bin/python bench/raycast.py [N_RAYS]``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from embreex import mesh_construction, rtcore_scene  # noqa: E402

from stages.raycast import RayCaster  # noqa: E402

REPEATS = 3


def best_of(fn) -> float:
    """Fastest wall time of REPEATS calls, seconds."""
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(n_rays: int = 1_000_000) -> None:
    rng = np.random.default_rng(0)
    room = trimesh.creation.box(extents=(4.0, 3.0, 2.5)).subdivide().subdivide().subdivide()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    mesh = trimesh.util.concatenate([room, sphere])
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    origins = rng.uniform(-1.0, 1.0, (n_rays, 3)) * np.array([1.9, 1.4, 1.2])
    directions = rng.normal(size=(n_rays, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)

    caster = RayCaster(vertices, faces)
    o32, d32 = origins.astype(np.float32), directions.astype(np.float32)
    bare = {}
    for robust in (False, True):
        scene = rtcore_scene.EmbreeScene(robust=robust)
        keep = mesh_construction.TriangleMesh(  # noqa: F841 (the scene references it)
            scene, vertices.astype(np.float32), faces.astype(np.int32)
        )
        scene.run(o32[:1], d32[:1])  # commit the BVH outside the timing
        bare[robust] = best_of(lambda scene=scene: scene.run(o32, d32, output=1))
    t_bare = bare[False]
    t_ours = best_of(lambda: caster.intersect(origins, directions))
    print(f"{len(faces)} triangles, {n_rays} rays, {os.cpu_count()} cpus, best of {REPEATS}")
    print(f"bare embreex scene.run (1 thread): {n_rays / t_bare:12.0f} rays/s")
    print(f"  same, robust=True (1 thread):    {n_rays / bare[True]:12.0f} rays/s")
    print(f"RayCaster.intersect (thread pool): {n_rays / t_ours:12.0f} rays/s")
    print(f"ratio RayCaster / bare:            {t_bare / t_ours:12.2f}")
    print("(RayCaster also validates, normalises, uses Embree's robust mode and float64 I/O)")


if __name__ == "__main__":
    main(int(float(sys.argv[1])) if len(sys.argv) > 1 else 1_000_000)
