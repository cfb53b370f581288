"""Schemathesis against the live server's OpenAPI schema (issue 7): every operation with
generated valid and invalid requests (coverage, fuzzing and stateful phases, every check:
no 5xx, status codes, content types and bodies conforming to the schema, auth honoured,
Allow headers), at least 1,000 cases. Read-only operations get the ids of a real finished
job and render, so their full responses are validated too.

``positive_data_acceptance`` also accepts 410/413/415/422: a schema-valid request can still
be refused for what its content means (a random "zip" is not a zip; a declared size above
the server's limit), and those answers are documented."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_service_harness import KEYS, Server, submit, toy_zip, wait_job, wait_render

pytestmark = pytest.mark.timeout(400)
MAX_EXAMPLES = 40
SEED = 1907
MIN_CASES = 1000
READ_ONLY = {
    "jobs-get_job": ("job_id",),
    "jobs-job_events": ("job_id",),
    "artifacts-list_artifacts": ("job_id",),
    "artifacts-download_artifact": ("job_id", "name"),
    "renders-list_renders": ("job_id",),
    "renders-get_render": ("job_id", "render_id"),
}


def config(ids: dict[str, str]) -> str:
    lines = [
        "[checks.positive_data_acceptance]",
        'expected-statuses = ["2XX", "3XX", 401, 404, 409, 410, 413, 415, 422]',
    ]
    for operation, names in READ_ONLY.items():
        values = ", ".join(f'{name} = "{ids[name]}"' for name in names)
        lines += ["", "[[operations]]", f'include-operation-id = "{operation}"']
        lines.append(f"parameters = {{ {values} }}")
    return "\n".join(lines) + "\n"


def test_schemathesis_finds_no_server_error_and_no_schema_violation(tmp_path):
    server = Server(tmp_path / "data").start()
    try:
        client = server.client()
        job = wait_job(client, submit(client, toy_zip()).json()["id"])
        assert job["state"] == "succeeded"
        placement = {
            "view": "view0",
            "objects": [{"name": "cube", "mesh": "objects/cube.obj", "albedo": [0.3, 0.3, 0.3]}],
        }
        render = client.post(f"/v1/jobs/{job['id']}/renders", json=placement).json()
        wait_render(client, job["id"], render["id"])
        ids = {"job_id": job["id"], "render_id": render["id"], "name": "report.json"}
        (tmp_path / "schemathesis.toml").write_text(config(ids))
        command = [
            str(Path(sys.executable).parent / "schemathesis"),
            "--config-file",
            str(tmp_path / "schemathesis.toml"),
            "run",
            f"{server.url}/openapi.json",
            "--header",
            f"X-API-Key: {KEYS['alice']}",
            "--checks",
            "all",
            "--max-examples",
            str(MAX_EXAMPLES),
            "--seed",
            str(SEED),
            "--workers",
            "1",
            "--request-timeout",
            "30",
        ]
        run = subprocess.run(
            command, cwd=tmp_path, capture_output=True, text=True, timeout=360, check=False
        )
        output = run.stdout + run.stderr
        assert run.returncode == 0, output[-8000:]
        generated = re.search(r"(\d+) generated, (\d+) passed", output)
        assert generated, output[-3000:]
        assert int(generated.group(1)) >= MIN_CASES, generated.group(0)
        assert generated.group(1) == generated.group(2), generated.group(0)
        print(f"schemathesis: {generated.group(0)}")
        assert "Traceback" not in server.log_text(), server.log_text()
        assert client.get("/healthz").status_code == 200
    finally:
        server.stop()
