"""``relight run`` on a bundle that fails (issue 17, item 5), through the real command line:
the last lines name each failed stage with its own message and the stages it blocked, and a
Python warning in a stage worker is one log line without a library path."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from tests.test_engine import write_toy_bundle

REPO = Path(__file__).resolve().parents[1]
FAST = [
    "--set",
    "patches.target_size_m=1.5",
    "--set",
    "form_factors.samples_near=4",
    "--set",
    "form_factors.hemisphere_strata=4",
]


def _relight(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "relight.service.cli", *args],
        cwd=REPO,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _one_exposure_bundle(shared_data: Path, dest: Path) -> Path:
    """The example room with one bracket per view and no HDR: hdr_merge must fail."""
    shutil.copytree(shared_data / "scenes" / "example-room" / "bundle", dest)
    manifest = json.loads((dest / "scene.json").read_text())
    for view in manifest["views"]:
        view.pop("hdr", None)
        view["exposures"] = view["exposures"][2:3]
    (dest / "scene.json").write_text(json.dumps(manifest))
    (dest / "photos" / "view0.exr").unlink()
    return dest


def test_failed_run_ends_with_the_stage_message_and_what_it_blocked(
    shared_data: Path, tmp_path: Path
) -> None:
    bundle = _one_exposure_bundle(shared_data, tmp_path / "bundle")
    out = tmp_path / "out"
    done = _relight("run", str(bundle), "--out", str(out), "--cache", str(tmp_path / "c"), *FAST)
    assert done.returncode == 1, done.stderr
    last = done.stderr.strip().splitlines()[-3:]
    assert last[0] == "run failed: 1 stage(s)"
    assert last[1] == (
        "  hdr_merge failed: 1 exposure(s): an HDR merge needs at least two brackets"
    )
    blocked = last[2].removeprefix("    blocked: ").split(", ")
    assert {"light_position", "patch_radiosity", "inverse_radiosity", "insert_objects"} <= set(
        blocked
    )
    assert "geometry" not in blocked and "form_factors" not in blocked
    line = next(s for s in done.stderr.splitlines() if s.startswith("hdr_merge ") and "failed" in s)
    assert "no cached result" not in line and "two brackets" in line
    report = json.loads((out / "report.json").read_text())
    assert report["ok"] is False


def test_worker_warnings_are_log_lines_without_paths(tmp_path: Path) -> None:
    bundle = write_toy_bundle(tmp_path / "toy")
    done = _relight(
        "run",
        str(bundle),
        "--out",
        str(tmp_path / "out"),
        "--cache",
        str(tmp_path / "c"),
        "--set",
        "toy_crash.warn=true",
        env={"RELIGHT_PLUGINS": "tests.toy_stages,tests.test_service_plugin"},
    )
    assert done.returncode == 0, done.stderr
    assert "WARNING py.warnings: RuntimeWarning: overflow encountered" in done.stderr
    assert "WARNING tests.test_service_plugin: toy_crash was asked to warn" in done.stderr
    assert "site-packages" not in done.stderr and ".py:" not in done.stderr
    assert "run failed" not in done.stderr
