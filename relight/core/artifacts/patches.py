"""The ``patches`` artifact: radiosity patches of the scene, and their typed load and save.

The ``patches`` stage (:mod:`relight.transport.patches`) cuts every polygon of the scene into
small triangles (:func:`relight.transport.patch_split.make_patches`); every later stage reads
them back with :func:`load_patches`.

=====================  ==============================================================
``<array>.npy``        one per array of :class:`Patches` (:data:`ARRAYS`)
``patches.json``       ``format`` (:data:`FORMAT`), ``polygon_names``, ``target_size_m``,
                       ``dropped_zero_area``, ``nonconforming_polygons``, counts
=====================  ==============================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from relight.core.artifacts.arrays import load_array, read_header, save_arrays, write_header

if TYPE_CHECKING:
    import scipy.sparse

FORMAT = "relight-patches/1"
"""The format tag of ``patches.json``."""

ARRAYS = (
    "vertices",
    "triangles",
    "centers",
    "normals",
    "areas",
    "polygon",
    "vertex_polygon",
    "source_face",
)
"""The arrays of :class:`Patches`, one ``.npy`` file each."""


class PatchError(ValueError):
    """Bad input to patch meshing, or an unreadable patch directory (says what and where)."""


@dataclass(frozen=True)
class Patches:
    """Radiosity patches: triangles over vertices that no two polygons share.

    Attributes
    ----------
    vertices : float64 (P_v, 3), world metres
    triangles : int64 (P, 3), indices into ``vertices``; one patch per triangle
    centers : float64 (P, 3), centroids, metres
    normals : float64 (P, 3), unit, oriented like the source faces
    areas : float64 (P,), m^2, all > 0
    polygon : int64 (P,), index into ``polygon_names``
    polygon_names : tuple of str
    vertex_polygon : int64 (P_v,), the polygon each vertex belongs to
    source_face : int64 (P,), index of the input mesh face each patch was cut from
    target_size_m : float, the target edge length used
    dropped_zero_area : int, zero-area patches dropped
    nonconforming_polygons : tuple of str, polygons meshed with per-triangle grids
        (T-junctions possible where their triangles meet)
    """

    vertices: np.ndarray
    triangles: np.ndarray
    centers: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    polygon: np.ndarray
    polygon_names: tuple[str, ...]
    vertex_polygon: np.ndarray
    source_face: np.ndarray = field(default=None)  # type: ignore[assignment]
    target_size_m: float = math.nan
    dropped_zero_area: int = 0
    nonconforming_polygons: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.triangles.shape[0])

    def vertex_adjacency(self) -> scipy.sparse.csr_matrix:
        """Area weights from patches to vertices: (P_v, P) CSR, each non-empty row sums to 1.

        ``W[v, p] = A_p / sum(A_q for patches q touching v)`` for the patches ``p``
        touching vertex ``v``, so ``W @ patch_values`` averages patch values at vertices.
        """
        import scipy.sparse

        n_patches = len(self)
        rows = np.asarray(self.triangles).ravel()
        cols = np.repeat(np.arange(n_patches), 3)
        weights = np.repeat(np.asarray(self.areas, dtype=np.float64), 3)
        w = scipy.sparse.csr_matrix(
            (weights, (rows, cols)), shape=(self.vertices.shape[0], n_patches)
        )
        total = np.asarray(w.sum(axis=1)).ravel()
        scale = np.divide(1.0, total, out=np.zeros_like(total), where=total > 0)
        return scipy.sparse.diags(scale) @ w


def save_patches(p: Patches, directory: Path) -> None:
    """Write ``p`` as one ``.npy`` per array plus ``patches.json`` (names and scalars)."""
    directory = Path(directory)
    save_arrays(directory, {name: getattr(p, name) for name in ARRAYS})
    meta = {
        "format": FORMAT,
        "polygon_names": list(p.polygon_names),
        "target_size_m": p.target_size_m,
        "dropped_zero_area": p.dropped_zero_area,
        "nonconforming_polygons": list(p.nonconforming_polygons),
        "patches": len(p),
        "vertices": int(p.vertices.shape[0]),
    }
    write_header(directory / "patches.json", meta)


def load_patches(directory: Path, mmap: bool = True) -> Patches:
    """Read what :func:`save_patches` wrote; arrays memory-mapped read-only if ``mmap``.

    Raises
    ------
    PatchError
        A missing or unreadable file, another format tag, or arrays that disagree with the
        header.
    """
    directory = Path(directory)
    meta = read_header(directory / "patches.json", FORMAT, PatchError, "patch metadata")
    arrays = {
        name: load_array(directory / f"{name}.npy", PatchError, "patch array", mmap)
        for name in ARRAYS
    }
    if arrays["triangles"].shape != (meta["patches"], 3):
        raise PatchError(
            f"{directory}: triangles.npy has shape {arrays['triangles'].shape}, "
            f"patches.json says {meta['patches']} patches"
        )
    return Patches(
        polygon_names=tuple(meta["polygon_names"]),
        target_size_m=float(meta["target_size_m"]),
        dropped_zero_area=int(meta["dropped_zero_area"]),
        nonconforming_polygons=tuple(meta["nonconforming_polygons"]),
        **arrays,
    )
