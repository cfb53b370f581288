"""Service flows that need their own server: the resumable upload, webhooks (signed,
retried with back-off, delivered after a server crash), retention, and API keys created
with ``relight serve --create-key`` (issue 7)."""

from __future__ import annotations

import hashlib
import http.server
import json
import sqlite3
import threading
import time
from argparse import Namespace

import httpx
import pytest

from relight.service.server import create_key_for
from relight.service.settings import settings_from
from relight.service.webhooks import SIGNATURE_HEADER, verify_signature
from tests import test_service_harness as harness
from tests.test_service_harness import Server, free_port, submit, toy_zip, wait_job

pytestmark = pytest.mark.timeout(300)
server = harness.server
SECRET = "webhook-secret-0123456789"


def _put(client, upload_id, data, offset):
    return client.put(
        f"/v1/uploads/{upload_id}/parts",
        params={"offset": offset},
        content=data,
        headers={
            "X-Part-SHA256": hashlib.sha256(data).hexdigest(),
            "Content-Type": "application/octet-stream",
        },
    )


def test_chunked_upload_resumes_after_an_interruption_and_commits_once(server):
    data = toy_zip(views=7)
    body = {"filename": "scene.zip", "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    with server.client() as client:
        created = client.post("/v1/uploads", json=body, headers={"Idempotency-Key": "up-1"})
        assert created.status_code == 201, created.text
        upload_id = created.json()["id"]
        again = client.post("/v1/uploads", json=body, headers={"Idempotency-Key": "up-1"})
        assert again.status_code == 201 and again.json()["id"] == upload_id
        third = len(data) // 3
        assert _put(client, upload_id, data[:third], 0).json()["received"] == third
    # "the connection dropped": a new client asks where to continue
    with server.client() as client:
        status = client.get(f"/v1/uploads/{upload_id}").json()
        assert status["received"] == third and status["state"] == "open"
        # a part sent twice (its answer was lost) is harmless
        assert _put(client, upload_id, data[:third], 0).json()["received"] == third
        offset = third
        while offset < len(data):
            part = data[offset : offset + 200]
            response = _put(client, upload_id, part, offset)
            assert response.status_code == 200, response.text
            offset += len(part)
        assert client.get(f"/v1/uploads/{upload_id}").json()["received"] == len(data)
        commit = client.post(f"/v1/uploads/{upload_id}/commit", json={"name": "chunked"})
        assert commit.status_code == 202, commit.text
        job_id = commit.json()["id"]
        retry = client.post(f"/v1/uploads/{upload_id}/commit", json={"name": "chunked"})
        assert retry.status_code == 202 and retry.json()["id"] == job_id
        other = client.post(f"/v1/uploads/{upload_id}/commit", json={"name": "other"})
        assert other.status_code == 409
        job = wait_job(client, job_id)
        assert job["state"] == "succeeded" and job["name"] == "chunked"
        assert job["bundle"]["views"] == [f"view{i}" for i in range(7)]
        assert client.get(f"/v1/uploads/{upload_id}").json()["job_id"] == job_id


def test_created_keys_work_are_stored_hashed_and_isolate_tenants(server):
    args = Namespace(data=server.data, database=None, executor="local")
    key = create_key_for(settings_from(args, env={}), "carol")
    assert key.startswith("rlk_")
    with httpx.Client(base_url=server.url, headers={"X-API-Key": key}) as carol:
        assert carol.get("/v1/jobs").json() == {"data": [], "count": 0}
    raw = b"".join(p.read_bytes() for p in server.data.glob("relight.db*"))
    assert key.encode() not in raw and key.split("_")[2].encode() not in raw
    with sqlite3.connect(server.data / "relight.db") as db:
        rows = db.execute("SELECT tenant_id, salt, digest FROM api_keys").fetchall()
    assert {r[0] for r in rows} == {"alice", "bob", "carol"}
    assert all(len(r[1]) == 32 and len(r[2]) == 64 for r in rows)
    assert len({r[1] for r in rows}) == len(rows)  # a salt per key


class Receiver(http.server.ThreadingHTTPServer):
    """A webhook endpoint that answers 500 to the first ``fail`` requests."""

    def __init__(self, port: int, fail: int) -> None:
        self.fail = fail
        self.requests: list[tuple[float, dict, bytes]] = []
        receiver = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.requests.append((time.monotonic(), dict(self.headers), body))
                status = 500 if len(receiver.requests) <= receiver.fail else 200
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args) -> None:
                pass

        super().__init__(("127.0.0.1", port), Handler)
        threading.Thread(target=self.serve_forever, daemon=True).start()


