"""Ray batches and meshes checked for casting, and what a caster answers: pure NumPy.

Both ray casters build on this module: the Embree one (:mod:`relight.transport.raycast`, what
the pipeline uses) and its brute-force NumPy twin (:mod:`relight.transport.raycast_numpy`,
what the tests check it against), so the twin runs without ``embreex``. Here are

* :class:`RayQueries`, the interface of both (``intersect``, ``occluded``) and
  :class:`Hits`, the closest hits it returns;
* :func:`check_batch` and :class:`RayBatch`: a batch's shapes and scalar bounds checked at
  once, its rays and per-ray bounds checked chunk by chunk (:meth:`RayBatch.chunk32`, the
  float32 form Embree takes) or all at once (:meth:`RayBatch.validated`, float64);
* :func:`validate_mesh` and :func:`face_normals_of` for the triangles cast against.

The conventions (metres along the unit direction, Embree's barycentrics, a hit counts if
``tnear <= t <= tfar``) are those of :mod:`relight.transport.raycast`. Every error is a
:class:`RayCastError` naming the first bad ray by its index in the whole batch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

_MIN_LENGTH2_F32 = 1e-30
"""Squared float32 direction lengths at or below this take the float64 path."""

_UNIT_TOLERANCE = 4e-7
"""Directions whose squared float32 length is this close to 1 are cast as they are."""

RayChunk = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""One chunk of a batch as a caster takes it: origins (n, 3), unit directions (n, 3) float32
C-contiguous, ``tnear`` and ``tfar`` of shape () or (n,), checked."""


class RayCastError(ValueError):
    """Degenerate geometry or rays given to a ray caster (message says what and where)."""


@dataclass(frozen=True)
class Hits:
    """Closest hits of N rays.

    Attributes
    ----------
    t : float32 array (N,)
        Metres along the unit ray direction; ``np.inf`` on a miss.
    prim_id : int64 array (N,)
        Triangle index into the faces of geometry ``geom_id``; ``-1`` on a miss.
    u, v : float32 arrays (N,)
        Barycentrics of the hit: point = (1-u-v) v0 + u v1 + v v2; 0 on a miss.
    geom_id : int64 array (N,)
        Which geometry was hit: 0 the scene, 1+k object k of a
        :class:`relight.transport.raycast.CompositeCaster`; ``-1`` on a miss.
    """

    t: np.ndarray
    prim_id: np.ndarray
    u: np.ndarray
    v: np.ndarray
    geom_id: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.geom_id is None:
            object.__setattr__(self, "geom_id", np.where(self.prim_id >= 0, 0, -1))

    @property
    def hit(self) -> np.ndarray:
        """bool array (N,): True where the ray hit something."""
        return self.prim_id >= 0

    def points(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Hit points, float64 (N, 3) metres in the rays' frame; NaN rows on a miss."""
        origins, unit, _, _ = check_batch(origins, directions, 0.0, np.inf).validated()
        t = np.where(self.hit, self.t.astype(np.float64), np.nan)
        return origins + t[:, None] * unit


def _bound(name: str, value: float | np.ndarray, n: int) -> np.ndarray:
    """A ray bound as a float array of shape () or (N,) (float32 kept, others as float64).

    A scalar is checked here; the values of a per-ray bound by :meth:`RayBatch.bounds_at`,
    chunk by chunk, so that the scan runs on the pool's threads.
    """
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.floating) or arr.dtype.itemsize > 8:
        arr = arr.astype(np.float64)
    if arr.ndim != 0 and arr.shape != (n,):
        raise RayCastError(f"{name} must be a scalar or shape ({n},), got shape {arr.shape}")
    if arr.ndim == 0:
        _check_bound(name, arr, 0)
    return arr


def _check_bound(name: str, values: np.ndarray, offset: int) -> None:
    """No NaN in a bound (and ``tnear`` finite and >= 0); errors name the first bad ray by
    its index in the whole batch (``offset`` + its index in ``values``)."""
    nan = np.isnan(values)
    if nan.any():
        raise RayCastError(f"{name} has NaN at ray {offset + int(np.argmax(nan.ravel()))}")
    if name == "tnear":
        bad = (~np.isfinite(values) | (values < 0)).ravel()
        if bad.any():
            first = int(np.argmax(bad))
            raise RayCastError(
                f"tnear must be finite and >= 0, got {values.ravel()[first]} at ray "
                f"{offset + first}"
            )


