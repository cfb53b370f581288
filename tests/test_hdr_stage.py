"""The hdr_merge stage inside the DAG: a bundle with brackets only gets its HDR merged, and
the merged radiance matches the HDR photograph the bundle would have given (issue 6)."""

from __future__ import annotations

import json
import shutil

import numpy as np

from relight.core.imageio import read_image
from relight.pipeline.bundle import open_bundle
from relight.pipeline.executor import InlineExecutor, plugin_stages
from relight.pipeline.runner import DagRunner
from relight.pipeline.store import ArtifactStore
from relight.pipeline.workflow import prepare

LOG_CORRELATION_MIN = 0.99
MEDIAN_REL_ERROR_MAX = 0.03


def test_brackets_only_bundle_is_merged(example_room, tmp_path):
    bundle_dir = tmp_path / "bundle"
    shutil.copytree(example_room / "bundle", bundle_dir)
    manifest = json.loads((bundle_dir / "scene.json").read_text())
    for view in manifest["views"]:
        view.pop("hdr")
    (bundle_dir / "scene.json").write_text(json.dumps(manifest))
    store = ArtifactStore(tmp_path / "store")
    with open_bundle(bundle_dir) as bundle:
        prepared = prepare(store, bundle)
    assert "hdr" not in prepared.sources
    specs = {"hdr_merge": plugin_stages()["hdr_merge"]}
    runner = DagRunner(store, specs, {"hdr_merge": prepared.runner.params["hdr_merge"]})
    result = runner.run(prepared.sources, prepared.facts, InlineExecutor())
    outcome = result.outcome("hdr_merge")
    assert outcome.status == "ran", outcome.error
    merged = read_image(store.tree_path(result.artifacts["hdr"]) / "view0.exr")
    truth = read_image(example_room / "bundle" / "photos" / "view0.exr")[..., :3]
    lum_m, lum_t = merged.mean(axis=-1), truth.mean(axis=-1)
    ok = (lum_m > 0) & (lum_t > 1e-4 * lum_t.max())
    corr = np.corrcoef(np.log(lum_m[ok]), np.log(lum_t[ok]))[0, 1]
    scale = np.median(lum_t[ok] / lum_m[ok])
    rel = np.median(np.abs(scale * lum_m[ok] - lum_t[ok]) / lum_t[ok])
    print(f"merged vs view0.exr: log-luminance correlation {corr:.4f}, median rel error {rel:.4f}")
    assert corr >= LOG_CORRELATION_MIN
    assert rel <= MEDIAN_REL_ERROR_MAX
    assert outcome.figures["view0"]["brackets"] == 5
    response_tree = store.tree_path(result.artifacts["camera_response"])
    assert np.load(response_tree / "response.npy").shape == (256, 3)
    assert (response_tree / "response.png").stat().st_size > 1000
