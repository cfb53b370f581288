"""Intake with the real DAG's file checks against a live server (issue 17): every photograph
is decoded in full before a job exists, so a damaged EXR (a valid header, truncated or
corrupted pixel data) is a 422 naming ``photos/view0.exr``, never a 202 and a failed job
later; and no message a client sees holds a server path."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from relight.service.errors import public_error, relative_paths
from tests.test_service_harness import Server, zip_dir

pytestmark = pytest.mark.timeout(300)
DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo-room" / "bundle"


def _damaged(tmp: Path, damage) -> bytes:
    root = tmp / "bundle"
    shutil.copytree(DEMO, root)
    exr = root / "photos" / "view0.exr"
    exr.write_bytes(damage(exr.read_bytes()))
    return zip_dir(root)


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _flipped(data: bytes) -> bytes:
    middle = len(data) // 2
    flipped = bytes(b ^ 0xFF for b in data[middle : middle + 4000])
    return data[:middle] + flipped + data[middle + 4000 :]


@pytest.fixture(scope="module")
def real_server(tmp_path_factory):
    server = Server(
        tmp_path_factory.mktemp("intake") / "data", env={"RELIGHT_PLUGINS": "relight.dag"}
    ).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.mark.parametrize("damage", [_truncated, _flipped], ids=["truncated", "corrupted"])
def test_a_damaged_exr_is_refused_at_intake_naming_its_bundle_path(real_server, tmp_path, damage):
    client = real_server.client()
    before = client.get("/v1/jobs").json()["count"]
    response = client.post(
        "/v1/jobs", files={"bundle": ("room.zip", _damaged(tmp_path, damage), "application/zip")}
    )
    assert response.status_code == 422, response.text
    text = response.text
    assert "photos/view0.exr" in text and "decoding failed" in text, text
    assert str(real_server.data) not in text and str(real_server.data.resolve()) not in text
    assert "/incoming/" not in text and "/tmp" not in text, text
    assert client.get("/v1/jobs").json()["count"] == before


def test_the_demo_bundle_itself_passes_intake(real_server):
    """The full decode refuses damaged photographs, not good ones (the job is deleted again)."""
    client = real_server.client()
    response = client.post(
        "/v1/jobs", files={"bundle": ("room.zip", zip_dir(DEMO), "application/zip")}
    )
    assert response.status_code == 202, response.text
    assert client.delete(f"/v1/jobs/{response.json()['id']}").status_code == 204


def test_server_paths_in_stage_errors_become_bundle_paths():
    """What a failed job's stage errors quote (an ImageReadError, a store file) reaches the
    client with the server's folders cut off."""
    job = "/srv/relight-data/jobs/0b7e4a1c-1111-2222-3333-444455556666"
    stored = {
        "detail": f"stage hdr_merge failed: {job}/bundle/photos/view0.exr: decoding failed",
        "problems": [
            {"where": "stage hdr_merge", "message": f"{job}/bundle/photos/view0.exr: truncated"},
            {"where": "stage light_fit", "message": "cannot read '/srv/data/store/ab/cd.npy'"},
        ],
    }
    public = public_error(stored)
    assert public is not None
    text = json.dumps(public)
    assert "/srv" not in text, text
    assert public["detail"] == "stage hdr_merge failed: photos/view0.exr: decoding failed"
    assert public["problems"][0]["message"] == "photos/view0.exr: truncated"
    assert public["problems"][1]["message"] == "cannot read 'cd.npy'"
    render_dir = f"{job}/renders/0b7e4a1c-1111-2222-3333-444455556667"
    assert relative_paths(f"{render_dir}/objects/cube.obj: bad") == "objects/cube.obj: bad"
    # what is not an absolute path stays as it was
    for text in ("ratio 3/4", "see http://example.com/a/b", "photos/view0.exr", "/x alone"):
        assert relative_paths(text) == text
