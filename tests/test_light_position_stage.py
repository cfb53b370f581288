"""The light_position stage on real bundles: annotated pixels become shadow lines and planes
through the geometry, including shadow corners hidden behind their occluder (issue 4)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from relight.pipeline.bundle import open_bundle
from relight.pipeline.executor import InlineExecutor, plugin_stages
from relight.pipeline.runner import DagRunner
from relight.pipeline.store import ArtifactStore
from relight.pipeline.workflow import prepare

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "examples" / "demo-room"


def fit_position(bundle_dir: Path, store_root: Path) -> tuple[np.ndarray, dict]:
    store = ArtifactStore(store_root)
    with open_bundle(bundle_dir) as bundle:
        prepared = prepare(store, bundle)
    specs = {k: v for k, v in plugin_stages().items() if k in ("geometry", "light_position")}
    runner = DagRunner(store, specs, {k: prepared.runner.params[k] for k in specs})
    result = runner.run(prepared.sources, prepared.facts, InlineExecutor())
    outcome = result.outcome("light_position")
    assert outcome.status == "ran", outcome.error
    tree = store.tree_path(result.artifacts["light.position"])
    data = json.loads((tree / "light_position.json").read_text())
    return np.array(data["position"]), data


def test_demo_room_light_position_within_its_reported_uncertainty(tmp_path):
    position, data = fit_position(DEMO / "bundle", tmp_path / "store")
    truth = np.array(json.loads((DEMO / "truth.json").read_text())["light_position"])
    error = np.linalg.norm(position - truth)
    std = np.array(data["refinement"]["std_m"])
    print(f"demo-room light position error {error * 100:.2f} cm, std {std * 100} cm")
    assert data["source"] == "fit+photometric"
    assert error < 0.02
    assert np.all(np.abs(position - truth) < 4 * std + 0.002)
    assert data["fit"]["lines"] + data["fit"]["planes"] >= 3
    assert np.isfinite(data["fit"]["condition_number"])


def test_hidden_shadow_corners_are_found_behind_the_occluder(example_room, tmp_path):
    position, data = fit_position(example_room / "bundle", tmp_path / "store")
    truth = np.array(json.loads((example_room / "truth.json").read_text())["light_position"])
    error = np.linalg.norm(position - truth)
    print(f"example-room light position error {error * 100:.1f} cm (fit+photometric)")
    assert not data["fit"]["outliers"]["lines"] and not data["fit"]["outliers"]["planes"]
    std = np.array(data["refinement"]["std_m"])
    # 5 mm floor: this scene's camera is off by 0.38 px (truth.json camera_check_px)
    assert np.all(np.abs(position - truth) < 4 * std + 0.005), (position, truth, std)
    # the visible shadow fixes two directions; the third is flagged, not silently guessed
    assert data["refinement"]["determined_directions"] >= 2
    if data["refinement"]["determined_directions"] < 3:
        assert data["refinement"]["warnings"]
    # the annotations' image fit (the refinement's prior) matches its 0.5 px noise
    assert data["image_fit"]["converged"] and data["image_fit"]["rms_px"] < 1.0
    assert np.allclose(data["std_m"], std)
    prior = np.array(data["image_fit"]["position"])
    print(f"  annotation fit (image) {np.linalg.norm(prior - truth) * 100:.1f} cm")


def test_too_few_constraints_is_a_clear_stage_failure(tmp_path):
    bundle = tmp_path / "bundle"
    import shutil

    shutil.copytree(DEMO / "bundle", bundle)
    manifest = json.loads((bundle / "scene.json").read_text())
    lines = manifest["light"]["shadow_lines"]
    if len(lines) < 2:
        pytest.skip("demo bundle has fewer than two shadow lines")
    # two shadow lines through the same vertex: the light is undetermined along that line
    manifest["light"]["shadow_lines"] = [lines[0], dict(lines[0])]
    manifest["light"]["shadow_planes"] = []
    (bundle / "scene.json").write_text(json.dumps(manifest))
    store = ArtifactStore(tmp_path / "store")
    with open_bundle(bundle) as opened:
        prepared = prepare(store, opened)
    specs = {k: v for k, v in plugin_stages().items() if k in ("geometry", "light_position")}
    runner = DagRunner(store, specs, {k: prepared.runner.params[k] for k in specs})
    result = runner.run(prepared.sources, prepared.facts, InlineExecutor())
    outcome = result.outcome("light_position")
    assert outcome.status == "failed"
    assert outcome.error.startswith("light: ")
    assert "direction" in outcome.error or "condition" in outcome.error
    assert not list((store.root / "runs").glob("*.json")) or all(
        json.loads(p.read_text())["stage"] != "light_position"
        for p in (store.root / "runs").glob("*.json")
    )
