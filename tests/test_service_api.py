"""The REST service end to end on the toy DAG, over real HTTP to a real server, with the
same test bodies on SQLite and PostgreSQL, and on the local and the Dask executors
(issue 7): upload, idempotency, status, SSE, artifacts (ETag, Range), renders reusing the
cache, restart with changed parameters, cancel, delete, tenant isolation."""

from __future__ import annotations

import hashlib
import json
import time
import uuid

import httpx
import pytest

from tests import test_service_harness as harness
from tests.test_service_harness import statuses, submit, toy_zip, wait_job, wait_render

backend_server = harness.backend_server
dask_cluster = harness.dask_cluster
postgres_admin = harness.postgres_admin

pytestmark = pytest.mark.timeout(300)


def unique(n: int, **toy_c) -> dict:
    """Parameters that make job ``n``'s toy_c output differ from every other job's (the
    toy DAG caches by content, and jobs of one server share the store)."""
    return {"toy_c": {"megabytes": n, **toy_c}}


ALL_RAN = {"toy_a": "ran", "toy_b": "ran", "toy_c": "ran", "toy_crash": "ran", "toy_render": "ran"}


@pytest.fixture(scope="module")
def finished(backend_server):
    """A succeeded job of this server: (client, job)."""
    client = backend_server.client()
    response = submit(client, toy_zip(views=2), unique(2), key=f"first-{uuid.uuid4().hex}")
    assert response.status_code == 202, response.text
    job = wait_job(client, response.json()["id"])
    assert job["state"] == "succeeded", job
    yield client, job
    client.close()


def test_create_is_idempotent_and_the_row_exists_before_202(backend_server):
    client = backend_server.client()
    bundle = toy_zip(views=3)
    key = f"idem-{uuid.uuid4().hex}"
    before = client.get("/v1/jobs").json()["count"]
    first = submit(client, bundle, unique(3), key=key)
    assert first.status_code == 202, first.text
    job_id = first.json()["id"]
    assert uuid.UUID(job_id).version == 4
    assert first.headers["location"] == f"/v1/jobs/{job_id}"
    # the row is committed: it is visible to an immediate status request
    assert client.get(f"/v1/jobs/{job_id}").status_code == 200
    retry = submit(client, bundle, unique(3), key=key)
    assert retry.status_code == 202 and retry.json()["id"] == job_id
    assert retry.headers.get("idempotent-replayed") == "true"
    assert client.get("/v1/jobs").json()["count"] == before + 1
    # same key, another request: refused, still one job
    other = submit(client, bundle, params={"toy_a": {"factor": 3}}, key=key)
    assert other.status_code == 409 and "Idempotency-Key" in other.json()["detail"]
    assert client.get("/v1/jobs").json()["count"] == before + 1
    assert wait_job(client, job_id)["state"] == "succeeded"


def test_status_reports_every_stage_with_reason_and_time(finished):
    client, job = finished
    assert statuses(job) == ALL_RAN
    assert all(s["reason"] and s["seconds"] >= 0 and s["error"] is None for s in job["stages"])
    toy_c = next(s for s in job["stages"] if s["name"] == "toy_c")
    assert toy_c["reason"] in ("no cached result", "parameters changed: megabytes")
    assert job["progress"] == 1.0 and job["error"] is None
    assert job["attempts"] == 1 and job["resumes"] == 0
    assert job["retention"]["days"] > 0 and job["retention"]["expires_at"] > job["finished_at"]
    assert job["bundle"]["views"] == ["view0", "view1"]


def test_artifacts_listed_with_digests_and_downloadable_with_etag_and_range(finished):
    client, job = finished
    listing = client.get(f"/v1/jobs/{job['id']}/artifacts").json()
    names = {a["name"]: a for a in listing["data"]}
    assert listing["count"] == len(listing["data"])
    assert "report.json" in names and "stages/toy_c/toy.c/big.bin" in names
    assert names["stages/toy_c/toy.c/big.bin"]["stage"] == "toy_c"
    assert names["report.json"]["media_type"] == "application/json"
    for artifact in listing["data"]:
        response = client.get(f"/v1/jobs/{job['id']}/artifacts/{artifact['name']}")
        assert response.status_code == 200
        assert hashlib.sha256(response.content).hexdigest() == artifact["sha256"]
        assert len(response.content) == artifact["size"]
        assert response.headers["etag"] == f'"{artifact["sha256"]}"'
    big = names["stages/toy_c/toy.c/big.bin"]
    url = f"/v1/jobs/{job['id']}/artifacts/{big['name']}"
    full = client.get(url).content
    part = client.get(url, headers={"Range": "bytes=1000-1999"})
    assert part.status_code == 206 and part.content == full[1000:2000]
    assert part.headers["content-range"] == f"bytes 1000-1999/{big['size']}"
    tail = client.get(url, headers={"Range": "bytes=-10"})
    assert tail.status_code == 206 and tail.content == full[-10:]
    cached = client.get(url, headers={"If-None-Match": f'"{big["sha256"]}"'})
    assert cached.status_code == 304 and cached.content == b""
    bad = client.get(url, headers={"Range": f"bytes={big['size'] + 5}-"})
    assert bad.status_code == 416 and bad.json()["detail"].startswith("Range")


