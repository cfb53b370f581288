"""The artifacts a bundle itself supplies ("sources"), put into the store by content.

The manifest is split into small JSON artifacts, one per concern, so that changing the
render request does not invalidate the reconstruction, and a new photograph invalidates
only what reads photographs. A source that stands for a stage's output (``hdr``,
``cameras``, ``geometry.source``, ``light.position``) is what makes the planner skip that
stage.

Source artifacts (name: tree contents):

- ``scene.views``: ``views.json`` — view names in order, and which have HDR or brackets.
- ``photos.brackets``: ``brackets.json`` and ``<view>/<i><ext>`` — the LDR exposure brackets.
- ``hdr`` (only when every view has ``hdr``): ``<view><ext>`` — the linear HDR photographs;
  ``photos.given_hdr`` holds those given when only some views have one.
- ``photos.reconstruction``: extra photos for camera and geometry reconstruction.
- ``cameras``: the COLMAP model folder as given.
- ``geometry.source``: the mesh file as given (``mesh<ext>``).
- ``known_reflectance``, ``light.annotations``, ``scale``: JSON of those manifest keys.
- ``light.position``: ``light_position.json`` when the manifest gives ``light.position``.
- ``render.view`` and ``render.request`` (``request.json`` + ``objects/<name><ext>``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from relight.pipeline.bundle import Bundle
from relight.pipeline.manifest import Render
from relight.pipeline.store import ArtifactStore


def _json_bytes(data: Any) -> bytes:
    return (json.dumps(data, indent=1, sort_keys=True) + "\n").encode()


def render_request_files(render: Render, base: Path) -> dict[str, Path | bytes]:
    """The ``render.request`` tree of a render section (mesh paths relative to ``base``)."""
    files: dict[str, Path | bytes] = {}
    objects = []
    for obj in render.objects:
        rel = f"objects/{obj.name}{Path(obj.mesh).suffix.lower()}"
        files[rel] = base / obj.mesh
        entry = obj.model_dump(mode="json")
        entry["mesh"] = rel
        objects.append(entry)
    request = {
        "view": render.view,
        "objects": objects,
        "shadow_rays": render.shadow_rays,
        "supersample": render.supersample,
    }
    files["request.json"] = _json_bytes(request)
    return files


def put_sources(store: ArtifactStore, bundle: Bundle) -> dict[str, str]:
    """Store every source artifact of a bundle; returns ``{artifact name: tree digest}``."""
    m = bundle.manifest
    sources: dict[str, str] = {}

    def put_json(name: str, filename: str, data: Any) -> None:
        sources[name] = store.put_files({filename: _json_bytes(data)})

    views = [
        {"name": v.name, "has_hdr": v.hdr is not None, "brackets": len(v.exposures)}
        for v in m.views
    ]
    put_json("scene.views", "views.json", {"views": views})

    bracket_files: dict[str, Path | bytes] = {}
    bracket_index = {}
    for v in m.views:
        entries = []
        for i, exposure in enumerate(v.exposures):
            rel = f"{v.name}/{i}{Path(exposure.file).suffix.lower()}"
            bracket_files[rel] = bundle.path(exposure.file)
            entries.append({"file": rel, "exposure_time": exposure.exposure_time})
        bracket_index[v.name] = entries
    bracket_files["brackets.json"] = _json_bytes(bracket_index)
    sources["photos.brackets"] = store.put_files(bracket_files)

    given_hdr = {
        f"{v.name}{Path(v.hdr).suffix.lower()}": bundle.path(v.hdr)
        for v in m.views
        if v.hdr is not None
    }
    if len(given_hdr) == len(m.views):
        sources["hdr"] = store.put_files(given_hdr)
    elif given_hdr:
        sources["photos.given_hdr"] = store.put_files(given_hdr)
    if m.photos_for_reconstruction is not None:
        sources["photos.reconstruction"] = store.put_tree_from(
            bundle.path(m.photos_for_reconstruction)
        )
    if m.cameras is not None:
        sources["cameras"] = store.put_tree_from(bundle.path(m.cameras))
    if m.geometry is not None:
        sources["geometry.source"] = store.put_files(
            {f"mesh{Path(m.geometry).suffix.lower()}": bundle.path(m.geometry)}
        )

    put_json(
        "known_reflectance", "known_reflectance.json", m.known_reflectance.model_dump(mode="json")
    )
    annotations = m.light.model_dump(mode="json", exclude={"position"})
    put_json("light.annotations", "light_annotations.json", annotations)
    if m.light.position is not None:
        put_json(
            "light.position",
            "light_position.json",
            {
                "position": m.light.position,
                "extent": m.light.extent,
                "fit": None,
                "source": "bundle",
            },
        )
    put_json("scale", "scale.json", m.scale.model_dump(mode="json") if m.scale else None)
    if m.render is not None:
        sources.update(render_sources(store, m.render, bundle.root))
    return sources


def render_sources(store: ArtifactStore, render: Render, base: Path) -> dict[str, str]:
    """``render.view`` and ``render.request`` for one insertion request."""
    return {
        "render.view": store.put_files({"view.json": _json_bytes({"view": render.view})}),
        "render.request": store.put_files(render_request_files(render, base)),
    }
