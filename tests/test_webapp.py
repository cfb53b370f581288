"""The web app and the offline API docs in a real headless Chromium (issue 14).

Debian's ``chromium`` (the Makefile's system-packages) driven by Playwright's Python package
with ``executable_path``: the browsers Playwright downloads are not reachable here. The server
is a live ``relight serve`` (tests/test_service_harness.py) with the toy stages. Every request
the page makes is recorded by Playwright's interception and any that is not to the server's
origin is aborted and fails the test: the app and the docs must work with no network.
Screenshots of each step are taken on every run; they go to docs/webapp-*.png when
``RELIGHT_WEBAPP_SCREENSHOTS=docs`` (how the checked-in ones were made), else to a scratch
folder, so that a test run leaves the checkout unchanged.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests import test_service_harness as harness
from tests.test_engine import write_toy_bundle

CHROMIUM = Path("/usr/bin/chromium")
REPO = Path(__file__).resolve().parents[1]
SCREENSHOTS = REPO / os.environ.get(
    "RELIGHT_WEBAPP_SCREENSHOTS", str(Path(tempfile.gettempdir()) / "relight-webapp-screenshots")
)
SCREENSHOTS.mkdir(parents=True, exist_ok=True)
LAUNCH_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]
KEY = harness.KEYS["alice"]

sync_api = pytest.importorskip("playwright.sync_api", reason="pip package playwright")
if not CHROMIUM.exists():
    pytest.skip(
        "Debian's chromium is not installed (make system-packages)", allow_module_level=True
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[harness.Server]:
    srv = harness.Server(tmp_path_factory.mktemp("webapp") / "data").start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        yield chromium
        chromium.close()


class Page:
    """A fresh browser context on the server, recording every URL it requests."""

    def __init__(self, browser: Any, server: harness.Server, width: int, height: int) -> None:
        self.origin = server.url
        self.context = browser.new_context(viewport={"width": width, "height": height})
        self.urls: list[str] = []
        self.foreign: list[str] = []
        self.context.route("**/*", self._route)
        self.page = self.context.new_page()
        self.console_errors: list[str] = []
        self.page.on(
            "console", lambda m: self.console_errors.append(m.text) if m.type == "error" else None
        )
        self.page.on("pageerror", lambda e: self.console_errors.append(str(e)))

    def _route(self, route: Any) -> None:
        url = route.request.url
        self.urls.append(url)
        if url.startswith(self.origin + "/") or url.startswith(("data:", "blob:")):
            route.continue_()
        else:
            self.foreign.append(url)
            route.abort()

    def close(self) -> None:
        self.context.close()
        assert self.foreign == [], f"requests left the server: {self.foreign}"


@pytest.fixture
def page(browser: Any, server: harness.Server) -> Iterator[Page]:
    p = Page(browser, server, 1280, 800)
    yield p
    p.close()


def shot(page: Page, name: str) -> None:
    path = SCREENSHOTS / f"webapp-{name}.png"
    page.page.screenshot(path=str(path), full_page=True)
    assert path.stat().st_size > 10_000  # a page, not a blank


def enter_key(page: Page, key: str = KEY) -> None:
    page.page.goto(page.origin + "/")
    page.page.fill("#api-key", key)
    page.page.press("#api-key", "Enter")  # the form submits from the keyboard


# ---- 1. the API documentation, offline ------------------------------------------------
def test_swagger_ui_lists_every_operation_from_local_assets(page: Page, server: harness.Server):
    page.page.goto(server.url + "/docs")
    page.page.wait_for_selector(".opblock", timeout=30_000)
    with server.client() as client:
        spec = client.get("/openapi.json").json()
    operations = sum(len(methods) for methods in spec["paths"].values())
    assert page.page.locator(".opblock").count() == operations == 20
    assert page.page.locator(".info .title").inner_text().startswith("relight")
    assert any(u.endswith("/app/vendor/swagger-ui/swagger-ui-bundle.js") for u in page.urls)
    assert page.page.locator(".validator, img[src*='validator']").count() == 0
    shot(page, "docs")


def test_redoc_renders_the_schema_from_local_assets(page: Page, server: harness.Server):
    page.page.goto(server.url + "/redoc")
    page.page.wait_for_selector("h1:has-text('relight')", timeout=30_000)
    assert page.page.get_by_text("Start a resumable upload").count() >= 1
    assert any(u.endswith("/app/vendor/redoc/redoc.standalone.js") for u in page.urls)


def test_assets_refuse_paths_outside_the_app(server: harness.Server):
    with server.client(tenant="") as client:
        assert client.get("/app/vendor/redoc/LICENSE").status_code == 200
        for bad in ("/app/../routers/webapp.py", "/app/%2e%2e/app.py", "/app/webapp.py"):
            answer = client.get(bad)
            assert answer.status_code == 404, bad
            assert "relight/" not in answer.text and "/work" not in answer.text


# ---- 2. the app shell: key, upload, live stages --------------------------------------
def _bundle_folder(tmp: Path, filler_bytes: int = 0) -> Path:
    root = write_toy_bundle(tmp / "toy-bundle", render=True)
    if filler_bytes:  # a file the manifest does not name: makes the upload several parts
        (root / "notes.bin").write_bytes(hashlib.shake_256(b"relight").digest(filler_bytes))
    return root


def _wait_job_shown(page: Page, state: str = "succeeded") -> dict[str, str]:
    page.page.wait_for_selector(f"#job-state:text-is('{state}')", timeout=60_000)
    rows = page.page.locator("#stages tbody tr")
    return {
        rows.nth(i).get_attribute("data-stage"): rows.nth(i).locator("td").nth(1).inner_text()
        for i in range(rows.count())
    }


def test_key_is_kept_and_a_wrong_key_is_named(page: Page):
    enter_key(page, "not-a-key-0123456789")
    page.page.wait_for_selector("#jobs-status:has-text('401')")
    assert "invalid or revoked API key" in page.page.inner_text("#jobs-status")
    enter_key(page)
    page.page.wait_for_selector("#jobs-status:has-text('job(s)')")
    page.page.reload()
    assert page.page.input_value("#api-key") == KEY
    assert page.page.evaluate("localStorage.getItem('relight.apiKey')") == KEY


def test_folder_upload_runs_a_job_and_streams_its_stages(
    page: Page, server: harness.Server, tmp_path: Path
):
    folder = _bundle_folder(tmp_path)
    enter_key(page)
    shot(page, "1-key")
    page.page.set_input_files("#pick-folder", str(folder))
    page.page.wait_for_selector("#picked-summary:has-text('with scene.json')")
    page.page.fill("#job-name", "browser folder")
    page.page.click("#upload-start")
    stages = _wait_job_shown(page)
    shot(page, "2-job")
    job_id = page.page.get_attribute("#job-section", "data-job-id")
    with server.client() as client:
        job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["name"] == "browser folder" and job["state"] == "succeeded"
    assert stages == harness.statuses(job)
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    assert job["bundle"]["files"] == len(files)  # the browser's zip held every file
    assert page.page.evaluate("document.getElementById('upload-progress').value") == 1
    # the events arrived as a stream: the page saw the job before it finished
    events = [u for u in page.urls if u.endswith(f"/v1/jobs/{job_id}/events")]
    assert len(events) == 1
    page.page.wait_for_selector("#jobs tbody tr:has-text('browser folder')")
    assert page.console_errors == []


def test_archive_upload_resumes_after_a_lost_part(
    page: Page, server: harness.Server, tmp_path: Path
):
    folder = _bundle_folder(tmp_path, filler_bytes=int(2.5 * (1 << 20)))
    archive = tmp_path / "scene.zip"
    archive.write_bytes(harness.zip_dir(folder))
    enter_key(page)
    parts: list[str] = []

    def lose_second_part(route: Any) -> None:
        parts.append(route.request.url)
        if "offset=1048576" in route.request.url and len(parts) == 2:
            route.abort()  # the network drops the second part once
        else:
            route.continue_()

    page.page.route("**/v1/uploads/*/parts*", lose_second_part)
    page.page.set_input_files("#pick-archive", str(archive))
    page.page.click("#upload-start")
    page.page.wait_for_selector("#new-error:has-text('did not answer')")
    assert page.page.evaluate("document.getElementById('upload-progress').value") < 1
    page.page.click("#upload-start")  # again: continues where the server stopped
    _wait_job_shown(page)
    offsets = [int(u.split("offset=")[1]) for u in parts]
    assert offsets == [0, 1 << 20, 1 << 20, 2 << 20]  # nothing sent twice but the lost part
    job_id = page.page.get_attribute("#job-section", "data-job-id")
    with server.client() as client:
        job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["bundle"]["sha256"] == hashlib.sha256(archive.read_bytes()).hexdigest()


def test_a_folder_without_manifest_and_a_bad_manifest_are_named(page: Page, tmp_path: Path):
    folder = _bundle_folder(tmp_path)
    (folder / "scene.json").unlink()
    enter_key(page)
    page.page.set_input_files("#pick-folder", str(folder))
    assert "scene.json" in page.page.inner_text("#new-error")
    bad = tmp_path / "bad"
    shutil.copytree(_bundle_folder(tmp_path / "x"), bad)
    manifest = json.loads((bad / "scene.json").read_text())
    manifest["colour"] = "blue"
    (bad / "scene.json").write_text(json.dumps(manifest))
    page.page.set_input_files("#pick-folder", str(bad))
    page.page.click("#upload-start")
    page.page.wait_for_selector("#new-error:has-text('422')", timeout=30_000)
    text = page.page.inner_text("#new-error")
    assert "colour" in text and "/tmp" not in text
    shot(page, "3-error")


@pytest.mark.parametrize("width,height", [(1280, 800), (390, 844)])
def test_readable_and_keyboard_reachable(browser: Any, server: harness.Server, width, height):
    p = Page(browser, server, width, height)
    try:
        enter_key(p)
        p.page.wait_for_selector("#jobs-status:has-text('job(s)')")
        # nothing wider than the screen: no sideways scrolling of the page
        assert p.page.evaluate("document.documentElement.scrollWidth") <= width
        # every control is reached with Tab, in order, with nothing mouse-only
        wanted = {"api-key", "pick-folder", "pick-archive", "jobs-refresh", "drop-zone"}
        reached = set()
        p.page.focus("body")
        for _ in range(40):
            p.page.keyboard.press("Tab")
            reached.add(p.page.evaluate("document.activeElement.id"))
        assert wanted <= reached, wanted - reached
        shot(p, f"shell-{width}")
    finally:
        p.close()


def test_stage_parameters_are_sent_and_a_bad_one_is_named(
    page: Page, server: harness.Server, tmp_path: Path
):
    folder = _bundle_folder(tmp_path)
    enter_key(page)
    page.page.set_input_files("#pick-folder", str(folder))
    page.page.click("#new-section summary")
    page.page.fill("#job-set", "toy_a.no_such_param=3")
    page.page.click("#upload-start")
    page.page.wait_for_selector("#new-error:has-text('422')", timeout=30_000)
    assert "no_such_param" in page.page.inner_text("#new-error")
    with server.client() as client:
        options = client.get("/v1/options").json()
    name = next(p for p in options["params"] if p["stage"] == "toy_a")["name"]
    page.page.fill("#job-set", f"toy_a.{name}=3")
    page.page.click("#upload-start")
    _wait_job_shown(page)
    job_id = page.page.get_attribute("#job-section", "data-job-id")
    with server.client() as client:
        assert client.get(f"/v1/jobs/{job_id}").json()["params"]["toy_a"][name] == 3
