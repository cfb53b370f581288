"""Bodies of the geometry and patch stages (kept apart so declaring the DAG imports no mesh
library)."""

from __future__ import annotations

import json
from pathlib import Path

from relight.pipeline.stage import StageContext, StageFailure


def single_file(tree: Path, what: str) -> Path:
    """The one data file of a one-file artifact tree."""
    files = [p for p in tree.iterdir() if p.is_file() and not p.name.startswith(".")]
    if len(files) != 1:
        raise StageFailure(f"{what}: expected one file, found {sorted(p.name for p in files)}")
    return files[0]


def load_geometry(tree: Path):
    """The scene's PolygonMesh from a ``geometry`` artifact."""
    from relight.core.mesh_io import load_polygon_mesh

    return load_polygon_mesh(tree / "geometry.ply")


def run_geometry(ctx: StageContext) -> None:
    from relight.core.mesh_io import MeshFormatError, load_polygon_mesh, write_polygon_ply

    source = single_file(ctx.input("source"), "geometry.source")
    try:
        mesh = load_polygon_mesh(source, max_faces=ctx.params.max_faces)
    except MeshFormatError as exc:
        raise StageFailure(f"geometry: {exc}") from None
    out = ctx.output("geometry")
    write_polygon_ply(mesh, out / "geometry.ply")
    (out / "polygons.json").write_text(json.dumps({"polygons": list(mesh.polygon_names)}, indent=1))
    ctx.figures.update(
        vertices=int(len(mesh.vertices)),
        triangles=int(len(mesh.faces)),
        polygons=len(mesh.polygon_names),
    )


def run_patches(ctx: StageContext) -> None:
    from relight.transport.patch_split import make_patches, save_patches

    mesh = load_geometry(ctx.input("geometry"))
    patches = make_patches(mesh, ctx.params.target_size_m)
    save_patches(patches, ctx.output("patches"))
    ctx.figures.update(patches=int(len(patches.areas)), area_m2=float(patches.areas.sum()))


def run_form_factors(ctx: StageContext) -> None:
    import numpy as np

    from relight.transport.form_factor_sampling import FormFactorError, form_factors
    from relight.transport.patch_split import load_patches
    from relight.transport.raycast import RayCaster

    p = ctx.params
    patches = load_patches(ctx.input("patches"))
    triangles = np.asarray(patches.vertices)[np.asarray(patches.triangles)]
    caster = RayCaster(patches.vertices, patches.triangles)
    try:
        result = form_factors(
            triangles,
            caster,
            rng=np.random.default_rng(p.seed),
            normals=np.asarray(patches.normals),
            samples_far=p.samples_far,
            samples_near=p.samples_near,
            hemisphere_strata=p.hemisphere_strata,
            max_patches=p.max_patches,
        )
    except FormFactorError as exc:
        raise StageFailure(f"form_factors: {exc}") from None
    out = ctx.output("form_factors")
    np.save(out / "F.npy", result.F)
    np.save(out / "row_stderr.npy", result.row_stderr)
    np.save(out / "row_sum.npy", result.row_sum)
    ctx.figures.update(
        patches=int(result.F.shape[0]),
        rays=int(result.rays),
        near_pairs=int(result.near_pairs),
        far_pairs=int(result.far_pairs),
        memory_bytes=int(result.memory_bytes),
        row_sum_max=float(result.row_sum.max()),
        row_stderr_max=float(result.row_stderr.max()),
        degenerate_patches=int(result.degenerate.sum()),
    )