def _at(bound: np.ndarray, sl: slice) -> np.ndarray:
    """The chunk of a bound that may be a scalar."""
    return bound[sl] if bound.ndim else bound


def _first_bad(what: str, bad: np.ndarray, offset: int) -> RayCastError:
    return RayCastError(f"{int(bad.sum())} {what} (first: ray {offset + int(np.argmax(bad))})")


def _unit_chunk(
    origins: np.ndarray, directions: np.ndarray, sl: slice
) -> tuple[np.ndarray, np.ndarray]:
    """Float64 origins and unit directions of one chunk; raises on bad rays (global index)."""
    o = np.asarray(origins[sl], dtype=np.float64)
    d = np.asarray(directions[sl], dtype=np.float64)
    offset = sl.start or 0
    if not np.isfinite(o.sum()):
        raise _first_bad("origins are not finite", ~np.isfinite(o).all(axis=1), offset)
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    if not np.isfinite(length).all():
        raise _first_bad("directions are not finite", ~np.isfinite(d).all(axis=1), offset)
    if (length <= 1e-30).any():
        raise _first_bad("directions have zero length", length <= 1e-30, offset)
    return o, d / length[:, None]


def _rays32_chunk(
    origins: np.ndarray, directions: np.ndarray, sl: slice
) -> tuple[np.ndarray, np.ndarray]:
    """Float32 C-contiguous origins and unit directions of one chunk, as Embree takes them.

    At most one converting copy of each array (none for float32 input whose directions are
    already unit), the normalisation in place. Rays whose float32 form is not usable
    (non-finite, zero or overflowing length) go through the float64 checks of
    :func:`_unit_chunk`, which raise with the ray's global index. The arrays returned may be
    views of the caller's: they are never written to.
    """
    o = np.ascontiguousarray(origins[sl], dtype=np.float32)
    d = np.ascontiguousarray(directions[sl], dtype=np.float32)
    if not o.shape[0]:
        return o, d
    with np.errstate(over="ignore", invalid="ignore"):  # such rays take the float64 path
        square = np.square(d)
        length2 = np.add(square[:, 0], square[:, 1])
        length2 += square[:, 2]
    lo, hi = length2.min(), length2.max()
    if not (np.isfinite(o.sum()) and lo > _MIN_LENGTH2_F32 and hi < np.inf):
        o64, unit64 = _unit_chunk(origins, directions, sl)
        return o64.astype(np.float32), unit64.astype(np.float32)
    if lo < 1.0 - _UNIT_TOLERANCE or hi > 1.0 + _UNIT_TOLERANCE:
        if np.may_share_memory(d, directions):
            d = d.copy()
        d /= np.sqrt(length2, out=length2)[:, None]
    return o, d


@dataclass(frozen=True)
class RayBatch:
    """N rays whose shapes and scalar bounds are checked; their values are checked per chunk.

    Attributes
    ----------
    origins, directions : numeric arrays (N, 3), as the caller gave them
    tnear, tfar : float arrays of shape () or (N,), metres along the unit direction
    """

    origins: np.ndarray
    directions: np.ndarray
    tnear: np.ndarray
    tfar: np.ndarray

    @property
    def n(self) -> int:
        """Number of rays."""
        return int(self.origins.shape[0])

    def bounds_at(self, sl: slice) -> tuple[np.ndarray, np.ndarray]:
        """The chunk ``sl`` of both bounds, the per-ray ones checked (scalars were checked
        by :func:`check_batch`)."""
        tn, tf = _at(self.tnear, sl), _at(self.tfar, sl)
        for name, b in (("tnear", tn), ("tfar", tf)):
            if b.ndim:
                _check_bound(name, b, sl.start or 0)
        return tn, tf

    def chunk32(self, sl: slice) -> RayChunk:
        """The rays ``sl`` as Embree takes them (float32 unit directions), bounds checked."""
        o, d = _rays32_chunk(self.origins, self.directions, sl)
        tn, tf = self.bounds_at(sl)
        return o, d, tn, tf

    def validated(self) -> RayChunk:
        """Every ray checked at once, its direction normalised.

        Returns
        -------
        origins (N, 3) float64, unit directions (N, 3) float64, tnear (N,), tfar (N,) float64.

        Raises
        ------
        RayCastError
            Non-finite origins or directions, zero-length directions, NaN or negative
            ``tnear``.
        """
        n = self.n
        tn, tf = self.bounds_at(slice(0, n))
        o, unit = _unit_chunk(self.origins, self.directions, slice(0, n))
        return (
            o,
            unit,
            np.broadcast_to(tn, (n,)).astype(np.float64),
            np.broadcast_to(tf, (n,)).astype(np.float64),
        )


