"""Ray casting against triangle meshes with Embree (through ``embreex``).

Every visibility question of the pipeline goes through this module: form factors and shadow
rays of the radiosity solution, the view renderer, and picking a surface point from a pixel
(Grosch, Müller, Kresse 2003, "Inverse lighting for photorealistic object insertion"; the
paper's form factors and shadow tests are ray casts). The rest of the project never imports
``embreex``; it calls :class:`RayCaster`, :class:`CompositeCaster` and :func:`offset_origins`.
What they return (:class:`~relight.transport.ray_batches.Hits`), the checks of their
arguments and their interface (:class:`~relight.transport.ray_batches.RayQueries`) are pure
NumPy in :mod:`relight.transport.ray_batches`, shared with the NumPy twin
(:mod:`relight.transport.raycast_numpy`).

Conventions
-----------
========================  ============================================================
ray directions            any non-zero length in the input; normalised here
``Hits.t``                float32 metres along the *unit* direction; ``inf`` on a miss
``Hits.prim_id``          int64 index into the faces given; ``-1`` on a miss
``Hits.u``, ``Hits.v``    float32 barycentrics, hit = (1-u-v) v0 + u v1 + v v2 (Embree)
``Hits.geom_id``          int64: 0 the scene, 1+k inserted object k; ``-1`` on a miss
``tnear``, ``tfar``       metres, scalar or (N,); a hit counts if tnear <= t <= tfar
geometry                  float32 inside Embree (robust, watertight traversal)
back faces                hit like front faces (no culling)
========================  ============================================================

``embreex`` releases the GIL while it traverses, so batches of at least
:data:`PARALLEL_MIN_RAYS` rays are split into chunks (one per thread, at most
:data:`MAX_CHUNK_RAYS` rays each) cast on a thread pool of ``os.cpu_count()`` threads; each
chunk converts, checks and post-processes its own rays, so those passes run in parallel too.
``embreex``'s ``scene.run`` has no ``tnear``: a ray with
``tnear > 0`` is cast from ``origin + tnear * direction`` and its distance shifted back.

Objects inserted into the scene are cast in their own frame (:class:`ObjectInstance`, BVH
built once in object coordinates): an affine map keeps the ray parameter ``t``, so each
object is queried with ``tfar`` = the nearest hit so far and the nearest hit wins.
"""

from __future__ import annotations

import logging
import os
import threading
from abc import abstractmethod
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from embreex import mesh_construction, rtcore_scene

from relight.transport.ray_batches import (
    Hits,
    RayBatch,
    RayCastError,
    RayChunk,
    RayQueries,
    face_normals_of,
    validate_mesh,
)

logger = logging.getLogger(__name__)

PARALLEL_MIN_RAYS = 16384
"""Batches of at least this many rays are split over the thread pool (below it, handing
chunks to threads costs more than it gains: measured on 2 cores, bench/raycast.py)."""

MIN_CHUNK_RAYS = 8192
"""The smallest chunk a parallel batch is split into."""

MAX_CHUNK_RAYS = 65536
"""The largest chunk: a chunk's float32 rays and temporaries (about 60 bytes a ray) stay in
the core's cache and in memory the allocator reuses, instead of fresh pages per call."""

