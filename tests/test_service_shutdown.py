"""Graceful SIGTERM of ``relight serve`` (issue 17, item 7), with the real stages.

The API process must not load the native libraries the stages use: pycolmap installs
glog's failure-signal handler, which turned a plain SIGTERM into ``*** Aborted ... stack
trace`` and exit 143. A bundle with a COLMAP model, an EXR and meshes (the demo room) is
accepted (its deep checks run in the checker process), then an upload is left half-sent,
SIGTERM arrives, the rest is sent: that request must still get its 202, the server must
exit 0 with its workers gone and no "Aborted" in its output."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.test_service_harness import KEYS, REPO, Server, submit, zip_dir

pytestmark = pytest.mark.timeout(240)

DEMO_BUNDLE = REPO / "examples" / "demo-room" / "bundle"
NATIVE = ("pycolmap", "open3d", "OpenImageIO", "embreex", "pymeshlab", "libglog")


def _mapped(pid: int) -> set[str]:
    """Which of the native libraries are mapped into process ``pid``."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    return {name for name in NATIVE if name in maps}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return "?"


def _multipart(bundle: bytes, boundary: str) -> tuple[bytes, bytes]:
    """A one-file multipart body split in two: its head (with half the file) and the rest."""
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="bundle"; '
        f'filename="scene.zip"\r\nContent-Type: application/zip\r\n\r\n'
    ).encode()
    tail = f"\r\n--{boundary}--\r\n".encode()
    half = len(bundle) // 2
    return head + bundle[:half], bundle[half:] + tail


def test_sigterm_drains_a_request_in_flight_and_exits_0(tmp_path: Path) -> None:
    server = Server(tmp_path / "data", env={"RELIGHT_PLUGINS": "relight.dag"}).start()
    try:
        bundle = zip_dir(DEMO_BUNDLE)
        with server.client(timeout=120) as client:
            first = submit(client, bundle)
        assert first.status_code == 202, first.text
        assert server.proc is not None
        assert _mapped(server.proc.pid) == set(), "the API process loaded a native library"
        workers = server.children()

        boundary = "relight-shutdown-test"
        part1, part2 = _multipart(bundle, boundary)
        half_sent = threading.Event()
        terminated = threading.Event()

        def body() -> Iterator[bytes]:
            yield part1
            half_sent.set()
            terminated.wait(timeout=30)
            time.sleep(0.5)  # the server is shutting down while the rest arrives
            yield part2

        answer: dict[str, httpx.Response | BaseException] = {}

        def upload() -> None:
            try:
                answer["response"] = httpx.post(
                    server.url + "/v1/jobs",
                    content=body(),
                    headers={
                        "X-API-Key": KEYS["alice"],
                        "Content-Type": f"multipart/form-data; boundary={boundary}",
                    },
                    timeout=120,
                )
            except BaseException as exc:  # reported by the assertion below
                answer["response"] = exc

        thread = threading.Thread(target=upload)
        thread.start()
        assert half_sent.wait(timeout=30)
        time.sleep(0.5)
        server.proc.send_signal(signal.SIGTERM)
        terminated.set()
        thread.join(timeout=120)
        code = server.proc.wait(timeout=60)
        response = answer.get("response")
        assert isinstance(response, httpx.Response), f"the request in flight failed: {response}"
        assert response.status_code == 202, response.text
        log = server.log_text()
        assert code == 0, log
        assert "Aborted" not in log and "stack trace" not in log, log
        deadline = time.monotonic() + 10
        while [pid for pid in workers if _alive(pid)] and time.monotonic() < deadline:
            time.sleep(0.1)
        left = {pid: _cmdline(pid) for pid in workers if _alive(pid)}
        assert not left, f"processes outlived the server: {left}"
    finally:
        server.kill()