def _wait(predicate, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while not (result := predicate()):
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)
    return result


def _delivery(client: httpx.Client, job_id: str) -> dict:
    deliveries = client.get(f"/v1/jobs/{job_id}").json()["webhook"]["deliveries"]
    return deliveries[0] if deliveries else {"attempts": 0, "state": "none"}


def _delivered(client: httpx.Client, job_id: str) -> dict | None:
    delivery = _delivery(client, job_id)
    return delivery if delivery["state"] == "delivered" else None


def test_webhook_is_signed_and_retried_with_backoff(server):
    receiver = Receiver(free_port(), fail=2)
    url = f"http://127.0.0.1:{receiver.server_address[1]}/hook"
    try:
        with server.client() as client:
            response = submit(client, toy_zip(views=8), webhook_url=url, webhook_secret=SECRET)
            job = wait_job(client, response.json()["id"])
            _wait(lambda: len(receiver.requests) >= 3)
            delivery = _wait(lambda: _delivered(client, job["id"]))
    finally:
        receiver.shutdown()
    times = [t for t, _, _ in receiver.requests]
    assert times[2] - times[1] > times[1] - times[0] > 0.2  # exponential back-off
    for _, headers, body in receiver.requests:
        assert verify_signature(SECRET, headers[SIGNATURE_HEADER], body)
        assert not verify_signature("another-secret-12345", headers[SIGNATURE_HEADER], body)
    payload = json.loads(receiver.requests[-1][2])
    assert payload["event"] == "job.succeeded" and payload["data"]["job_id"] == job["id"]
    assert len({h["X-Relight-Delivery"] for _, h, _ in receiver.requests}) == 1
    assert delivery["attempts"] == 3 and delivery["last_error"] is None


def test_a_webhook_pending_when_the_server_is_killed_is_delivered_after_restart(tmp_path):
    port = free_port()  # nothing listens yet: deliveries fail
    url = f"http://127.0.0.1:{port}/hook"
    srv = Server(tmp_path / "data").start()
    receiver = None
    try:
        with srv.client() as client:
            response = submit(client, toy_zip(), webhook_url=url, webhook_secret=SECRET)
            job_id = response.json()["id"]
            wait_job(client, job_id)
            _wait(lambda: _delivery(client, job_id)["attempts"] >= 1)
        srv.kill()
        receiver = Receiver(port, fail=0)
        srv.start()
        _wait(lambda: receiver.requests)
        _, headers, body = receiver.requests[0]
        assert verify_signature(SECRET, headers[SIGNATURE_HEADER], body)
        assert json.loads(body)["data"]["job_id"] == job_id
        with srv.client() as client:
            _wait(lambda: _delivered(client, job_id))
    finally:
        srv.stop()
        if receiver is not None:
            receiver.shutdown()


def test_retention_deletes_a_finished_jobs_files_and_the_status_says_so(tmp_path):
    env = {"RELIGHT_RETENTION_DAYS": str(2 / 86400), "RELIGHT_JANITOR_SECONDS": "0.5"}
    srv = Server(tmp_path / "data", env=env).start()
    try:
        with srv.client() as client:
            job = wait_job(client, submit(client, toy_zip()).json()["id"])
            assert job["retention"]["files_deleted"] is False
            assert client.get(f"/v1/jobs/{job['id']}/artifacts").status_code == 200
            _wait(lambda: client.get(f"/v1/jobs/{job['id']}").json()["retention"]["files_deleted"])
            gone = client.get(f"/v1/jobs/{job['id']}/artifacts")
            assert gone.status_code == 410 and "deleted" in gone.json()["detail"]
            assert not (srv.data / "jobs" / job["id"]).exists()
            assert client.get(f"/v1/jobs/{job['id']}").json()["state"] == "succeeded"
    finally:
        srv.stop()