CHUNKS_PER_THREAD = 1
"""Chunks per pool thread for a batch below ``threads * MAX_CHUNK_RAYS`` rays: one each
(measured on 2 cores: more, smaller chunks lose more to handing them out than they gain in
balance); bigger batches come in chunks of :data:`MAX_CHUNK_RAYS`."""

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _thread_pool() -> ThreadPoolExecutor:
    """The shared pool of ``os.cpu_count()`` threads (created on first use)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(
                max_workers=os.cpu_count() or 1, thread_name_prefix="raycast"
            )
        return _pool


def _parallel_chunks(job: Callable[[slice], None], n: int) -> None:
    """Run ``job(slice)`` over chunks of ``range(n)``, on the pool for big batches.

    Each job does its own conversion, casting and post-processing (NumPy and embreex both
    release the GIL), so both cores work on every step, not only on the traversal.
    Chunks hold at most :data:`MAX_CHUNK_RAYS` rays, also on one thread.
    Exceptions raised by a job propagate to the caller.
    """
    threads = os.cpu_count() or 1
    if n < PARALLEL_MIN_RAYS or (threads == 1 and n <= MAX_CHUNK_RAYS):
        job(slice(0, n))
        return
    step = min(MAX_CHUNK_RAYS, max(MIN_CHUNK_RAYS, -(-n // (threads * CHUNKS_PER_THREAD))))
    chunks = [slice(i, i + step) for i in range(0, n, step)]
    if threads == 1:
        for sl in chunks:
            job(sl)
        return
    for _ in _thread_pool().map(job, chunks):
        pass


def _unfilled_hits(n: int) -> Hits:
    """Hits of n rays, uninitialised: every chunk job writes all fields of its slice."""
    return Hits(
        t=np.empty(n, dtype=np.float32),
        prim_id=np.empty(n, dtype=np.int64),
        u=np.empty(n, dtype=np.float32),
        v=np.empty(n, dtype=np.float32),
        geom_id=np.empty(n, dtype=np.int64),
    )


class _ChunkedQueries(RayQueries):
    """``intersect`` and ``occluded`` of the Embree casters: a checked batch cast in chunks
    (:func:`_parallel_chunks`), each chunk converted to float32 and checked on its thread,
    then cast by the subclass's ``_intersect_chunk`` / ``_occluded_chunk``."""

    def _intersect(self, batch: RayBatch) -> Hits:
        hits = _unfilled_hits(batch.n)

        def job(sl: slice) -> None:
            self._intersect_chunk(batch.chunk32(sl), hits, sl)

        _parallel_chunks(job, batch.n)
        return hits

    def _occluded(self, batch: RayBatch) -> np.ndarray:
        blocked = np.zeros(batch.n, dtype=bool)

        def job(sl: slice) -> None:
            blocked[sl] = self._occluded_chunk(batch.chunk32(sl))

        _parallel_chunks(job, batch.n)
        return blocked

    @abstractmethod
    def _intersect_chunk(self, rays: RayChunk, hits: Hits, sl: slice) -> None:
        """Write the closest hits of the chunk ``rays`` (the rays ``sl``) into ``hits[sl]``."""

    @abstractmethod
    def _occluded_chunk(self, rays: RayChunk) -> np.ndarray:
        """bool (n,) occlusion of the chunk ``rays``."""