def test_renders_reuse_every_upstream_stage(finished):
    client, job = finished
    placements = [
        {"view": "view0", "objects": [{"name": "cube", "mesh": "objects/cube.obj", "albedo": a}]}
        for a in ([0.1, 0.2, 0.3], [0.7, 0.6, 0.5])
    ]
    results = []
    for i, placement in enumerate(placements):
        if i == 0:  # JSON, mesh from the job's bundle
            response = client.post(f"/v1/jobs/{job['id']}/renders", json=placement)
        else:  # multipart, with a new mesh in the same request
            placement["objects"][0]["mesh"] = "objects/new.obj"
            response = client.post(
                f"/v1/jobs/{job['id']}/renders",
                data={"placement": json.dumps(placement)},
                files={"meshes": ("objects/new.obj", b"v 0 0 0\nv 2 0 0\nv 0 2 0\nf 1 2 3\n")},
            )
        assert response.status_code == 202, response.text
        results.append(wait_render(client, job["id"], response.json()["id"]))
    for render in results:
        assert render["state"] == "succeeded", render
        upstream = {k: v for k, v in statuses(render).items() if k != "toy_render"}
        assert set(upstream.values()) == {"cached"}, statuses(render)
        assert statuses(render)["toy_render"] == "ran"
        assert render["run_seconds"] is not None and render["run_seconds"] >= 0
        assert any(a["stage"] == "toy_render" for a in render["artifacts"])
    assert results[0]["index"] != results[1]["index"]
    listed = client.get(f"/v1/jobs/{job['id']}/renders").json()
    assert listed["count"] >= 2
    artifact = results[1]["artifacts"][0]
    got = client.get(f"/v1/jobs/{job['id']}/artifacts/{artifact['name']}")
    assert got.status_code == 200 and b"objects/cube.obj" in got.content  # request.json
    assert hashlib.sha256(got.content).hexdigest() == artifact["sha256"]


def test_restart_with_changed_parameters_reruns_only_what_changed(backend_server):
    client = backend_server.client()
    response = submit(client, toy_zip(views=4), unique(4))
    job = wait_job(client, response.json()["id"])
    assert statuses(job) == ALL_RAN
    restarted = client.post(f"/v1/jobs/{job['id']}/restart", json={"set": ["toy_a.factor=2"]})
    assert restarted.status_code == 202, restarted.text
    assert restarted.json()["params"] == {"toy_a": {"factor": 2}, "toy_c": {"megabytes": 4}}
    job = wait_job(client, job["id"])
    # toy.a changes; toy.b is recomputed byte-identical, so everything after it is cached
    assert statuses(job) == {
        "toy_a": "ran",
        "toy_b": "ran",
        "toy_c": "cached",
        "toy_crash": "cached",
        "toy_render": "cached",
    }
    assert "parameters changed: factor" in job["stages"][0]["reason"]
    bad = client.post(f"/v1/jobs/{job['id']}/restart", json={"params": {"toy_a": {"nope": 1}}})
    assert bad.status_code == 422 and "nope" in bad.json()["detail"]


