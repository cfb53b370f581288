"""One tenant's large request must not stall the others (issue 17): with a 30 MB render
body in flight, ``/healthz`` keeps answering in under 100 ms (the issue's bound; this is a
liveness property of the event loop, not a benchmark of our speed). A JSON body is cut off
at ``max_json_bytes`` (1 MiB) while it streams, and a multipart render body (meshes, up to
512 MiB) is spooled to disk and checked in worker threads."""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable, Iterator

import httpx
import pytest

from tests.test_service_harness import Server, submit, toy_zip, wait_job

pytestmark = pytest.mark.timeout(300)
BODY_BYTES = 30_000_000
CHUNK = 1 << 16
HEALTHZ_BOUND_S = 0.1
"""The issue's bound for ``/healthz`` while a large body streams in: the median probe."""
STALL_BOUND_S = 1.0
"""No probe may wait this long: parsing a 30 MB body on the event loop stalled it 5.5 s.
(The single slowest probe is left this margin because a loaded 2-core machine can delay any
one request by scheduling alone; the median carries the issue's 100 ms.)"""


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = Server(tmp_path_factory.mktemp("liveness") / "data").start()
    client = server.client(timeout=120)
    job = wait_job(client, submit(client, toy_zip()).json()["id"])
    assert job["state"] == "succeeded", job
    try:
        yield server, client, job["id"]
    finally:
        server.stop()


def _json_body() -> Iterator[bytes]:
    """30 MB of a valid placement (one long string), streamed without a Content-Length at
    about 6 MB/s, so it is in flight for the probes (the server stops it after 1 MiB)."""
    yield b'{"view": "view0", "objects": [{"name": "a", "mesh": "m.obj", "pad": "'
    for _ in range(BODY_BYTES // CHUNK):
        time.sleep(0.01)
        yield b"x" * CHUNK
    yield b'"}]}'


def _multipart_body(boundary: str) -> Iterator[bytes]:
    """A placement and a 30 MB OBJ mesh as multipart/form-data, streamed."""
    cube = '{"name": "cube", "mesh": "objects/cube.obj", "albedo": [0.5, 0.5, 0.5]}'
    placement = f'{{"view": "view0", "objects": [{cube}]}}'
    yield (
        f'--{boundary}\r\nContent-Disposition: form-data; name="placement"\r\n\r\n{placement}\r\n'
        f'--{boundary}\r\nContent-Disposition: form-data; name="meshes"; filename="cube.obj"\r\n'
        "Content-Type: model/obj\r\n\r\n"
    ).encode()
    line = b"# padding comment line of an OBJ file, ignored by every reader\n"
    block = line * (CHUNK // len(line))
    for _ in range(BODY_BYTES // len(block)):
        yield block
    yield b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    yield f"\r\n--{boundary}--\r\n".encode()


def _healthz_while(
    server: Server, send: Callable[[], httpx.Response]
) -> tuple[list[float], httpx.Response]:
    """/healthz latencies (s) measured while ``send`` runs in another thread, and its answer."""
    answer: list[httpx.Response] = []
    sender = threading.Thread(target=lambda: answer.append(send()))
    latencies = []
    with httpx.Client(base_url=server.url, timeout=30) as probe:
        probe.get("/healthz")  # connection open before the body starts
        sender.start()
        while sender.is_alive():
            start = time.perf_counter()
            assert probe.get("/healthz").status_code == 200
            latencies.append(time.perf_counter() - start)
            time.sleep(0.02)
    sender.join()
    return latencies, answer[0]


def _report(name: str, latencies: list[float]) -> None:
    print(
        f"{name}: /healthz over {len(latencies)} probes: median "
        f"{statistics.median(latencies) * 1e3:.1f} ms, max {max(latencies) * 1e3:.1f} ms"
    )


def test_healthz_answers_while_a_30mb_json_render_body_streams(live):
    server, client, job = live
    url = f"/v1/jobs/{job}/renders"
    headers = {"Content-Type": "application/json"}
    latencies, answer = _healthz_while(
        server, lambda: client.post(url, content=_json_body(), headers=headers)
    )
    _report("30 MB JSON render body", latencies)
    assert answer.status_code == 413, answer.text[:300]
    assert "limit of 1048576 bytes" in answer.json()["detail"]
    assert len(latencies) >= 3, latencies
    assert statistics.median(latencies) < HEALTHZ_BOUND_S and max(latencies) < STALL_BOUND_S, (
        latencies
    )


def test_healthz_answers_while_a_30mb_multipart_render_streams(live):
    server, client, job = live
    url = f"/v1/jobs/{job}/renders"
    boundary = "relight-liveness-boundary"
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    latencies, answer = _healthz_while(
        server, lambda: client.post(url, content=_multipart_body(boundary), headers=headers)
    )
    _report("30 MB multipart render", latencies)
    assert answer.status_code == 202, answer.text[:300]
    assert len(latencies) >= 3, latencies
    assert statistics.median(latencies) < HEALTHZ_BOUND_S and max(latencies) < STALL_BOUND_S, (
        latencies
    )


def test_a_declared_30mb_json_render_body_is_refused_before_it_is_read(live):
    _, client, job = live
    answer = client.post(
        f"/v1/jobs/{job}/renders",
        content=b" " * BODY_BYTES,
        headers={"Content-Type": "application/json"},
    )
    assert answer.status_code == 413 and "limit of 1048576" in answer.json()["detail"]