class RayCaster(_ChunkedQueries):
    """Embree BVH over a triangle mesh (float32 internally).

    Parameters
    ----------
    vertices : float array (V, 3), metres
    faces : int array (F, 3), indices into ``vertices``; ``F >= 1``
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices, self.faces = validate_mesh(vertices, faces)
        self.face_normals = face_normals_of(self.vertices, self.faces)
        self._scene = rtcore_scene.EmbreeScene(robust=True)
        # Keep the mesh object alive as long as the scene that references it.
        self._mesh = mesh_construction.TriangleMesh(
            self._scene,
            np.ascontiguousarray(self.vertices, dtype=np.float32),
            np.ascontiguousarray(self.faces, dtype=np.int32),
        )
        # Commit the BVH now: embreex commits lazily inside run(), which must not race.
        probe = np.zeros((1, 3), np.float32)
        self._scene.run(probe, probe + np.float32(1.0), dists=np.zeros(1, np.float32))

    def __repr__(self) -> str:
        return f"RayCaster({len(self.vertices)} vertices, {len(self.faces)} faces)"

    def _cast_chunk(
        self,
        o: np.ndarray,
        d: np.ndarray,
        tnear: float | np.ndarray,
        tfar: float | np.ndarray,
        query: Literal["INTERSECT", "OCCLUDED"],
        t_out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, ...]:
        """Cast one chunk serially.

        ``o``, ``d`` (n, 3) float32 C-contiguous in this caster's frame, ``d`` of any
        non-zero length; ``tnear``, ``tfar`` scalar or (n,) in units of ``d``'s length.
        Returns ``(t float32, prim_id int32, u float32, v float32)`` for ``INTERSECT``
        (t = inf, prim_id = -1, u = v = 0 on a miss) or ``(blocked bool,)`` for
        ``OCCLUDED``. ``t_out``: an optional float32 (n,) array that receives ``t`` (and is
        returned as it), so the hit distances are written once, where the caller keeps them.
        """
        n = o.shape[0]
        shifted = np.any(tnear > 0)
        # embreex writes the hit distances into `dists`: give it an array of its own.
        dists = np.empty(n, dtype=np.float32) if t_out is None else t_out
        dists[:] = tfar
        empty = None
        if shifted:
            # embreex has no tnear: start the ray at tnear and shift its distance back
            tnear32 = np.asarray(tnear, dtype=np.float32)
            o = o + (tnear32[:, None] if tnear32.ndim else tnear32) * d
            dists -= tnear32
        if shifted or np.ndim(tfar):
            # A ray with tfar < tnear is empty: cast it with tfar 0, discard what it finds.
            empty = dists < 0
            if empty.any():
                dists[empty] = 0.0
            else:
                empty = None
        if query == "OCCLUDED":
            out = self._scene.run(o, d, dists=dists, query="OCCLUDED")
            blocked = out == 0
            if empty is not None:
                blocked &= ~empty
            return (blocked,)
        out = self._scene.run(o, d, dists=dists, output=1)
        prim, t, u, v = out["primID"], out["tfar"], out["u"], out["v"]
        if empty is not None:
            prim[empty] = -1
        if shifted:
            t += tnear32
        miss = np.flatnonzero(prim < 0)
        if miss.size:
            prim[miss] = -1
            t[miss] = np.inf
            u[miss] = 0.0
            v[miss] = 0.0
        return t, prim, u, v

    def _intersect_chunk(self, rays: RayChunk, hits: Hits, sl: slice) -> None:
        """Closest hits of one chunk, written into ``hits[sl]`` (``t`` in place)."""
        o, d, tnear, tfar = rays
        _, prim, u, v = self._cast_chunk(o, d, tnear, tfar, "INTERSECT", t_out=hits.t[sl])
        hits.prim_id[sl], hits.u[sl], hits.v[sl] = prim, u, v
        np.minimum(prim, 0, out=hits.geom_id[sl])

    def _occluded_chunk(self, rays: RayChunk) -> np.ndarray:
        """bool (n,): the mesh blocks the rays of one chunk."""
        return self._cast_chunk(*rays, "OCCLUDED")[0]

    def occluded_segments(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        t_end: float | np.ndarray = 1.0,
    ) -> np.ndarray:
        """bool (N,): the mesh meets ``origin + t direction`` for some t in ``[0, t_end]``.

        For callers that run their own threads over chunks of already checked rays (shadow
        rays built from surface points and a light's box): cast serially in the calling
        thread, directions not normalised (``t`` in units of each direction's length, so
        ``t_end = 1`` ends the segment at ``origin + direction``), no per-ray checks.

        Parameters
        ----------
        origins, directions : float (N, 3), this caster's frame; float32 C-contiguous
            arrays are used as they are, others converted. Directions must be non-zero.
        t_end : scalar or (N,), in units of each direction's length
        """
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise RayCastError(
                f"origins and directions must both be (N, 3), got {o.shape}, {d.shape}"
            )
        return self._cast_chunk(o, d, 0.0, t_end, "OCCLUDED")[0]


@dataclass(frozen=True)
class ObjectInstance:
    """A mesh placed in the world: its BVH built once in object coordinates.

    Attributes
    ----------
    caster : RayCaster
        Built over the object's mesh in object coordinates.
    world_from_object : float array (4, 4)
        Affine object-to-world transform (last row 0 0 0 1, invertible; scaling allowed).
    """

    caster: RayCaster
    world_from_object: np.ndarray
    object_from_world: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = np.asarray(self.world_from_object, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise RayCastError(f"world_from_object must be a finite 4x4 matrix, got {m.shape}")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise RayCastError(f"world_from_object must be affine (last row 0 0 0 1), got {m[3]}")
        cond = np.linalg.cond(m[:3, :3])
        if not np.isfinite(cond) or cond > 1e8:
            raise RayCastError(f"world_from_object is singular (condition number {cond:.3g})")
        object.__setattr__(self, "world_from_object", m)
        object.__setattr__(self, "object_from_world", np.linalg.inv(m))


class CompositeCaster(_ChunkedQueries):
    """A static scene plus inserted objects, none of their BVHs rebuilt per request.

    Rays are mapped into each object's frame; the affine map keeps the ray parameter, so
    ``t`` stays metres along the world unit direction and the nearest hit wins (the scene
    on an exact tie). ``Hits.geom_id`` is 0 for the scene and 1+k for ``objects[k]``.
    """

    def __init__(self, scene: RayCaster, objects: list[ObjectInstance]) -> None:
        self.scene = scene
        self.objects = list(objects)

    def __repr__(self) -> str:
        return f"CompositeCaster({self.scene!r}, {len(self.objects)} objects)"

    def _object_rays(self, k: int, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
        """World rays in object k's frame, float32 (directions not renormalised: t is kept)."""
        m = self.objects[k].object_from_world
        o_k = (o @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
        return o_k, (d @ m[:3, :3].T).astype(np.float32)

    def _intersect_chunk(self, rays: RayChunk, hits: Hits, sl: slice) -> None:
        """Closest hits over the scene and every object of one chunk, into ``hits[sl]``."""
        o_c, d_c, tn_c, tf_c = rays
        t, prim, u, v = self.scene._cast_chunk(o_c, d_c, tn_c, tf_c, "INTERSECT")
        geom = np.where(prim >= 0, 0, -1)
        for k, obj in enumerate(self.objects):
            # Cast in object coordinates, only as far as the nearest hit so far
            o_k, d_k = self._object_rays(k, o_c, d_c)
            tf_k = np.minimum(tf_c, t)
            t_k, p_k, u_k, v_k = obj.caster._cast_chunk(o_k, d_k, tn_c, tf_k, "INTERSECT")
            closer = (p_k >= 0) & (t_k < t)
            t = np.where(closer, t_k, t)
            prim = np.where(closer, p_k, prim)
            u = np.where(closer, u_k, u)
            v = np.where(closer, v_k, v)
            geom = np.where(closer, k + 1, geom)
        hits.t[sl], hits.prim_id[sl], hits.u[sl], hits.v[sl] = t, prim, u, v
        hits.geom_id[sl] = geom

    def _occluded_chunk(self, rays: RayChunk) -> np.ndarray:
        """bool (n,): the scene or an object blocks the rays of one chunk."""
        o_c, d_c, tn_c, tf_c = rays
        tn_c = np.broadcast_to(tn_c, (o_c.shape[0],))
        tf_c = np.broadcast_to(tf_c, (o_c.shape[0],))
        b = self.scene._cast_chunk(o_c, d_c, tn_c, tf_c, "OCCLUDED")[0]
        for k, obj in enumerate(self.objects):
            todo = ~b
            if not todo.any():
                break
            o_k, d_k = self._object_rays(k, o_c[todo], d_c[todo])
            b[todo] = obj.caster._cast_chunk(o_k, d_k, tn_c[todo], tf_c[todo], "OCCLUDED")[0]
        return b


def offset_origins(
    points: np.ndarray,
    normals: np.ndarray,
    eps: float,
    directions: np.ndarray | None = None,
) -> np.ndarray:
    """Ray origins moved ``eps`` metres off their surface, to avoid hitting it again.

    Parameters
    ----------
    points : float array (N, 3), metres, on a surface
    normals : float array (N, 3), the surface normals there (any non-zero length)
    eps : float, metres, > 0 (e.g. 1e-4 for a room a few metres across in float32)
    directions : optional float array (N, 3)
        The rays' directions: each normal is flipped into the hemisphere of its ray, so a
        ray leaving the back of a surface is pushed to the back.

    Returns
    -------
    float64 array (N, 3): ``points + eps * unit_normal``.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise RayCastError(f"points and normals must both be (N, 3), got {p.shape}, {n.shape}")
    if not (np.isfinite(eps) and eps > 0):
        raise RayCastError(f"eps must be a positive finite distance in metres, got {eps}")
    length = np.linalg.norm(n, axis=1)
    bad = ~np.isfinite(length) | (length <= 1e-30)
    if bad.any():
        raise RayCastError(
            f"{int(bad.sum())} normals are zero or not finite (first: row {np.argmax(bad)})"
        )
    unit = n / length[:, None]
    if directions is not None:
        d = np.asarray(directions, dtype=np.float64)
        if d.shape != p.shape:
            raise RayCastError(f"directions must be {p.shape}, got {d.shape}")
        unit = np.where((np.einsum("ij,ij->i", unit, d) < 0)[:, None], -unit, unit)
    return p + eps * unit
