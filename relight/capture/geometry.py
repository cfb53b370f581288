"""Stage ``geometry``: the scene's mesh with its named polygons (step 2 of the pipeline).

The bundle gives the room as one mesh file whose polygons (floor, walls, furniture faces) are
named: by OBJ groups or objects, a PLY ``polygon`` face attribute, or glTF nodes
(:func:`relight.core.mesh_io.load_polygon_mesh`). Every later stage reads it back as a
:class:`~relight.core.mesh_io.PolygonMesh` from the PLY this stage writes
(:mod:`relight.core.artifacts.geometry`). A polygon is one surface of one reflectance, the
unit the inverse radiosity of Grosch, Müller, Kresse 2003 (section 2.2) solves for.

==============  =======================================================================
``max_faces``   largest mesh accepted, triangles (a bigger one is refused, not simplified)
==============  =======================================================================
"""

from __future__ import annotations

from pydantic import Field

from relight.core.artifacts.geometry import geometry_source_file, write_geometry
from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage


class GeometryParams(StageParams):
    max_faces: int = Field(2_000_000, ge=1, description="largest mesh accepted, triangles")


@stage(
    name="geometry",
    version="1",
    inputs={"source": "geometry.source"},
    outputs=("geometry",),
    params=GeometryParams,
    libraries=("trimesh", "numpy"),
    exports={"geometry/geometry.ply": "geometry.ply"},
)
def geometry(ctx: StageContext) -> None:
    """Load the mesh with its named polygons and write it as PLY with a `polygon` face attribute."""
    from relight.core.mesh_io import MeshFormatError, load_polygon_mesh

    source = geometry_source_file(ctx.input("source"))
    try:
        mesh = load_polygon_mesh(source, max_faces=ctx.params.max_faces)
    except MeshFormatError as exc:
        raise StageFailure(f"geometry: {exc}") from None
    write_geometry(mesh, ctx.output("geometry"))
    ctx.figures.update(
        vertices=int(len(mesh.vertices)),
        triangles=int(len(mesh.faces)),
        polygons=len(mesh.polygon_names),
    )
