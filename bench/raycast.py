"""Benchmark: rays/second of :class:`relight.transport.raycast.RayCaster` against bare
single-threaded embreex.

The same rays are cast both ways, side by side in one run (the calls alternate, best of
``--repeats``), on the example room (``../shared/data/scenes/example-room``):

* primary rays of its camera at 320x240 (the bundle's size) and at 1920x1080 (the same field
  of view), closest hits (``intersect``);
* shadow rays from the hit points to points in the light's 2 cm box (``occluded``, ``tfar``
  per ray): 16 per pixel at 320x240, as the view render casts them, 1 per pixel at 1920x1080;
* 1e6 incoherent rays from random points in a closed, finely tessellated box with a sphere.

Each row prints rays/second of bare ``scene.run`` on one thread (Embree's fast mode and its
robust mode, given float32 arrays), then ratios to the robust bare call's seconds of:

* "ceiling": the same bare call split into RayCaster's chunks on a pool of
  ``os.cpu_count()`` threads and nothing else, what the cores give embreex itself (on this
  2-core VM it varies from run to run, 1.45-1.9, and is lowest for the 76,800-ray batch);
* ``RayCaster`` (robust mode, validation, normalisation, ``tnear``/``tfar``, split over its
  thread pool) given the float64 rays the pipeline makes ("f64 in": the conversion to float32
  included) and given the very float32 arrays the bare call takes ("f32 in", like for like);
* "f32 vs fast": the f32 RayCaster against the bare call in Embree's fast mode;

and the CPU ms of each (all threads: the wrapper's own cost, which machine load hides less).

The goal ratio is against the bare call in the mode RayCaster uses (robust): the last block
shows why RayCaster never uses the fast mode, counting the rays aimed exactly at shared edges
and vertices of a closed box that escape through it.

    .venv/bin/python bench/raycast.py [--repeats 5] [--no-hd]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from embreex import mesh_construction, rtcore_scene  # noqa: E402

from relight.core.cameras import load_cameras  # noqa: E402
from relight.core.mesh_io import load_polygon_mesh  # noqa: E402
from relight.transport.raycast import (  # noqa: E402
    CHUNKS_PER_THREAD,
    MAX_CHUNK_RAYS,
    MIN_CHUNK_RAYS,
    RayCaster,
)

ROOM = REPO.parent / "shared" / "data" / "scenes" / "example-room"
RAY_OFFSET_M = 1e-4
SHADOW_RAYS_PER_PIXEL = 16
"""Shadow rays per pixel at the bundle's size (the view render's default)."""
POOL_THREADS = os.cpu_count() or 1
BARE_POOL = ThreadPoolExecutor(POOL_THREADS)


@dataclasses.dataclass
class Workload:
    """One batch of rays: float64 origins, unit directions, tfar (metres), the query."""

    name: str
    origins: np.ndarray
    directions: np.ndarray
    tfar: np.ndarray | float
    query: str  # "INTERSECT" or "OCCLUDED"


class BareScene:
    """A bare embreex scene over the same triangles (kept alive with its mesh)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, robust: bool) -> None:
        self.scene = rtcore_scene.EmbreeScene(robust=robust)
        self.mesh = mesh_construction.TriangleMesh(
            self.scene, vertices.astype(np.float32), faces.astype(np.int32)
        )
        probe = np.zeros((1, 3), np.float32)
        self.scene.run(probe, probe + 1.0)  # commit the BVH outside the timing

    def cast(self, o32: np.ndarray, d32: np.ndarray, tfar32: np.ndarray, query: str) -> None:
        dists = tfar32.copy()  # embreex writes into it
        if query == "OCCLUDED":
            self.scene.run(o32, d32, dists=dists, query="OCCLUDED")
        else:
            self.scene.run(o32, d32, dists=dists, output=1)

    def cast_on_threads(
        self, o32: np.ndarray, d32: np.ndarray, tfar32: np.ndarray, query: str
    ) -> None:
        """The bare call split into RayCaster's chunks on a pool of ``os.cpu_count()``
        threads, with nothing else: what two cores give embreex itself (the ceiling)."""
        n = len(o32)
        step = min(MAX_CHUNK_RAYS, max(MIN_CHUNK_RAYS, -(-n // (POOL_THREADS * CHUNKS_PER_THREAD))))
        chunks = [slice(i, i + step) for i in range(0, n, step)]
        for _ in BARE_POOL.map(lambda sl: self.cast(o32[sl], d32[sl], tfar32[sl], query), chunks):
            pass


def timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of one call."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def side_by_side(fns: dict, repeats: int) -> dict[str, tuple[float, float]]:
    """Best wall and CPU seconds of each function, the calls alternating repeat by repeat."""
    best = {k: (np.inf, np.inf) for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            w, c = timed(fn)
            best[k] = (min(best[k][0], w), min(best[k][1], c))
    return best


def room_workloads(hd: bool) -> tuple[np.ndarray, np.ndarray, list[Workload]]:
    """The example room's triangles and its primary and shadow rays."""
    bundle = ROOM / "bundle"
    mesh = load_polygon_mesh(bundle / "geometry" / "scene.obj")
    cam = load_cameras(bundle / "cameras")["view0"]
    light = np.asarray(json.loads((ROOM / "truth.json").read_text())["light_position"], float)
    caster = RayCaster(mesh.vertices, mesh.faces)
    sizes = [(cam.width, cam.height)] + ([(1920, 1080)] if hd else [])
    loads = []
    rng = np.random.default_rng(2)
    for (width, height), per_pixel in zip(sizes, (SHADOW_RAYS_PER_PIXEL, 1), strict=False):
        sx, sy = width / cam.width, height / cam.height
        fx, fy, cx, cy = (float(p) for p in cam.params[:4])
        scaled = dataclasses.replace(
            cam, width=width, height=height, params=np.array([fx * sx, fy * sy, cx * sx, cy * sy])
        )
        o, d = scaled.pixel_rays(scaled.pixel_centers())
        loads.append(Workload(f"primary {width}x{height}", o, d, np.inf, "INTERSECT"))
        hits = caster.intersect(o, d)
        points = o[hits.hit] + hits.t[hits.hit, None].astype(float) * d[hits.hit]
        normals = caster.face_normals[hits.prim_id[hits.hit]]
        to_light = light - points
        flip = (np.einsum("ij,ij->i", normals, to_light) < 0)[:, None]
        so = np.repeat(points + RAY_OFFSET_M * np.where(flip, -normals, normals), per_pixel, axis=0)
        # Points in the light's box (the bundle's 2 cm extent), as the render's shadow rays
        seg = light + rng.uniform(-0.01, 0.01, so.shape) - so
        dist = np.linalg.norm(seg, axis=1)
        name = f"shadow rays of {width}x{height}" + (f", {per_pixel}/px" if per_pixel > 1 else "")
        loads.append(Workload(name, so, seg / dist[:, None], dist - RAY_OFFSET_M, "OCCLUDED"))
    return mesh.vertices, mesh.faces, loads


def box_scene() -> tuple[np.ndarray, np.ndarray, trimesh.Trimesh]:
    room = trimesh.creation.box(extents=(4.0, 3.0, 2.5)).subdivide().subdivide().subdivide()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    mesh = trimesh.util.concatenate([room, sphere])
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), room


def box_workload(n_rays: int) -> Workload:
    rng = np.random.default_rng(0)
    origins = rng.uniform(-1.0, 1.0, (n_rays, 3)) * np.array([1.9, 1.4, 1.2])
    directions = rng.normal(size=(n_rays, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return Workload(f"incoherent, box ({n_rays:.0e})", origins, directions, np.inf, "INTERSECT")


def compare(vertices: np.ndarray, faces: np.ndarray, loads: list[Workload], repeats: int) -> None:
    caster = RayCaster(vertices, faces)
    fast, robust = BareScene(vertices, faces, False), BareScene(vertices, faces, True)
    for w in loads:
        compare_one(w, caster, fast, robust, repeats)


def compare_one(
    w: Workload, caster: RayCaster, fast: BareScene, robust: BareScene, repeats: int
) -> None:
    """One row: the workload's rays cast bare (both modes) and by RayCaster, alternating."""
    n = len(w.origins)
    o32, d32 = w.origins.astype(np.float32), w.directions.astype(np.float32)
    tfar32 = np.broadcast_to(np.float32(w.tfar), (n,)).astype(np.float32)
    ours = caster.occluded if w.query == "OCCLUDED" else caster.intersect
    best = side_by_side(
        {
            "fast": lambda: fast.cast(o32, d32, tfar32, w.query),
            "robust": lambda: robust.cast(o32, d32, tfar32, w.query),
            "pool": lambda: robust.cast_on_threads(o32, d32, tfar32, w.query),
            "ours": lambda: ours(w.origins, w.directions, 0.0, w.tfar),
            "ours32": lambda: ours(o32, d32, 0.0, tfar32 if np.ndim(w.tfar) else w.tfar),
        },
        repeats,
    )
    wf, (wr, cr), (wp, cp) = best["fast"][0], best["robust"], best["pool"]
    (wo, co), (w32, c32) = best["ours"], best["ours32"]
    print(
        f"{w.name:32s} {n:>9d} {n / wf / 1e6:7.2f} {n / wr / 1e6:7.2f} {wr / wp:8.2f}"
        f" {wr / wo:7.2f} {wr / w32:7.2f} {wf / w32:7.2f}"
        f"   {1e3 * cr:7.1f} {1e3 * cp:7.1f} {1e3 * co:7.1f} {1e3 * c32:7.1f}",
        flush=True,
    )


def leak_check(room: trimesh.Trimesh, n_rays: int = 1_000_000) -> None:
    """Rays from inside a closed box aimed exactly at its shared edges and vertices."""
    rng = np.random.default_rng(1)
    v, f = np.asarray(room.vertices), np.asarray(room.faces)
    edges = room.edges_unique[rng.integers(0, len(room.edges_unique), n_rays)]
    w = rng.uniform(0.0, 1.0, (n_rays, 1))
    targets = np.vstack(
        [v[edges[:, 0]] * (1 - w) + v[edges[:, 1]] * w, v[rng.integers(0, len(v), n_rays // 4)]]
    )
    origins = rng.uniform(-1.0, 1.0, (len(targets), 3)) * np.array([1.9, 1.4, 1.2])
    d = targets - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o32, d32 = origins.astype(np.float32), d.astype(np.float32)
    print(f"\nrays aimed at shared edges ({n_rays}) and vertices ({n_rays // 4}) of a closed box:")
    for robust in (False, True):
        bare = BareScene(v, f, robust)
        miss = bare.scene.run(o32, d32, output=1)["primID"] < 0
        mode = "robust" if robust else "fast  "
        print(
            f"  bare embreex {mode}: {int(miss[:n_rays].sum()):7d} through edges, "
            f"{int(miss[n_rays:].sum()):6d} through vertices"
        )
    miss = ~RayCaster(v, f).intersect(origins, d).hit
    print(
        f"  RayCaster (robust):  {int(miss[:n_rays].sum()):7d} through edges, "
        f"{int(miss[n_rays:].sum()):6d} through vertices"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-hd", action="store_true", help="skip the 1920x1080 rays")
    parser.add_argument("--box-rays", type=float, default=1e6)
    args = parser.parse_args()
    print(
        f"{os.cpu_count()} cpus; best of {args.repeats}, calls alternating; bare: Mrays/s of one "
        "embreex call on one thread; the rest: bare robust 1-thread seconds / these seconds"
    )
    print(
        "(ceiling: the bare call split into RayCaster's chunks on a pool of "
        f"{POOL_THREADS} threads, nothing else; CPU ms of all threads)"
    )
    print(
        f"{'rays':32s} {'n':>9s} {'bare':>7s} {'bare':>7s} {'ceiling':>8s}"
        f" {'RayCast':>7s} {'RayCast':>7s} {'f32 vs':>7s}   {'CPU ms':>7s} {'CPU ms':>7s}"
        f" {'CPU ms':>7s} {'CPU ms':>7s}"
    )
    print(
        f"{'':32s} {'':>9s} {'fast':>7s} {'robust':>7s} {'(2 thr)':>8s}"
        f" {'f64 in':>7s} {'f32 in':>7s} {'fast':>7s}   {'robust':>7s} {'ceiling':>7s}"
        f" {'f64 in':>7s} {'f32 in':>7s}"
    )
    if (ROOM / "truth.json").is_file():
        vertices, faces, loads = room_workloads(not args.no_hd)
        compare(vertices, faces, loads, args.repeats)
    else:
        print(f"(example room not found at {ROOM}: its rows are skipped)")
    vertices, faces, room = box_scene()
    compare(vertices, faces, [box_workload(int(args.box_rays))], args.repeats)
    leak_check(room)


if __name__ == "__main__":
    main()
