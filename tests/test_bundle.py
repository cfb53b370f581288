"""Scene bundles: the manifest contract, malformed bundles (one clear error each, through the
CLI, never a traceback), archives, the checked-in JSON Schema, and the planner's skips on
the real DAG (issue 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from relight.pipeline.bundle import BundleError, open_bundle
from relight.pipeline.manifest import Manifest
from relight.pipeline.workflow import plan_bundle

REPO = Path(__file__).resolve().parents[1]
DEMO_BUNDLE = REPO / "examples" / "demo-room" / "bundle"


@pytest.fixture()
def bundle_copy(tmp_path, request) -> Path:
    """A writable copy of a real bundle (the shipped demo room, else the shared example)."""
    source = DEMO_BUNDLE
    if not (source / "scene.json").is_file():
        shared = REPO.parent / "shared" / "data" / "scenes" / "example-room" / "bundle"
        if not shared.is_dir():
            pytest.skip("no bundle to copy: examples/demo-room and ../shared are both absent")
        source = shared
    dest = tmp_path / "bundle"
    shutil.copytree(source, dest)
    return dest


def edit_manifest(bundle: Path, edit) -> None:
    path = bundle / "scene.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=1))


def validate_cli(bundle: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "relight.service.cli", "validate", str(bundle)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_valid_bundle_passes(bundle_copy):
    result = validate_cli(bundle_copy)
    assert result.returncode == 0, result.stderr
    assert "valid relight-bundle/1" in result.stdout


def _drop_hdr_file(b: Path) -> None:
    data = json.loads((b / "scene.json").read_text())
    (b / data["views"][0]["hdr"]).unlink()


MALFORMED = {
    "missing file": (_drop_hdr_file, "views[0].hdr", "not found"),
    "bad json": (
        lambda b: (b / "scene.json").write_text('{"format": "relight-bundle/1",,}'),
        "scene.json",
        "invalid JSON at line 1",
    ),
    "wrong type": (
        lambda b: edit_manifest(b, lambda d: d["views"][0].update(name=5)),
        "views[0].name",
        "string",
    ),
    "unknown key": (
        lambda b: edit_manifest(b, lambda d: d.update(colour="red")),
        "colour",
        "unknown key",
    ),
    "escaping path": (
        lambda b: edit_manifest(b, lambda d: d.update(geometry="../x.obj")),
        "geometry",
        "escapes the bundle",
    ),
    "absolute path": (
        lambda b: edit_manifest(b, lambda d: d.update(geometry="/etc/passwd")),
        "geometry",
        "absolute",
    ),
    "unknown polygon": (
        lambda b: edit_manifest(b, lambda d: d["known_reflectance"].update(polygon="nope")),
        "known_reflectance.polygon",
        "no polygon 'nope'",
    ),
    "unknown view": (
        lambda b: edit_manifest(b, lambda d: d["render"].update(view="view9")),
        "render.view",
        "unknown view",
    ),
    "reflectance out of range": (
        lambda b: edit_manifest(b, lambda d: d["known_reflectance"].update(rgb=[0.5, 1.5, 0.5])),
        "known_reflectance.rgb",
        "less than or equal to 1",
    ),
    "too few shadow constraints": (
        lambda b: edit_manifest(
            b,
            lambda d: d["light"].update(
                shadow_lines=d["light"]["shadow_lines"][:1], shadow_planes=[]
            ),
        ),
        "light",
        "too few shadow constraints",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_bundle_gives_one_clear_error(bundle_copy, case):
    edit, where, message = MALFORMED[case]
    if case == "too few shadow constraints" or case == "unknown view":
        data = json.loads((bundle_copy / "scene.json").read_text())
        if case == "unknown view" and "render" not in data:
            pytest.skip("bundle has no render section")
        data["light"].pop("position", None)
        (bundle_copy / "scene.json").write_text(json.dumps(data))
    edit(bundle_copy)
    result = validate_cli(bundle_copy)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    problems = [line.strip() for line in result.stderr.splitlines()[1:]]
    assert len(problems) == 1, result.stderr
    assert problems[0].startswith(where), problems[0]
    assert message in problems[0], problems[0]


def test_every_problem_is_reported_at_once(bundle_copy):
    edit_manifest(bundle_copy, lambda d: d.update(colour="red", geometry="../x.obj", units="feet"))
    with pytest.raises(BundleError) as info:
        open_bundle(bundle_copy)
    wheres = sorted(p.where for p in info.value.problems)
    assert wheres == ["colour", "geometry", "units"]


def _zip(bundle: Path, dest: Path, extra: dict[str, bytes] | None = None, prefix="") -> Path:
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(bundle.rglob("*")):
            if path.is_file():
                zf.write(path, prefix + path.relative_to(bundle).as_posix())
        for name, data in (extra or {}).items():
            zf.writestr(name, data)
    return dest


def test_zip_bundle_opens_and_is_removed_after(bundle_copy, tmp_path):
    archive = _zip(bundle_copy, tmp_path / "b.zip", prefix="scene/")
    with open_bundle(archive) as bundle:
        root = bundle.root
        assert (root / "scene.json").is_file()
    assert not root.exists()


@pytest.mark.parametrize("name", ["../evil.txt", "/abs/evil.txt", "a/../../evil.txt"])
def test_zip_entry_escaping_the_bundle_is_rejected(bundle_copy, tmp_path, name):
    archive = _zip(bundle_copy, tmp_path / "b.zip", {name: b"x"})
    result = validate_cli(archive)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert name in result.stderr and ("escapes" in result.stderr or "absolute" in result.stderr)
    assert not (tmp_path / "evil.txt").exists()


def test_zip_bomb_is_rejected_before_extraction(bundle_copy, tmp_path):
    archive = _zip(bundle_copy, tmp_path / "b.zip", {"bomb.bin": b"\0" * (50 << 20)})
    with pytest.raises(BundleError, match="compression ratio"):
        open_bundle(archive)


def test_checked_in_schema_matches_the_models():
    schema_path = REPO / "docs" / "scene-bundle.schema.json"
    assert json.loads(schema_path.read_text()) == Manifest.model_json_schema(), (
        "regenerate with: relight schema > docs/scene-bundle.schema.json"
    )


def _plan(bundle: Path, store: Path) -> dict[str, tuple[str, str]]:
    result = plan_bundle(bundle, store)
    return {o.name: (o.status, o.reason) for o in result.outcomes}


def _skipped(plan: dict[str, tuple[str, str]]) -> set[str]:
    return {name for name, (status, _) in plan.items() if status == "skipped"}


def _bracket_only(data: dict) -> None:
    for view in data["views"]:
        view.pop("hdr")


def _needs_brackets(data: dict) -> None:
    if not all(v.get("exposures") for v in data["views"]):
        pytest.skip("bundle has no exposure brackets")


PLAN_CASES = {
    "as given": (lambda d: None, {"hdr_merge", "reconstruct_cameras", "reconstruct_geometry"}),
    "light position given": (
        lambda d: d["light"].update(position=[1.0, 2.0, 2.4]),
        {"hdr_merge", "reconstruct_cameras", "reconstruct_geometry", "light_position"},
    ),
    "no render": (
        lambda d: d.pop("render"),
        {
            "hdr_merge",
            "reconstruct_cameras",
            "reconstruct_geometry",
            "pixel_data",
            "insert_objects",
        },
    ),
    "no hdr": (_bracket_only, {"reconstruct_cameras", "reconstruct_geometry"}),
    "no geometry": (lambda d: d.pop("geometry"), {"hdr_merge", "reconstruct_cameras"}),
    "no cameras, no geometry": (
        lambda d: (
            d.pop("cameras"),
            d.pop("geometry"),
            d.update(scale={"distance_m": 1.0, "between": [[0, 0, 0], [1, 0, 0]]}),
        ),
        {"hdr_merge"},
    ),
}


@pytest.mark.parametrize("case", sorted(PLAN_CASES))
def test_plan_skips_exactly_what_the_bundle_makes_unnecessary(bundle_copy, tmp_path, case):
    edit, expected = PLAN_CASES[case]
    data = json.loads((bundle_copy / "scene.json").read_text())
    data["light"].pop("position", None)
    if "render" not in data:
        pytest.skip("bundle has no render section")
    if case == "no hdr":
        _needs_brackets(data)
    edit(data)
    (bundle_copy / "scene.json").write_text(json.dumps(data))
    plan = _plan(bundle_copy, tmp_path / "store")
    assert _skipped(plan) == expected, plan
    reasons = {name: reason for name, (status, reason) in plan.items() if status == "skipped"}
    if "hdr_merge" in expected:
        assert reasons["hdr_merge"] == "bundle gives hdr"
    if "light_position" in expected:
        assert reasons["light_position"] == "bundle gives light.position"
    if "insert_objects" in expected:
        assert reasons["insert_objects"] == "no render in the bundle"
    if "reconstruct_cameras" in expected:
        assert reasons["reconstruct_cameras"] == "bundle gives cameras"
