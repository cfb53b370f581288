"""The issue's end-to-end test with the real DAG: start the real server, upload the example
room over HTTP, poll until done, download ``light.ies`` and the composite, post two
re-renders with different placements, and check each comes back without re-running any
upstream stage (only ``insert_objects`` runs). Skipped, naming them, while stages of the
real DAG still raise NotImplementedError."""

from __future__ import annotations

import copy
import hashlib
import inspect
import json

import pytest

from relight.pipeline.executor import plugin_stages
from tests.test_service_harness import Server, statuses, wait_job, wait_render, zip_dir

pytestmark = pytest.mark.timeout(1800)
RENDER_STAGE = "insert_objects"


def unimplemented_stages() -> list[str]:
    """Stages of the real DAG whose body still raises NotImplementedError."""
    return sorted(
        name
        for name, spec in plugin_stages(("relight.dag",)).items()
        if "raise NotImplementedError" in inspect.getsource(spec.body)
    )


def test_real_bundle_upload_poll_download_and_two_rerenders(example_room, tmp_path):
    missing = unimplemented_stages()
    if missing:
        pytest.skip(f"stages not implemented yet: {', '.join(missing)}")
    bundle_dir = example_room / "bundle"
    manifest = json.loads((bundle_dir / "scene.json").read_text())
    server = Server(tmp_path / "data", env={"RELIGHT_PLUGINS": "relight.dag"}).start()
    try:
        client = server.client(timeout=120)
        response = client.post(
            "/v1/jobs", files={"bundle": ("room.zip", zip_dir(bundle_dir), "application/zip")}
        )
        assert response.status_code == 202, response.text
        job = wait_job(client, response.json()["id"], timeout=1500)
        failed = [s for s in job["stages"] if s["status"] == "failed"]
        if failed and all((s["error"] or "").startswith("not implemented") for s in failed):
            pytest.skip(f"stages not implemented yet: {', '.join(s['name'] for s in failed)}")
        assert job["state"] == "succeeded", job["error"]
        listing = client.get(f"/v1/jobs/{job['id']}/artifacts").json()["data"]
        artifacts = {a["name"]: a for a in listing}
        for name, magic in (("light.ies", b"IES"), ("render_0.exr", b"\x76\x2f\x31\x01")):
            got = client.get(f"/v1/jobs/{job['id']}/artifacts/{name}")
            assert got.status_code == 200, name
            assert magic in got.content[:64], name
            assert hashlib.sha256(got.content).hexdigest() == artifacts[name]["sha256"]
        for dx in (0.3, -0.4):
            placement = copy.deepcopy(manifest["render"])
            placement["objects"][0]["transform"][0][3] += dx
            created = client.post(f"/v1/jobs/{job['id']}/renders", json=placement)
            assert created.status_code == 202, created.text
            render = wait_render(client, job["id"], created.json()["id"], timeout=600)
            assert render["state"] == "succeeded", render["error"]
            ran = {k for k, v in statuses(render).items() if v == "ran"}
            assert ran == {RENDER_STAGE}, statuses(render)
            assert set(statuses(render).values()) <= {"ran", "cached", "skipped"}
            png = client.get(f"/v1/jobs/{job['id']}/renders/{render['id']}/image?format=png")
            assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
            assert "pixels_recomputed" in render["figures"]
    finally:
        server.stop()
