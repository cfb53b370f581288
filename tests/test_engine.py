"""The DAG engine on a toy DAG: caching by content, re-running exactly what changed, and
crash safety under SIGKILL (issue 2)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from relight.pipeline.executor import InlineExecutor
from relight.pipeline.store import ArtifactStore
from relight.pipeline.worker_pool import WorkerPool
from relight.pipeline.workflow import render_run, run_bundle

PLUGINS = ("tests.toy_stages",)
REPO = Path(__file__).resolve().parents[1]


def write_toy_bundle(root: Path, *, render: bool = True) -> Path:
    """A minimal valid bundle (the toy stages read only the manifest)."""
    (root / "photos").mkdir(parents=True)
    (root / "photos" / "view0.exr").write_bytes(b"not read by toy stages")
    (root / "cameras").mkdir()
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        (root / "cameras" / name).write_text("# empty\n")
    (root / "geometry").mkdir()
    (root / "geometry" / "scene.obj").write_text("g floor\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (root / "objects").mkdir()
    (root / "objects" / "cube.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    manifest = {
        "format": "relight-bundle/1",
        "units": "meters",
        "views": [{"name": "view0", "hdr": "photos/view0.exr"}],
        "cameras": "cameras",
        "geometry": "geometry/scene.obj",
        "known_reflectance": {"polygon": "floor", "rgb": [0.5, 0.5, 0.5]},
        "light": {"position": [0.5, 0.5, 2.0]},
    }
    if render:
        manifest["render"] = {
            "view": "view0",
            "objects": [{"name": "cube", "mesh": "objects/cube.obj", "albedo": [0.5, 0.5, 0.5]}],
        }
    (root / "scene.json").write_text(json.dumps(manifest, indent=1))
    return root


def statuses(result) -> dict[str, str]:
    return {o.name: o.status for o in result.outcomes}


def run(bundle: Path, out: Path, store: Path, overrides=None, executor=None):
    executor = executor or InlineExecutor()
    return run_bundle(bundle, out, executor, store, overrides, plugins=PLUGINS)


def test_second_run_is_all_cached_and_recomputes_nothing(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle")
    first, report = run(bundle, tmp_path / "out", tmp_path / "store")
    assert statuses(first) == {"toy_a": "ran", "toy_b": "ran", "toy_c": "ran", "toy_render": "ran"}
    assert report["ok"] and (tmp_path / "out" / "report.json").is_file()
    runs_before = sorted((tmp_path / "store" / "runs").iterdir())
    second, _ = run(bundle, tmp_path / "out2", tmp_path / "store")
    assert set(statuses(second).values()) == {"cached"}
    assert sorted((tmp_path / "store" / "runs").iterdir()) == runs_before
    assert first.artifacts == second.artifacts


def test_param_change_reruns_that_stage_and_changed_downstream_only(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle")
    run(bundle, tmp_path / "out", tmp_path / "store")
    # factor 2: toy.a changes, toy.b is recomputed but byte-identical, so toy_c stays cached
    changed, _ = run(bundle, tmp_path / "out", tmp_path / "store", {"toy_a": {"factor": 2}})
    assert statuses(changed) == {
        "toy_a": "ran",
        "toy_b": "ran",
        "toy_c": "cached",
        "toy_render": "cached",
    }
    assert "parameters changed: factor" in changed.outcome("toy_a").reason
    assert "inputs changed: a" in changed.outcome("toy_b").reason
    # factor -1 flips toy.b, so toy_c re-runs; its bytes do not depend on b: toy_render cached
    flipped, _ = run(bundle, tmp_path / "out", tmp_path / "store", {"toy_a": {"factor": -1}})
    assert statuses(flipped) == {
        "toy_a": "ran",
        "toy_b": "ran",
        "toy_c": "ran",
        "toy_render": "cached",
    }


def test_a_param_change_of_the_last_stage_reruns_only_it(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle")
    run(bundle, tmp_path / "out", tmp_path / "store")
    result, _ = run(bundle, tmp_path / "out", tmp_path / "store", {"toy_c": {"megabytes": 2}})
    assert statuses(result) == {
        "toy_a": "cached",
        "toy_b": "cached",
        "toy_c": "ran",
        "toy_render": "ran",
    }


def test_no_render_skips_the_render_stage_with_its_reason(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle", render=False)
    result, report = run(bundle, tmp_path / "out", tmp_path / "store")
    assert result.outcome("toy_render").status == "skipped"
    assert result.outcome("toy_render").reason == "no render in the bundle"
    assert report["ok"]


def test_worker_pool_runs_the_same_dag(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle")
    seen = []
    executor = WorkerPool(workers=2, progress=lambda s, f, m: seen.append((s, f, m)))
    try:
        result, _ = run(bundle, tmp_path / "out", tmp_path / "store", executor=executor)
    finally:
        executor.shutdown()
    assert set(statuses(result).values()) == {"ran"}
    inline, _ = run(bundle, tmp_path / "out", tmp_path / "store")
    assert set(statuses(inline).values()) == {"cached"}
    assert ("toy_a", 1.0, "counted") in seen


def test_worker_pool_recovers_after_a_stage_kills_its_worker(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle")
    plugins = (*PLUGINS, "tests.test_service_plugin")
    executor = WorkerPool(workers=1)
    try:
        crashed, _ = run_bundle(
            bundle,
            tmp_path / "out",
            executor,
            tmp_path / "store",
            {"toy_crash": {"crash": True}},
            plugins=plugins,
        )
        # The same executor, its worker replaced after each SIGKILL, runs the next job
        again, _ = run_bundle(
            bundle, tmp_path / "out2", executor, tmp_path / "store", plugins=plugins
        )
    finally:
        executor.shutdown()
    assert statuses(crashed)["toy_crash"] == "failed"
    assert statuses(again)["toy_crash"] == "ran"
    assert {statuses(again)[s] for s in ("toy_a", "toy_b", "toy_c")} == {"cached"}


def test_render_from_a_finished_run_reuses_every_upstream_stage(tmp_path):
    bundle = write_toy_bundle(tmp_path / "bundle")
    run(bundle, tmp_path / "out", tmp_path / "store")
    placement = tmp_path / "placement.json"
    (tmp_path / "cube2.obj").write_text("v 0 0 0\nv 2 0 0\nv 0 2 0\nf 1 2 3\n")
    placement.write_text(
        json.dumps(
            {
                "view": "view0",
                "objects": [{"name": "cube", "mesh": "cube2.obj", "albedo": [0.1, 0.2, 0.3]}],
            }
        )
    )
    result, entry = render_run(tmp_path / "out", placement, InlineExecutor())
    assert statuses(result) == {
        "toy_a": "cached",
        "toy_b": "cached",
        "toy_c": "cached",
        "toy_render": "ran",
    }
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert len(report["renders"]) == 1 and report["renders"][0]["ok"]


def test_store_trees_are_content_addressed_and_verified(tmp_path):
    store = ArtifactStore(tmp_path / "store")
    a = store.put_files({"x.json": b"{}", "sub/y.bin": b"\x00\x01"})
    b = store.put_files({"sub/y.bin": b"\x00\x01", "x.json": b"{}"})
    c = store.put_files({"x.json": b"{ }", "sub/y.bin": b"\x00\x01"})
    assert a == b != c
    assert store.verify_tree(a)
    path = store.tree_path(a) / "x.json"
    path.chmod(0o644)
    path.write_bytes(b"tampered")
    assert not store.verify_tree(a)


def _cli_env(marker: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(RELIGHT_PLUGINS="tests.toy_stages", TOY_MARKER=str(marker))
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.parametrize("executor", ["inline", "local"])
def test_sigkill_while_writing_leaves_only_committed_stages_trusted(tmp_path, executor):
    bundle = write_toy_bundle(tmp_path / "bundle")
    marker = tmp_path / "marker"
    cmd = [
        sys.executable,
        "-m",
        "relight.service.cli",
        "run",
        str(bundle),
        "--out",
        str(tmp_path / "out"),
        "--cache",
        str(tmp_path / "store"),
        "--executor",
        executor,
        "--set",
        "toy_c.megabytes=40",
        "--set",
        "toy_c.seconds=20",
    ]
    proc = subprocess.Popen(
        cmd,
        env=_cli_env(marker),
        cwd=REPO,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 60
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "toy_c never started writing"
        time.sleep(0.05)
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    store = ArtifactStore(tmp_path / "store")
    records = [json.loads(p.read_text()) for p in (store.root / "runs").glob("*.json")]
    assert sorted(r["stage"] for r in records) == ["toy_a", "toy_b"]
    assert any((store.root / "tmp").iterdir()), "the killed stage left its staging files"
    marker.unlink()
    rerun = subprocess.run(
        cmd[:-4], env=_cli_env(marker), cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert rerun.returncode == 0, rerun.stderr
    lines = {
        line.split()[0]: line.split()[1]
        for line in rerun.stderr.splitlines()
        if line.startswith("toy_") and line.split()[1] in ("ran", "cached")
    }
    assert lines == {"toy_a": "cached", "toy_b": "cached", "toy_c": "ran", "toy_render": "ran"}
    assert not any((store.root / "tmp").iterdir())
    for tree_dir in (store.root / "trees").glob("*/*"):
        assert store.verify_tree(tree_dir.name), tree_dir
