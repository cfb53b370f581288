"""A bundle with only photographs (no cameras, no geometry) runs through reconstruction into
the light-transport stages: cameras by COLMAP, geometry by plane segmentation, then the
patches and patch radiosities of the reconstructed room (issue 6)."""

from __future__ import annotations

import json
import shutil

import numpy as np

from relight.core.mesh_io import load_polygon_mesh
from relight.pipeline.bundle import open_bundle
from relight.pipeline.executor import InlineExecutor, plugin_stages
from relight.pipeline.runner import DagRunner
from relight.pipeline.store import ArtifactStore
from relight.pipeline.workflow import plan_bundle, prepare
from tests.multiview_scene import distance_scale, make_scene

DISTANCE_PIXELS = [[60.0, 100.0], [240.0, 340.0]]
STAGES = ("reconstruct_cameras", "reconstruct_geometry", "geometry", "patches", "patch_radiosity")


def test_photos_only_bundle_reconstructs_and_runs_on(tmp_path_factory):
    scene = make_scene(tmp_path_factory.getbasetemp() / "multiview_room")
    root = tmp_path_factory.mktemp("photos_only")
    bundle = root / "bundle"
    (bundle / "photos").mkdir(parents=True)
    views = []
    for name in scene.views:
        shutil.copyfile(scene.hdr_dir / f"{name}.exr", bundle / "photos" / f"{name}.exr")
        views.append({"name": name, "hdr": f"photos/{name}.exr"})
    manifest = {
        "format": "relight-bundle/1",
        "units": "meters",
        "views": views,
        "known_reflectance": {
            "view": "view0",
            "pixels": [[200.0, 320.0], [280.0, 320.0], [240.0, 350.0]],
            "rgb": [0.5, 0.5, 0.5],
        },
        "light": {"position": [2.0, 1.5, 2.3]},
        "scale": distance_scale(scene, "view0", DISTANCE_PIXELS),
    }
    (bundle / "scene.json").write_text(json.dumps(manifest, indent=1))

    plan = {o.name: o.status for o in plan_bundle(bundle, root / "store").outcomes}
    assert plan["reconstruct_cameras"] == "will run"
    assert plan["reconstruct_geometry"] == "will run"
    assert plan["hdr_merge"] == "skipped" and plan["light_position"] == "skipped"

    store = ArtifactStore(root / "store")
    with open_bundle(bundle) as opened:
        prepared = prepare(store, opened)
    specs = {k: v for k, v in plugin_stages().items() if k in STAGES}
    runner = DagRunner(store, specs, {k: prepared.runner.params[k] for k in specs})
    result = runner.run(prepared.sources, prepared.facts, InlineExecutor())
    for name in STAGES:
        outcome = result.outcome(name)
        assert outcome.status == "ran", (name, outcome.error)
    mesh = load_polygon_mesh(store.tree_path(result.artifacts["geometry"]) / "geometry.ply")
    assert "floor" in mesh.polygon_names
    extent = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    print(f"reconstructed room extent {np.round(extent, 3)} m, truth {scene.size_m}")
    assert np.allclose(np.sort(extent), np.sort(scene.size_m), atol=0.05)
    seen = result.outcome("patch_radiosity").figures["seen_patches"]
    assert seen > 0.5 * result.outcome("patches").figures["patches"]
