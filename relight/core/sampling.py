"""Sampling shared by every section: the light's jittered grid, tangent frames,
cosine-weighted hemisphere directions, and stratified points on triangles.

The jittered light grid is section 3.1 of Grosch, Müller, Kresse 2003: visibility of the light
is ray cast to "a few rays placed around the light source position in a jittered grid [...]
recursively subdivided along the longest axis. For each resulting small box, several random
points are precomputed and stored. One point of each small box is selected." Because the
subdivision is binary, a jittered set of *any* size n exists: the 2^k cells of level
k = floor(log2 n) with the first n - 2^k of them split once more (cells weighted by volume).
:func:`light_grid_levels` is the one place that says how finely a light is split for a given
number of shadow rays.

Hemisphere directions are cosine-weighted by Malley's method (uniform disc, projected up),
each jittered in its stratum of an m x m grid of the unit square: the final gather of the
render and of the insertion's indirect change both use them.

Points on triangles (form factors, a patch's light measurement, an object's shadow) are
stratified in the unit square (a jittered m x m grid, or a Latin hypercube for other counts)
and mapped by the area-preserving warp (:func:`triangle_strata`).
"""

from __future__ import annotations

import math

import numpy as np

MAX_LEVELS = 20
"""Most binary subdivisions of the light box (2^20 cells)."""

LIGHT_POINTS_PER_CELL = 8
"""Precomputed random points per finest cell of the light's box (paper, section 3.1)."""


class SamplingError(ValueError):
    """Bad input to a sampler (a light's position or extent, levels, sample counts)."""


def light_grid_levels(max_rays: int) -> int:
    """Binary subdivisions of a light's box that give ``max_rays`` jittered cells (>= 1)."""
    return max(1, int(math.ceil(math.log2(max(int(max_rays), 2)))))


def _mix64_inplace(z: np.ndarray, tmp: np.ndarray) -> None:
    """SplitMix64's finaliser on uint64 ``z`` in place (``tmp``: scratch of z's shape): a
    fixed, well-spread hash (uint64 arithmetic wraps modulo 2^64)."""
    u64 = np.uint64
    z += u64(0x9E3779B97F4A7C15)
    np.right_shift(z, u64(30), out=tmp)
    z ^= tmp
    z *= u64(0xBF58476D1CE4E5B9)
    np.right_shift(z, u64(27), out=tmp)
    z ^= tmp
    z *= u64(0x94D049BB133111EB)
    np.right_shift(z, u64(31), out=tmp)
    z ^= tmp


