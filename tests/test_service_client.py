"""A Python client generated from the checked-in OpenAPI schema (issue 17): the generator
(``openapi-python-client``, in the tools venv of ``make tools``) builds it from
``docs/openapi.json`` with no warning, and the client runs the happy path against a live
server with the real DAG on the demo room: upload, poll, download ``light.ies`` (bytes, the
SHA-256 the listing gives), post a render, poll it, fetch its image (a PNG) and HEAD it."""

from __future__ import annotations

import copy
import hashlib
import importlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_service_harness import KEYS, Server, zip_dir

pytestmark = pytest.mark.timeout(900)
REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "examples" / "demo-room" / "bundle"
TOOLS_BIN = Path(os.environ.get("RELIGHT_TOOLS_VENV", REPO / ".venv-tools")) / "bin"
GENERATOR = TOOLS_BIN / "openapi-python-client"
PACKAGE = "relight_api_client"


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> tuple[object, str]:
    """The generated package (imported) and the generator's output."""
    if not GENERATOR.is_file():
        pytest.skip(f"openapi-python-client not installed at {GENERATOR}: run `make tools`")
    out = tmp_path_factory.mktemp("client")
    run = subprocess.run(
        [
            str(GENERATOR),
            "generate",
            "--path",
            str(REPO / "docs" / "openapi.json"),
            "--config",
            str(REPO / "docs" / "openapi-python-client.yaml"),
            "--meta",
            "none",
            "--output-path",
            str(out / PACKAGE),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PATH": f"{TOOLS_BIN}{os.pathsep}{os.environ.get('PATH', '')}"},
        check=False,
    )
    output = run.stdout + run.stderr
    assert run.returncode == 0, output
    sys.path.insert(0, str(out))
    try:
        yield importlib.import_module(PACKAGE), output
    finally:
        sys.path.remove(str(out))


def test_the_client_is_generated_without_a_warning(generated):
    package, output = generated
    assert "warning" not in output.lower() and "error" not in output.lower(), output
    assert "Unsupported content_type" not in output
    api = Path(package.__file__).parent / "api"
    for module in ("artifacts/artifacts_download_artifact.py", "renders/renders_render_image.py"):
        source = (api / module).read_text()
        assert "File(payload=BytesIO(response.content))" in source, module


def _poll(fetch, done, timeout: float):
    deadline = time.monotonic() + timeout
    while True:
        value = fetch()
        if done(value):
            return value
        assert time.monotonic() < deadline, f"still {value.state} after {timeout} s"
        time.sleep(0.5)


def test_the_generated_client_runs_the_happy_path(generated, tmp_path):
    package, _ = generated
    jobs = importlib.import_module(f"{PACKAGE}.api.jobs.jobs_create_job")
    get_job = importlib.import_module(f"{PACKAGE}.api.jobs.jobs_get_job")
    listing = importlib.import_module(f"{PACKAGE}.api.artifacts.artifacts_list_artifacts")
    download = importlib.import_module(f"{PACKAGE}.api.artifacts.artifacts_download_artifact")
    create_render = importlib.import_module(f"{PACKAGE}.api.renders.renders_create_render")
    get_render = importlib.import_module(f"{PACKAGE}.api.renders.renders_get_render")
    image = importlib.import_module(f"{PACKAGE}.api.renders.renders_render_image")
    models = importlib.import_module(f"{PACKAGE}.models")
    types = importlib.import_module(f"{PACKAGE}.types")
    server = Server(tmp_path / "data", env={"RELIGHT_PLUGINS": "relight.dag"}).start()
    try:
        client = package.AuthenticatedClient(
            base_url=server.url,
            token=KEYS["alice"],
            prefix="",
            auth_header_name="X-API-Key",
            timeout=None,
        )
        bundle = types.File(
            payload=io.BytesIO(zip_dir(DEMO)), file_name="room.zip", mime_type="application/zip"
        )
        created = jobs.sync(client=client, body=models.BodyJobsCreateJob(bundle=bundle))
        assert isinstance(created, models.JobPublic), created
        job = _poll(
            lambda: get_job.sync(created.id, client=client),
            lambda j: j.state.value in ("succeeded", "failed", "cancelled"),
            timeout=600,
        )
        assert job.state.value == "succeeded", job.error

        files = {a.name: a for a in listing.sync(job.id, client=client).data}
        ies = download.sync(job.id, "light.ies", client=client)
        assert isinstance(ies, types.File), ies
        data = ies.payload.read()
        assert (
            data.startswith(b"IES")
            and hashlib.sha256(data).hexdigest() == files["light.ies"].sha256
        )

        manifest = json.loads((DEMO / "scene.json").read_text())
        placement = copy.deepcopy(manifest["render"])
        placement["objects"][0]["transform"][0][3] += 0.3
        render = create_render.sync(job.id, client=client, body=models.Render.from_dict(placement))
        assert isinstance(render, models.RenderPublic), render
        render = _poll(
            lambda: get_render.sync(job.id, render.id, client=client),
            lambda r: r.state.value in ("succeeded", "failed"),
            timeout=600,
        )
        assert render.state.value == "succeeded", render.error
        png = image.sync(job.id, render.id, client=client)
        assert isinstance(png, types.File), png
        assert png.payload.read()[:8] == b"\x89PNG\r\n\x1a\n"

        head = client.get_httpx_client().head(f"/v1/jobs/{job.id}/renders/{render.id}/image")
        assert head.status_code == 200 and head.content == b""
        assert int(head.headers["content-length"]) > 0
    finally:
        server.stop()
