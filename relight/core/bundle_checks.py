"""File-level bundle checks: what the manifest names must be readable and consistent
(images that decode in full within the pixel limit, a COLMAP model with every view, a
geometry with the named polygon, object meshes). ``relight validate`` reports them all."""

from __future__ import annotations

from relight.pipeline.bundle import Bundle, Problem, register_bundle_check

MAX_PIXELS = 64_000_000
"""Largest photograph accepted, pixels (checked from the header, before decoding)."""


@register_bundle_check("images")
def check_images(bundle: Bundle) -> list[Problem]:
    """Every photograph decoded in full (a damaged or truncated file, or NaN/inf pixels, is
    refused here rather than failing a stage later); the header's size is checked first, so
    a decompression bomb never reaches the decoder. Messages name the bundle path."""
    from relight.core.imageio import ImageReadError, image_size, read_image

    problems = []
    for key, rel in bundle.manifest.referenced_files():
        if not key.startswith("views"):
            continue
        path = bundle.path(rel)
        try:
            size = image_size(path)
            if size.width * size.height > MAX_PIXELS:
                problems.append(
                    Problem(key, f"{rel}: {size.width}x{size.height} exceeds {MAX_PIXELS} px")
                )
                continue
            read_image(path, max_pixels=MAX_PIXELS)
        except ImageReadError as exc:
            problems.append(Problem(key, str(exc).replace(str(path), rel)))
    return problems


@register_bundle_check("cameras")
def check_cameras(bundle: Bundle) -> list[Problem]:
    from relight.core.cameras import CameraModelError, load_cameras

    m = bundle.manifest
    if m.cameras is None:
        return []
    try:
        cameras = load_cameras(bundle.path(m.cameras))
    except CameraModelError as exc:
        return [Problem("cameras", str(exc))]
    problems = []
    for i, view in enumerate(m.views):
        if view.name not in cameras:
            names = sorted(cameras)
            problems.append(
                Problem(
                    f"views[{i}].name",
                    f"{view.name!r} is not an image of the "
                    f"COLMAP model in {m.cameras!r} (it has {names})",
                )
            )
    return problems


@register_bundle_check("geometry")
def check_geometry(bundle: Bundle) -> list[Problem]:
    from relight.core.mesh_io import MeshFormatError, load_polygon_mesh

    m = bundle.manifest
    problems = []
    if m.geometry is not None:
        try:
            mesh = load_polygon_mesh(bundle.path(m.geometry))
        except MeshFormatError as exc:
            problems.append(Problem("geometry", str(exc)))
        else:
            name = m.known_reflectance.polygon
            if name is not None and name not in mesh.polygon_names:
                problems.append(
                    Problem(
                        "known_reflectance.polygon",
                        f"no polygon {name!r} in {m.geometry} (it has {list(mesh.polygon_names)})",
                    )
                )
    if m.render is not None:
        for i, obj in enumerate(m.render.objects):
            try:
                load_polygon_mesh(bundle.path(obj.mesh))
            except MeshFormatError as exc:
                problems.append(Problem(f"render.objects[{i}].mesh", str(exc)))
    return problems