def test_events_stream_status_until_the_job_finishes(backend_server):
    client = backend_server.client()
    response = submit(client, toy_zip(views=5), unique(5, seconds=1.0))
    job_id = response.json()["id"]
    events = []
    with client.stream("GET", f"/v1/jobs/{job_id}/events", timeout=60) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        event: dict = {}
        for line in stream.iter_lines():
            if line.startswith("event: "):
                event = {"event": line[7:]}
            elif line.startswith("id: "):
                event["id"] = int(line[4:])
            elif line.startswith("data: "):
                event["data"] = json.loads(line[6:])
            elif line == "" and event:
                events.append(event)
                if event["event"] == "end":
                    break
                event = {}
    status = [e for e in events if e["event"] == "status"]
    assert events[-1] == {"event": "end", "data": {"state": "succeeded"}}
    assert status[-1]["data"]["state"] == "succeeded"
    ids = [e["id"] for e in status]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    seen = [e["data"]["state"] for e in status]
    assert "running" in seen  # toy_c takes a second: the stream shows the job running
    running = [e for e in status if e["data"]["state"] == "running"]
    assert any(s["status"] == "running" for e in running for s in e["data"]["stages"])


def test_cancel_a_running_job_and_delete_it(backend_server):
    client = backend_server.client()
    response = submit(client, toy_zip(views=6), unique(6, seconds=8.0))
    job_id = response.json()["id"]
    for _ in range(200):
        job = client.get(f"/v1/jobs/{job_id}").json()
        if statuses(job)["toy_c"] == "running":
            break
        time.sleep(0.05)
    cancelled = client.post(f"/v1/jobs/{job_id}/cancel")
    assert cancelled.status_code == 202 and cancelled.json()["cancel_requested"]
    job = wait_job(client, job_id, timeout=20)
    assert job["state"] == "cancelled"
    assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 409
    assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
    assert client.get(f"/v1/jobs/{job_id}").status_code == 404


def test_a_tenant_sees_only_its_own_jobs(finished, backend_server):
    _, job = finished
    bob = backend_server.client("bob")
    for path in ("", "/artifacts", "/renders", "/artifacts/report.json", "/events"):
        response = bob.get(f"/v1/jobs/{job['id']}{path}")
        assert response.status_code == 404, (path, response.text)
        assert response.json()["detail"] == "job not found"
    assert bob.post(f"/v1/jobs/{job['id']}/cancel").status_code == 404
    assert bob.delete(f"/v1/jobs/{job['id']}").status_code == 404
    assert all(j["id"] != job["id"] for j in bob.get("/v1/jobs").json()["data"])
    anonymous = httpx.get(f"{backend_server.url}/v1/jobs/{job['id']}")
    assert anonymous.status_code == 401
    wrong = httpx.get(f"{backend_server.url}/v1/jobs", headers={"X-API-Key": "x" * 40})
    assert wrong.status_code == 401 and wrong.json()["detail"] == "invalid or revoked API key"


def test_options_describe_every_stage_parameter(backend_server):
    options = backend_server.client().get("/v1/options").json()
    params = {(p["stage"], p["name"]): p for p in options["params"]}
    assert params[("toy_c", "megabytes")]["default"] == 1
    assert params[("toy_c", "megabytes")]["minimum"] == 0
    assert params[("toy_a", "factor")]["help"] == "multiplies the view count"
    assert [s["name"] for s in options["stages"]][0] == "toy_a"
    assert options["limits"]["max_image_pixels"] > 0
    # byte, count and pixel limits are integers in the JSON (1048576, not 1048576.0)
    assert options["limits"]["max_json_bytes"] == 1 << 20
    counts = {k: v for k, v in options["limits"].items() if k != "max_compression_ratio"}
    assert counts and all(type(v) is int for v in counts.values()), counts


def test_render_idempotency_key_replays_the_same_request_and_rejects_another(finished):
    client, job = finished
    url = f"/v1/jobs/{job['id']}/renders"
    cube = {"name": "cube", "mesh": "objects/cube.obj", "albedo": [0.5, 0.5, 0.5]}
    placement = {"view": "view0", "objects": [cube]}
    key = {"Idempotency-Key": f"render-{job['id'][:8]}"}
    first = client.post(url, json=placement, headers=key)
    assert first.status_code == 202, first.text
    again = client.post(url, json=placement, headers=key)
    assert again.status_code == 202 and again.json()["id"] == first.json()["id"]
    assert again.headers.get("Idempotent-Replayed") == "true"
    assert "Idempotent-Replayed" not in first.headers
    placement["objects"][0]["albedo"] = [0.9, 0.1, 0.1]
    other = client.post(url, json=placement, headers=key)
    assert other.status_code == 409
    assert "render request" in other.json()["detail"]
    assert first.json()["id"] in json.dumps(other.json())
    wait_render(client, job["id"], first.json()["id"])
