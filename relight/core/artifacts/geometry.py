"""The ``geometry`` artifact (the scene's mesh with named polygons) and its source.

=========================  ===============================================================
``geometry.source``        the bundle's mesh: one file (OBJ, PLY or glTF, read by
                           :func:`relight.core.mesh_io.load_polygon_mesh`)
``geometry/geometry.ply``  the mesh as PLY with a ``polygon`` face attribute
``geometry/polygons.json`` ``{"polygons": [name, ...]}``, the polygon names in index order
=========================  ===============================================================
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from relight.pipeline.stage import StageFailure

if TYPE_CHECKING:
    from relight.core.mesh_io import PolygonMesh


def geometry_source_file(tree: Path) -> Path:
    """The one mesh file of a ``geometry.source`` tree (hidden files ignored)."""
    files = [p for p in Path(tree).iterdir() if p.is_file() and not p.name.startswith(".")]
    if len(files) != 1:
        raise StageFailure(
            f"geometry.source: expected one file, found {sorted(p.name for p in files)}"
        )
    return files[0]


def write_geometry(mesh: PolygonMesh, out: Path) -> None:
    """``geometry.ply`` and ``polygons.json`` of a ``geometry`` artifact."""
    from relight.core.mesh_io import write_polygon_ply

    out = Path(out)
    write_polygon_ply(mesh, out / "geometry.ply")
    (out / "polygons.json").write_text(json.dumps({"polygons": list(mesh.polygon_names)}, indent=1))


def load_geometry(tree: Path) -> PolygonMesh:
    """The scene's :class:`~relight.core.mesh_io.PolygonMesh` from a ``geometry`` artifact."""
    from relight.core.mesh_io import load_polygon_mesh

    return load_polygon_mesh(Path(tree) / "geometry.ply")