def check_batch(
    origins: np.ndarray,
    directions: np.ndarray,
    tnear: float | np.ndarray,
    tfar: float | np.ndarray,
) -> RayBatch:
    """Shapes and bounds of a ray batch (cheap checks; values are checked per chunk)."""
    o = np.asarray(origins)
    d = np.asarray(directions)
    if o.ndim != 2 or o.shape[1] != 3:
        raise RayCastError(f"origins must have shape (N, 3), got {o.shape}")
    if d.shape != o.shape:
        raise RayCastError(f"directions must have the origins' shape {o.shape}, got {d.shape}")
    if not (np.issubdtype(o.dtype, np.number) and np.issubdtype(d.dtype, np.number)):
        raise RayCastError(f"origins and directions must be numeric, got {o.dtype}, {d.dtype}")
    n = o.shape[0]
    return RayBatch(o, d, _bound("tnear", tnear, n), _bound("tfar", tfar, n))


def validate_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices float64 (V, 3) and faces int64 (F, 3), checked; raises :class:`RayCastError`."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise RayCastError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise RayCastError(f"faces must have shape (F, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise RayCastError("the mesh has no faces: nothing to cast rays against")
    if not np.issubdtype(f.dtype, np.integer):
        raise RayCastError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise RayCastError(
            f"face indices must lie in [0, {v.shape[0]}), got [{f.min()}, {f.max()}]"
        )
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise RayCastError(
            f"{int(bad.sum())} vertices are not finite (first: vertex {np.argmax(bad)})"
        )
    return v, f


def face_normals_of(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals (F, 3) float64 of (v1 - v0) x (v2 - v0) (Embree's Ng); 0 for zero area."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


class RayQueries(ABC):
    """What every caster answers about a batch of N rays: closest hits and occlusion.

    Subclasses cast a checked :class:`RayBatch` (:meth:`_intersect`, :meth:`_occluded`); the
    checks of the arguments are made here, once, for every caster.
    """

    def intersect(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tnear: float | np.ndarray = 0.0,
        tfar: float | np.ndarray = np.inf,
    ) -> Hits:
        """Closest hit of each ray.

        Parameters
        ----------
        origins, directions : float arrays (N, 3); metres / any non-zero length
        tnear, tfar : scalar or (N,) metres along the unit direction

        Returns
        -------
        Hits with ``t`` in metres along the unit direction.

        Raises
        ------
        RayCastError
            Wrong shapes, non-finite or zero-length rays, NaN bounds, negative tnear.
        """
        return self._intersect(check_batch(origins, directions, tnear, tfar))

    def occluded(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tnear: float | np.ndarray = 0.0,
        tfar: float | np.ndarray = np.inf,
    ) -> np.ndarray:
        """bool (N,): True where something lies on the ray within ``[tnear, tfar]`` metres
        (arguments and errors as :meth:`intersect`)."""
        return self._occluded(check_batch(origins, directions, tnear, tfar))

    @abstractmethod
    def _intersect(self, batch: RayBatch) -> Hits:
        """Closest hits of a checked batch."""

    @abstractmethod
    def _occluded(self, batch: RayBatch) -> np.ndarray:
        """bool (N,) occlusion of a checked batch."""
