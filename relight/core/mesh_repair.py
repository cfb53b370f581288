"""Clean (and optionally simplify) a triangle mesh with MeshLab's filters (pymeshlab).

Meshes that come from point clouds (the object hulls of ``reconstruct_geometry``) or from
users (uploaded object meshes) can repeat vertices, repeat faces or hold faces of no area;
the radiosity solution and the ray casters count each such face as a patch or a hit, so they
are removed before the mesh is used. :func:`repair_mesh` runs, in this order:

1. ``meshing_merge_close_vertices`` (vertices within ``merge_distance`` of each other become
   one; skipped when it is 0) and ``meshing_remove_duplicate_vertices`` (exact repeats);
2. ``meshing_remove_duplicate_faces`` (the same three vertices again, in any order; of two
   that disagree in winding one is kept, MeshLab's choice);
3. ``meshing_remove_null_faces`` (faces of exactly zero area);
4. ``meshing_remove_unreferenced_vertices``;
5. with ``max_faces``, ``meshing_decimation_quadric_edge_collapse`` (Garland and Heckbert's
   quadric error metric) down to that many faces, normals and topology preserved.

A mesh that needs none of it comes back *unchanged* (the same values, in the same order), so
cleaning a clean mesh changes no result. Faces keep their winding (front side). This is the
only module that imports pymeshlab.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np


class MeshRepairError(ValueError):
    """A mesh that cannot be repaired (bad shapes, indices out of range, non-finite values)."""


@dataclass(frozen=True)
class RepairOptions:
    """How :func:`repair_mesh` cleans a mesh.

    Attributes
    ----------
    merge_distance : vertices closer than this (units of the mesh, >= 0) are merged into
        one; 0 merges only exact duplicates
    max_faces : simplify to at most this many faces (quadric edge collapse); None keeps
        every face
    """

    merge_distance: float = 0.0
    max_faces: int | None = None


@dataclass(frozen=True)
class RepairReport:
    """What :func:`repair_mesh` changed, step by step (counts of vertices and faces)."""

    vertices_in: int
    faces_in: int
    merged_vertices: int = 0
    """Vertices merged into another (close or duplicate)."""
    collapsed_faces: int = 0
    """Faces dropped because a merge left them with a repeated vertex."""
    duplicate_faces: int = 0
    null_faces: int = 0
    """Faces of zero area dropped."""
    unreferenced_vertices: int = 0
    simplified_faces: int = 0
    """Faces removed by the simplification."""
    vertices_out: int = 0
    faces_out: int = 0

    @property
    def changed(self) -> bool:
        """Whether any step changed the mesh."""
        return (self.vertices_out, self.faces_out) != (self.vertices_in, self.faces_in)

    def as_dict(self) -> dict[str, int]:
        """The counts as plain JSON data (for a stage's figures)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class RepairedMesh:
    """A cleaned mesh and what was done to it.

    Attributes
    ----------
    vertices : float64 (V, 3), the input's units
    faces : int64 (F, 3), indices into ``vertices``, winding as in the input
    report : the counts of every step
    """

    vertices: np.ndarray
    faces: np.ndarray
    report: RepairReport


def _checked(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 (N, 3) vertices and int64 (M, 3) faces, or a MeshRepairError saying what is wrong."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshRepairError(f"vertices must be (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise MeshRepairError(f"faces must be integer (M, 3), got {f.dtype} {f.shape}")
    if not np.isfinite(v).all():
        raise MeshRepairError("vertices hold non-finite coordinates")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise MeshRepairError(
            f"face indices span {int(f.min())}..{int(f.max())} but there are {len(v)} vertices"
        )
    return v, f.astype(np.int64)


def _run_filters(meshes: Any, options: RepairOptions) -> RepairReport:
    """Apply the filters of the module docstring to the current mesh of ``meshes`` (a
    ``pymeshlab.MeshSet``), counting what each step removes."""
    import pymeshlab

    def counts() -> tuple[int, int]:
        mesh = meshes.current_mesh()
        return mesh.vertex_number(), mesh.face_number()

    n_v_in, n_f_in = counts()
    # Merge close and duplicate vertices (faces left with a repeated vertex go with them)
    if options.merge_distance > 0:
        meshes.meshing_merge_close_vertices(threshold=pymeshlab.PureValue(options.merge_distance))
    meshes.meshing_remove_duplicate_vertices()
    n_v, n_f = counts()
    merged, collapsed = n_v_in - n_v, n_f_in - n_f
    # Drop repeated and zero-area faces, then the vertices no face uses
    meshes.meshing_remove_duplicate_faces()
    duplicate = n_f - counts()[1]
    meshes.meshing_remove_null_faces()
    null = n_f - duplicate - counts()[1]
    meshes.meshing_remove_unreferenced_vertices()
    unreferenced = n_v - counts()[0]
    # Simplify to the face budget
    n_f = counts()[1]
    simplified = 0
    if options.max_faces is not None and n_f > options.max_faces:
        meshes.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(options.max_faces), preservenormal=True, preservetopology=True
        )
        meshes.meshing_remove_unreferenced_vertices()
        simplified = n_f - counts()[1]
    n_v, n_f = counts()
    return RepairReport(
        vertices_in=n_v_in,
        faces_in=n_f_in,
        merged_vertices=merged,
        collapsed_faces=collapsed,
        duplicate_faces=duplicate,
        null_faces=null,
        unreferenced_vertices=unreferenced,
        simplified_faces=simplified,
        vertices_out=n_v,
        faces_out=n_f,
    )


def repair_mesh(
    vertices: np.ndarray, faces: np.ndarray, options: RepairOptions = RepairOptions()
) -> RepairedMesh:
    """Clean a triangle mesh: merge close and duplicate vertices, drop duplicate and zero-area
    faces and unreferenced vertices, and optionally simplify it (see the module docstring).

    Parameters
    ----------
    vertices : float (N, 3)
    faces : int (M, 3), indices into ``vertices``
    options : merge distance and face budget

    Returns
    -------
    RepairedMesh
        The input itself (as float64 / int64) when nothing needed changing (a mesh
        without faces too).
    """
    import pymeshlab

    v, f = _checked(vertices, faces)
    if options.merge_distance < 0:
        raise MeshRepairError(f"merge_distance {options.merge_distance} must be >= 0")
    if options.max_faces is not None and options.max_faces < 1:
        raise MeshRepairError(f"max_faces {options.max_faces} must be >= 1")
    if len(f) == 0:
        return RepairedMesh(v, f, RepairReport(len(v), 0, vertices_out=len(v)))
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
    report = _run_filters(meshes, options)
    if not report.changed:
        return RepairedMesh(v, f, report)
    mesh = meshes.current_mesh()
    return RepairedMesh(
        np.asarray(mesh.vertex_matrix(), dtype=np.float64),
        np.asarray(mesh.face_matrix(), dtype=np.int64),
        report,
    )
