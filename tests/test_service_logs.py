"""Operating visibly (issue 17, item 4), against a live server: its stderr is JSON lines
(time, level, logger, message, and request_id / job_id / tenant where known); a request id
is taken from ``X-Request-ID`` when safe, else made, and returned on every response; one
access line per request without the query string; rejections logged with their reason;
a stage worker's log lines and Python warnings carry the job, with no library path."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

from tests.test_service_harness import Server, submit, toy_zip, wait_job

pytestmark = pytest.mark.timeout(180)

HEX32 = 32


def _lines(server: Server) -> list[dict[str, Any]]:
    """Every line of the server's output, each of which must be one JSON object."""
    out = []
    for line in server.log_path.read_text().splitlines():
        if line.strip():
            out.append(json.loads(line))  # a non-JSON line fails the test here
    return out


def _wait_for(server: Server, predicate: Any, timeout: float = 30) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        found = [r for r in _lines(server) if predicate(r)]
        if found:
            return found[0]
        if time.monotonic() > deadline:
            raise AssertionError("no such log line in:\n" + server.log_text())
        time.sleep(0.2)


def _access(server: Server, request_id: str) -> dict[str, Any]:
    return _wait_for(
        server, lambda r: r.get("logger") == "relight.access" and r["request_id"] == request_id
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    data = tmp_path_factory.mktemp("logs") / "data"
    live = Server(data, env={"RELIGHT_JANITOR_SECONDS": "1"}).start()  # collects each second
    yield live
    live.stop()


def test_request_id_is_honoured_made_and_logged(server: Server) -> None:
    with server.client() as client:
        ok = client.get("/healthz", headers={"X-Request-ID": "trace-0042.a:b_c"})
        made = client.get("/healthz")
        unsafe = client.get("/healthz", headers={"X-Request-ID": "x" * 200})
        spaced = client.get("/healthz", headers={"X-Request-ID": "two words"})
    assert ok.headers["X-Request-ID"] == "trace-0042.a:b_c"
    for response in (made, unsafe, spaced):
        rid = response.headers["X-Request-ID"]
        assert len(rid) == HEX32 and int(rid, 16) >= 0
    assert len({made.headers["X-Request-ID"], unsafe.headers["X-Request-ID"]}) == 2
    line = _access(server, "trace-0042.a:b_c")
    assert line["method"] == "GET" and line["path"] == "/healthz" and line["status"] == 200
    assert line["level"] == "INFO" and line["duration_ms"] >= 0
    assert {"time", "level", "logger", "message"} <= set(line)
    assert _access(server, unsafe.headers["X-Request-ID"])["request_id_replaced"] is True


def test_rejections_carry_id_reason_and_tenant_without_query(server: Server) -> None:
    with server.client(tenant="") as anonymous:
        unauthorised = anonymous.get("/v1/jobs", headers={"X-Request-ID": "rej-401"})
    with server.client() as client:
        missing = client.get(
            "/v1/jobs/00000000-0000-4000-8000-000000000000?token=SECRET-IN-QUERY",
            headers={"X-Request-ID": "rej-404"},
        )
        too_deep = client.post(
            "/v1/jobs/00000000-0000-4000-8000-000000000000/restart",
            content=b"[" * 100 + b"]" * 100,
            headers={"X-Request-ID": "rej-400", "Content-Type": "application/json"},
        )
    assert unauthorised.status_code == 401 and unauthorised.headers["X-Request-ID"] == "rej-401"
    assert missing.status_code == 404 and missing.headers["X-Request-ID"] == "rej-404"
    assert too_deep.status_code == 400 and too_deep.headers["X-Request-ID"] == "rej-400"
    line = _access(server, "rej-401")
    assert line["level"] == "WARNING" and line["status"] == 401
    assert line["reason"] == "missing X-API-Key header" and "tenant" not in line
    line = _access(server, "rej-404")
    assert line["tenant"] == "alice" and line["status"] == 404 and "not found" in line["reason"]
    assert line["path"] == "/v1/jobs/00000000-0000-4000-8000-000000000000"
    assert "SECRET-IN-QUERY" not in server.log_path.read_text()
    assert "deeper" in _access(server, "rej-400")["reason"]


def test_job_lines_and_worker_warnings_carry_the_job(server: Server) -> None:
    with server.client() as client:
        response = submit(client, toy_zip(views=3), {"toy_crash": {"warn": True}}, key="logs-job-1")
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        assert wait_job(client, job_id)["state"] == "succeeded"
        deleted = client.delete(f"/v1/jobs/{job_id}", headers={"X-Request-ID": "del-1"})
    assert deleted.status_code < 300, deleted.text
    started = _wait_for(server, lambda r: r["message"] == "job started" and r.get("job_id"))
    assert started["job_id"] == job_id and started["tenant"] == "alice"
    warned = _wait_for(server, lambda r: r["message"] == "toy_crash was asked to warn")
    assert warned["job_id"] == job_id and warned["tenant"] == "alice"
    assert warned["stage"] == "toy_crash" and warned["level"] == "WARNING"
    numpy = _wait_for(server, lambda r: r["logger"] == "py.warnings")
    assert numpy["message"].startswith("RuntimeWarning: overflow")
    assert numpy["job_id"] == job_id and "site-packages" not in numpy["message"]
    line = _access(server, "del-1")
    assert line["method"] == "DELETE" and line["tenant"] == "alice"
    assert line["path"] == f"/v1/jobs/{job_id}"
    assert line["job_id"] == job_id and line["status"] == 204  # the delete, logged


def test_every_output_line_is_json(server: Server) -> None:
    assert len(_lines(server)) > 5
    assert Path(server.log_path).read_text().count("Traceback") == 0


def test_an_unexpected_error_still_returns_and_logs_its_request_id(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The 500 comes from Starlette's outermost error middleware: the access layer wraps it."""
    from fastapi.testclient import TestClient

    from relight.service.app import create_app
    from relight.service.settings import Settings

    app = create_app(Settings(data=tmp_path / "data", plugins=("tests.toy_stages",)))

    def boom() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/boom", boom, tags=["test"])
    with caplog.at_level("INFO", logger="relight.access"):
        response = TestClient(app, raise_server_exceptions=False).get(
            "/boom", headers={"X-Request-ID": "five-hundred"}
        )
    assert response.status_code == 500
    assert response.headers["X-Request-ID"] == "five-hundred"
    line = next(r for r in caplog.records if r.name == "relight.access")
    assert line.levelname == "ERROR" and line.status == 500
    assert line.request_id == "five-hundred"
