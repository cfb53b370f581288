"""Crashes lose nothing (issue 7): SIGKILL the server (and its workers) at random points
while toy jobs are submitted and run, 20+ times, restart it each time, then check that
0 accepted jobs are lost or duplicated, 0 artifacts fail their digest, and every job
finished or failed with a reason. A stage that kills its worker is retried, three deaths
fail its job with that reason."""

from __future__ import annotations

import logging
import os
import random
import signal
import threading
import time

import httpx
import pytest

from relight.pipeline.store import ArtifactStore
from tests.test_service_harness import Server, statuses, submit, toy_zip, wait_job

pytestmark = pytest.mark.timeout(400)
log = logging.getLogger(__name__)

KILLS = 20
SEED = 20031
SETTLE_TIMEOUT_S = 180


class Submitter(threading.Thread):
    """Submits toy jobs with idempotency keys, retrying unanswered ones with the same key."""

    def __init__(self, server: Server, rng: random.Random) -> None:
        super().__init__(daemon=True)
        self.server = server
        self.rng = rng
        self.accepted: dict[str, str] = {}  # key -> job id (a 202 was received)
        self.unanswered: dict[str, tuple[bytes, dict]] = {}
        self.stop = threading.Event()
        self.count = 0

    def request(self) -> tuple[str, bytes, dict]:
        self.count += 1
        n = self.count
        params = {"toy_c": {"megabytes": 1 + n % 3, "seconds": self.rng.uniform(0.05, 0.4)}}
        return f"crash-{n}", toy_zip(views=n), params

    def send(self, key: str, bundle: bytes, params: dict) -> bool:
        try:
            with self.server.client(timeout=10) as client:
                response = submit(client, bundle, params, key=key)
        except httpx.HTTPError:
            self.unanswered[key] = (bundle, params)
            return False
        assert response.status_code == 202, response.text
        self.accepted[key] = response.json()["id"]
        self.unanswered.pop(key, None)
        return True

    def run(self) -> None:
        while not self.stop.is_set():
            for key, (bundle, params) in list(self.unanswered.items()):
                if not self.send(key, bundle, params):
                    break
            else:
                self.send(*self.request())
            time.sleep(self.rng.uniform(0.05, 0.4))


def test_sigkill_at_random_points_loses_no_accepted_job(tmp_path):
    rng = random.Random(SEED)
    server = Server(tmp_path / "data", env={"RELIGHT_MAX_JOBS": "3", "RELIGHT_WORKERS": "2"})
    server.start()
    submitter = Submitter(server, rng)
    submitter.start()
    worker_kills = 0
    try:
        for i in range(KILLS):
            time.sleep(rng.uniform(0.2, 1.5))
            if i % 4 == 1 and server.children():  # sometimes a worker first
                os.kill(rng.choice(server.children()), signal.SIGKILL)
                worker_kills += 1
                time.sleep(rng.uniform(0.0, 0.5))
            server.kill()
            server.start()
        submitter.stop.set()
        submitter.join(timeout=30)
        for key, (bundle, params) in list(submitter.unanswered.items()):
            assert submitter.send(key, bundle, params), f"retry of {key} failed"
        client = server.client()
        jobs = {
            key: wait_job(client, job_id, SETTLE_TIMEOUT_S)
            for key, job_id in submitter.accepted.items()
        }
        listed = client.get("/v1/jobs", params={"limit": 200}).json()
    finally:
        submitter.stop.set()
        server.stop()
    # 0 accepted jobs lost, none created twice
    assert len(jobs) >= KILLS, "too few jobs to make the test meaningful"
    assert listed["count"] == len(jobs)
    assert {j["id"] for j in listed["data"]} == set(submitter.accepted.values())
    # every job finished, or failed with a reason
    for job in jobs.values():
        assert job["state"] in ("succeeded", "failed"), job
        if job["state"] == "failed":
            assert job["error"]["detail"], job
    succeeded = [j for j in jobs.values() if j["state"] == "succeeded"]
    assert len(succeeded) >= 0.9 * len(jobs), [j["error"] for j in jobs.values()]
    assert sum(j["resumes"] for j in jobs.values()) > 0, "no kill hit a running job"
    # 0 artifacts failing their digest
    store = ArtifactStore(tmp_path / "data" / "store")
    trees = [d.name for d in (store.root / "trees").glob("*/*") if not d.name.startswith(".")]
    assert trees and all(store.verify_tree(t) for t in trees)
    log.warning(
        "crash test: %d server kills, %d worker kills, %d jobs, %d succeeded, %d resumes",
        KILLS,
        worker_kills,
        len(jobs),
        len(succeeded),
        sum(j["resumes"] for j in jobs.values()),
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("crash") / "data").start()
    yield srv
    srv.stop()


def test_a_stage_that_kills_its_worker_three_times_fails_the_job_with_that_reason(server):
    client = server.client()
    response = submit(client, toy_zip(views=2), {"toy_crash": {"crash": True}})
    job = wait_job(client, response.json()["id"], timeout=60)
    assert job["state"] == "failed"
    assert "stage toy_crash killed its worker process 3 times" in job["error"]["detail"]
    assert "SIGKILL" in job["error"]["detail"]
    assert job["error"]["problems"][0]["where"] == "stage toy_crash"
    assert statuses(job)["toy_crash"] == "failed" and statuses(job)["toy_c"] == "ran"
    # the pool replaced the dead worker: the next job runs
    again = submit(client, toy_zip(views=3))
    assert wait_job(client, again.json()["id"])["state"] == "succeeded"


def test_a_worker_killed_once_is_replaced_and_its_stage_retried(server):
    client = server.client()
    response = submit(client, toy_zip(views=4), {"toy_c": {"megabytes": 5, "seconds": 3.0}})
    job_id = response.json()["id"]
    deadline = time.monotonic() + 30
    while statuses(client.get(f"/v1/jobs/{job_id}").json())["toy_c"] != "running":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(0.5)
    before = set(server.children())
    for pid in before:  # the stage runs in one of them; kill them all once
        os.kill(pid, signal.SIGKILL)
    job = wait_job(client, job_id, timeout=60)
    assert job["state"] == "succeeded", job
    assert statuses(job)["toy_c"] == "ran"
    assert not before & set(server.children()), "dead workers were not replaced"