class LightSampler:
    """Jittered sample points in a light's box, recursively split along its longest axis.

    Parameters
    ----------
    position : float (3,), world metres, the box centre
    extent : float (3,) metres or None; None or all zeros makes a point light
    levels : int, 0..MAX_LEVELS; the finest cells are 2^levels
    points_per_cell : int >= 1, random points precomputed per finest cell
    rng : numpy Generator (only drawn from at construction)

    Attributes
    ----------
    points : float64 (2^levels, points_per_cell, 3), the precomputed points, world metres
    is_point : bool
    """

    def __init__(
        self,
        position: np.ndarray,
        extent: np.ndarray | None,
        levels: int,
        points_per_cell: int,
        rng: np.random.Generator,
    ) -> None:
        self.position = np.asarray(position, dtype=np.float64)
        if self.position.shape != (3,) or not np.isfinite(self.position).all():
            raise SamplingError(f"light position must be 3 finite metres, got {position}")
        ext = np.zeros(3) if extent is None else np.asarray(extent, dtype=np.float64)
        if ext.shape != (3,) or not np.isfinite(ext).all() or (ext < 0).any():
            raise SamplingError(f"light extent must be 3 finite metres >= 0, got {extent}")
        if not (0 <= int(levels) <= MAX_LEVELS):
            raise SamplingError(f"levels must be in [0, {MAX_LEVELS}], got {levels}")
        if int(points_per_cell) < 1:
            raise SamplingError(f"points_per_cell must be >= 1, got {points_per_cell}")
        self.extent = ext
        self.is_point = bool((ext == 0).all())
        self.levels = 0 if self.is_point else int(levels)
        self.points_per_cell = int(points_per_cell)
        # Split the box recursively along its longest axis: children of cell m are 2m, 2m+1
        lows = (self.position - ext / 2)[None, :]
        size = ext.copy()
        for _ in range(self.levels):
            axis = int(np.argmax(size))
            size[axis] /= 2
            upper = lows.copy()
            upper[:, axis] += size[axis]
            lows = np.stack([lows, upper], axis=1).reshape(-1, 3)
        self.cell_size = size
        # Precompute several random points per finest cell
        jitter = rng.random((lows.shape[0], self.points_per_cell, 3))
        self.points = lows[:, None, :] + jitter * size

    def __repr__(self) -> str:
        kind = "point" if self.is_point else f"extent {self.extent.tolist()} m"
        return f"LightSampler({kind}, {1 << self.levels} cells x {self.points_per_cell} points)"

    @property
    def max_samples(self) -> int:
        """Most samples one call can give (one per finest cell)."""
        return 1 << self.levels

    def _cut(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(level, index) of the n cells of the jittered set of size n."""
        if n < 1 or n > self.max_samples:
            raise SamplingError(
                f"n = {n} samples asked of a light split into {self.max_samples} cells "
                f"(levels={self.levels}); ask 1..{self.max_samples} or build more levels"
            )
        k = n.bit_length() - 1
        extra = n - (1 << k)
        split = np.arange(extra)
        level = np.concatenate([np.full(2 * extra, k + 1), np.full((1 << k) - extra, k)])
        index = np.concatenate(
            [np.stack([2 * split, 2 * split + 1], 1).ravel(), np.arange(extra, 1 << k)]
        )
        return level.astype(np.int64), index.astype(np.int64)

    def weights(self, n: int) -> np.ndarray:
        """float64 (n,): volume fraction of each cell of :meth:`samples` (sum 1)."""
        if self.is_point:
            return np.full(n, 1.0 / n)
        level, _ = self._cut(n)
        return np.ldexp(1.0, -level)

    def sample_index(self, n: int, keys: np.ndarray) -> np.ndarray:
        """Which precomputed point each cell of the size-n set gives each key, as flat indices.

        A fixed hash of (key, cell) picks the finest cell under each cell and the point in
        it: different keys (pixels, sub-pixels) get different points, the same key always
        the same ones, nothing is re-randomised. Computed in place on one uint64 array.

        Returns
        -------
        int64 (N, n): indices into ``points.reshape(-1, 3)`` (all 0 for a point light).
        """
        keys = np.asarray(keys, dtype=np.int64).reshape(-1)
        if self.is_point:
            return np.zeros((keys.size, n), np.int64)
        level, cell = self._cut(n)
        u64 = np.uint64
        span = np.left_shift(1, self.levels - level).astype(u64)  # finest cells under each
        salt = (level.astype(u64) << u64(40)) | cell.astype(u64)
        h = np.multiply(keys.astype(u64)[:, None], u64(0x100000001B3)) ^ salt[None, :]
        tmp = np.empty_like(h)
        _mix64_inplace(h, tmp)
        which = h.copy()
        _mix64_inplace(which, tmp)
        ppc = self.points_per_cell
        if ppc & (ppc - 1) == 0:
            which &= u64(ppc - 1)
        else:
            which %= u64(ppc)
        h &= span - u64(1)  # h % span: spans are powers of two
        h += cell.astype(u64) * span  # the finest cell (leaf)
        h *= u64(ppc)
        h += which
        return h.view(np.int64)

    def samples(self, n: int, pixel_index: int | np.ndarray = 0) -> np.ndarray:
        """One precomputed point per cell of the size-n jittered set (see :meth:`sample_index`).

        Parameters
        ----------
        n : int, 1..max_samples
        pixel_index : int or int array (N,): the keys of :meth:`sample_index`

        Returns
        -------
        float64 (n, 3) for a scalar ``pixel_index``, else (N, n, 3): world metres.
        """
        idx = np.asarray(pixel_index, dtype=np.int64)
        scalar = idx.ndim == 0
        idx = np.atleast_1d(idx)
        if self.is_point:
            out = np.broadcast_to(self.position, (idx.shape[0], n, 3)).copy()
        else:
            out = self.points.reshape(-1, 3)[self.sample_index(n, idx)]
        return out[0] if scalar else out


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (N, 3) each, orthogonal to the unit normals (N, 3) and to each other."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.sqrt(np.einsum("ij,ij->i", t1, t1))[:, None]
    return t1, np.cross(normals, t1)


def cosine_directions(
    frames: tuple[np.ndarray, np.ndarray, np.ndarray],
    stratum: np.ndarray,
    m: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Cosine-weighted unit directions, each jittered in its stratum.

    Parameters
    ----------
    frames : (t1, t2, n), float (N, 3) each: orthonormal tangents and the unit normal
    stratum : int (N,) in [0, m*m): cell (i, j) = divmod(stratum, m) of the unit square,
        mapped to the hemisphere by Malley's method (uniform disc, projected up)
    m : int, strata per side
    rng : numpy Generator

    Returns
    -------
    float64 (N, 3) unit directions; pdf = cos(theta) / pi.
    """
    t1, t2, n = frames
    i, j = np.divmod(np.asarray(stratum), m)
    u1 = (i + rng.random(i.shape[0])) / m
    phi = (2.0 * math.pi / m) * (j + rng.random(i.shape[0]))
    return malley_directions(u1, phi, (t1, t2, n))


def malley_directions(
    u1: np.ndarray, phi: np.ndarray, frames: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> np.ndarray:
    """Malley's method: the disc point (sqrt(u1), phi) projected up onto the hemisphere.

    Parameters
    ----------
    u1 : float array (...), in [0, 1): squared radius on the unit disc
    phi : float array (...), radians: angle on the disc
    frames : (t1, t2, n), float arrays (..., 3) broadcasting with ``u1[..., None]``:
        orthonormal tangents and the unit normal

    Returns
    -------
    float64 (..., 3) unit directions, cosine-weighted when (u1, phi / 2 pi) is uniform.
    """
    t1, t2, n = frames
    r = np.sqrt(u1)
    z = np.sqrt(np.maximum(1.0 - u1, 0.0))
    return (r * np.cos(phi))[..., None] * t1 + (r * np.sin(phi))[..., None] * t2 + z[..., None] * n


def cosine_directions_about(
    normals: np.ndarray, stratum: np.ndarray, m: int, rng: np.random.Generator
) -> np.ndarray:
    """:func:`cosine_directions` about unit normals (N, 3), their tangents made here."""
    t1, t2 = tangent_frames(normals)
    return cosine_directions((t1, t2, normals), stratum, m, rng)


def unit_square_strata(
    n: int, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """n stratified points in the unit square, float64 (count, n) each for u1 and u2.

    A jittered m x m grid when n = m^2 (point k in cell divmod(k, m)), else a Latin
    hypercube (n strata along each axis, paired by a random permutation per row).
    """
    m = math.isqrt(n)
    if m * m == n:
        i, j = np.divmod(np.arange(n), m)
        return (i + rng.random((count, n))) / m, (j + rng.random((count, n))) / m
    perm = np.argsort(rng.random((count, n)), axis=1)
    u1 = (np.arange(n) + rng.random((count, n))) / n
    u2 = (perm + rng.random((count, n))) / n
    return u1, u2


def triangle_strata(triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n stratified uniform points on each triangle, float64 (M, n, 3), metres.

    :func:`unit_square_strata` mapped by the area-preserving warp
    p = (1 - sqrt(u1)) v0 + sqrt(u1) (1 - u2) v1 + sqrt(u1) u2 v2.

    Parameters
    ----------
    triangles : float array (M, 3, 3), metres
    n : int >= 1, points per triangle (a square m^2 gives a jittered m x m grid)
    rng : numpy Generator
    """
    tri = np.asarray(triangles, dtype=np.float64)
    u1, u2 = unit_square_strata(n, tri.shape[0], rng)
    s = np.sqrt(u1)
    w = np.stack([1.0 - s, s * (1.0 - u2), s * u2], axis=-1)  # (M, n, 3) barycentrics
    return np.matmul(w, tri)


def stratified_triangle_points(
    triangles: np.ndarray, m: int, rng: np.random.Generator
) -> np.ndarray:
    """m x m stratified uniform points on each triangle (jittered grid, area-preserving warp).

    Parameters
    ----------
    triangles : float array (M, 3, 3), metres
    m : int, strata per side (m*m points)
    rng : numpy Generator

    Returns
    -------
    float64 (M, m*m, 3) points, metres.
    """
    return triangle_strata(triangles, m * m, rng)


def cone_directions(
    axis: np.ndarray, cos_max: np.ndarray, m: int, rng: np.random.Generator
) -> np.ndarray:
    """Uniform unit directions (N, 3) in cones of half-angle cosine ``cos_max`` (N,) about unit
    ``axis`` (N, 3), the n-th direction jittered in stratum n mod m*m of an m x m grid (the
    final gather toward an inserted object's bounding sphere)."""
    n = axis.shape[0]
    i, j = np.divmod(np.arange(n) % (m * m), m)
    u1 = (i + rng.random(n)) / m
    u2 = (j + rng.random(n)) / m
    cos_t = 1.0 - u1 * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t**2, 0.0))
    phi = 2.0 * math.pi * u2
    t1, t2 = tangent_frames(axis)
    return (
        (sin_t * np.cos(phi))[:, None] * t1
        + (sin_t * np.sin(phi))[:, None] * t2
        + (cos_t[:, None] * axis)
    )
