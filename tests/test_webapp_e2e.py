"""The issue's end-to-end test (issue 14, "Done when"), in a real headless Chromium against a
live ``relight serve`` running the real DAG (``RELIGHT_PLUGINS=relight.dag``):

1. upload the demo room's photos (examples/demo-room/bundle without its light annotations);
2. annotate by clicking at the bundle's pixels (tests/test_webapp_annotate.py's clicks);
3. watch the job finish in the page; the recovered light is checked against the demo's
   ground truth (examples/demo-room/truth.json, from the Mitsuba scene that made the photo);
4. drag a sphere onto the floor, then drag it across the floor;
5. the image the page shows is byte-for-byte the API's render of the placement it posted, that
   placement's pixel is where the pointer let go, and the object's pixels (the only reddish
   ones in the room) moved with the drag.

Every request stays on the server (the Page fixture fails otherwise). About 3 minutes.
"""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import numpy as np
import pytest

from tests import test_service_harness as harness
from tests.test_webapp import Page, browser, enter_key, shot  # noqa: F401 (fixtures)
from tests.test_webapp_annotate import (
    DEMO,
    annotate_light,
    demo_without_light_annotations,
    project,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]
Image = pytest.importorskip("PIL.Image")
FAST = [
    "pixel_data.shadow_rays=16",
    "form_factors.samples_near=16",
    "rerender_check.gather_strata=3",
]
FLOOR_START = (80.0, 200.0)  # photo pixels on the demo room's floor, clear of the box
FLOOR_END = (125.0, 215.0)


@pytest.fixture(scope="module")
def real_server(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("webapp-e2e") / "data"
    srv = harness.Server(data, env={"RELIGHT_PLUGINS": "relight.dag"}).start()
    yield srv
    srv.stop()


def client_point(tab: Page, pixel: tuple[float, float]) -> tuple[float, float]:
    """Where photo pixel ``pixel`` of the placement image is on the screen."""
    box = tab.page.locator("#place-image").bounding_box()
    w, h = tab.page.evaluate(
        "() => [document.getElementById('place-image').naturalWidth,"
        " document.getElementById('place-image').naturalHeight]"
    )
    return box["x"] + pixel[0] / w * box["width"], box["y"] + pixel[1] / h * box["height"]


def drag(tab: Page, start: tuple[float, float], end: tuple[float, float]) -> None:
    """Press at photo pixel ``start``, move in steps, release at ``end``."""
    tab.page.locator("#place-image").scroll_into_view_if_needed()
    x0, y0 = client_point(tab, start)
    x1, y1 = client_point(tab, end)
    tab.page.mouse.move(x0, y0)
    tab.page.mouse.down()
    tab.page.mouse.move(x1, y1, steps=8)
    tab.page.mouse.up()


def shown_render(tab: Page, pixel: tuple[float, float]) -> tuple[str, bytes]:
    """Wait until the page shows the render placed at ``pixel``; its id and PNG bytes."""
    tab.page.wait_for_function(
        "p => { const d = document.getElementById('place-image').dataset.pixel;"
        " if (!d) return false; const q = JSON.parse(d);"
        " return Math.abs(q[0] - p[0]) < 0.5 && Math.abs(q[1] - p[1]) < 0.5; }",
        arg=list(pixel),
        timeout=300_000,
    )
    render_id = tab.page.get_attribute("#place-image", "data-render-id")
    b64 = tab.page.evaluate(
        "async () => { const r = await fetch(document.getElementById('place-image').src);"
        " const b = new Uint8Array(await r.arrayBuffer()); let s = '';"
        " for (const x of b) s += String.fromCharCode(x); return btoa(s); }"
    )
    return render_id, base64.b64decode(b64)


def red_centroid(png: bytes) -> np.ndarray:
    """Mean pixel (u, v, bundle convention) of the reddish pixels: the sphere's albedo is
    (0.8, 0.25, 0.2) and nothing else in the demo room is red."""
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), float)
    red = (rgb[..., 0] > 1.6 * rgb[..., 1]) & (rgb[..., 0] > 1.6 * rgb[..., 2]) & (rgb[..., 0] > 40)
    v, u = np.nonzero(red)
    assert len(u) > 50, f"only {len(u)} reddish pixels: no object in the render"
    return np.array([u.mean() + 0.5, v.mean() + 0.5])


def superseded_check(tab: Page, server: harness.Server, job_id: str) -> None:
    """Two drags in a row, the first render's answer held back until the second is shown:
    the late one must not replace the newer image."""
    held: list = []
    held_id: list[str] = []

    def hold_first(route) -> None:
        rid = route.request.url.split("?")[0].rstrip("/").split("/")[-1]
        if route.request.method == "GET" and not held_id:
            held_id.append(rid)
        if route.request.method == "GET" and held_id and rid == held_id[0]:
            held.append(route)  # answered later, after the newer render is on screen
        else:
            route.continue_()

    tab.page.route(f"**/v1/jobs/{job_id}/renders/*", hold_first)
    late, newest = (100.0, 205.0), (60.0, 210.0)
    drag(tab, FLOOR_END, late)
    while not held:
        tab.page.wait_for_timeout(100)
    drag(tab, late, newest)
    newest_id, _ = shown_render(tab, newest)
    assert newest_id != held_id[0]
    for route in held:
        route.continue_()
    tab.page.unroute(f"**/v1/jobs/{job_id}/renders/*")
    with server.client() as client:
        assert harness.wait_render(client, job_id, held_id[0])["state"] == "succeeded"
    tab.page.wait_for_timeout(1500)  # the late answer arrives and is dropped
    assert tab.page.get_attribute("#place-image", "data-render-id") == newest_id
    pixel = json.loads(tab.page.get_attribute("#place-image", "data-pixel"))
    assert np.max(np.abs(np.subtract(pixel, newest))) < 0.5


def test_upload_annotate_watch_and_drag_an_object(browser, real_server, tmp_path: Path):  # noqa: F811
    tab = Page(browser, real_server, 1280, 800)
    try:
        folder, light = demo_without_light_annotations(tmp_path)
        enter_key(tab)
        tab.page.set_input_files("#pick-folder", str(folder))
        tab.page.wait_for_selector("#annotate-photo:has-text('320×240')")
        annotate_light(tab, light)
        tab.page.fill("#job-name", "demo room, clicked")
        tab.page.click("#new-section summary")  # stage parameters: fewer rays, a faster test
        tab.page.fill("#job-set", "\n".join(FAST))
        tab.page.click("#upload-start")
        tab.page.wait_for_selector(
            "#job-state:text-matches('running|succeeded|failed'), #new-error:not(:empty)",
            timeout=120_000,
        )
        assert tab.page.inner_text("#new-error") == ""
        shot(tab, "e2e-1-running")
        tab.page.wait_for_selector("#job-state:text-matches('succeeded|failed')", timeout=900_000)
        assert tab.page.inner_text("#job-state") == "succeeded", tab.page.inner_text("#job-error")
        tab.page.wait_for_selector("#results-light:has-text('Light at')", timeout=30_000)
        job_id = tab.page.get_attribute("#job-section", "data-job-id")
        client = real_server.client(timeout=60)

        # the light fitted from the clicks, against the scene's ground truth
        params = client.get(f"/v1/jobs/{job_id}").json()["params"]
        assert params["pixel_data"]["shadow_rays"] == 16  # the page sent the parameters
        fitted = client.get(f"/v1/jobs/{job_id}/artifacts/light.json").json()
        truth = json.loads((DEMO.parent / "truth.json").read_text())
        truth_position = np.asarray(truth["light_position"], float)
        error_m = np.abs(np.asarray(fitted["position"]) - truth_position)
        fit_std_m = np.asarray(fitted["fit"]["std_m"])
        print(f"light from clicks: {fitted['position']} m, truth {truth_position.tolist()} m,")
        print(f"  |error| {error_m.round(4).tolist()} m, fit std {fit_std_m.round(4).tolist()} m")
        assert np.all(error_m <= 3 * fit_std_m), (error_m, fit_std_m)
        assert fitted["fit"]["lines"] == 3 and fitted["fit"]["planes"] == 3
        # the goniometric plot holds every measured direction; the light is marked on the photo
        svg = tab.page.locator("#results-polar svg")
        assert int(svg.get_attribute("data-samples")) == len(fitted["samples"])
        tab.page.wait_for_selector("#results-light[data-light-pixel]", timeout=30_000)
        tab.page.wait_for_selector("#annotations li[data-kind=line]:has-text('residual')")
        light_pixel = json.loads(tab.page.get_attribute("#results-light", "data-light-pixel"))
        assert np.allclose(light_pixel, project(fitted["position"]), atol=1e-6)
        residuals = fitted["fit"]["residuals_m"]["lines"]
        first_line = tab.page.locator("#annotations li[data-kind=line]").first.inner_text()
        assert f"residual {abs(residuals[0]) * 1000:.1f} mm" in first_line.replace("-", "")
        # the results fill in one after another: wait for the re-render check's line
        tab.page.wait_for_selector("#results-check:has-text('relative error')", timeout=30_000)
        tab.page.wait_for_selector("#results-rerender:not([hidden])")
        assert tab.page.evaluate("document.getElementById('results-rerender').naturalWidth") == 320
        shot(tab, "e2e-2-results")

        # drag a sphere onto the floor, then across it
        tab.page.select_option("#place-mesh", "sphere")
        start = (FLOOR_START[0] - 30, FLOOR_START[1] - 5)
        drag(tab, start, FLOOR_START)
        first_id, first_png = shown_render(tab, FLOOR_START)
        shot(tab, "e2e-3-placed")
        drag(tab, FLOOR_START, FLOOR_END)
        second_id, second_png = shown_render(tab, FLOOR_END)
        shot(tab, "e2e-4-dragged")
        assert second_id != first_id

        for render_id, png, pixel in (
            (first_id, first_png, FLOOR_START),
            (second_id, second_png, FLOOR_END),
        ):
            render = client.get(f"/v1/jobs/{job_id}/renders/{render_id}").json()
            assert render["state"] == "succeeded"
            on = render["placement"]["objects"][0]["place"]["on"]
            assert on["view"] == "view0"
            assert np.max(np.abs(np.subtract(on["pixel"], pixel))) < 0.5
            api_png = client.get(f"/v1/jobs/{job_id}/renders/{render_id}/image").content
            assert png == api_png  # the page shows exactly the API's render

        superseded_check(tab, real_server, job_id)

        moved = red_centroid(second_png) - red_centroid(first_png)
        dragged = np.subtract(FLOOR_END, FLOOR_START)
        print(f"object moved {moved.round(2).tolist()} px for a drag of {dragged.tolist()} px")
        assert np.linalg.norm(moved - dragged) <= 0.35 * np.linalg.norm(dragged), (moved, dragged)
        # it sits on the floor at the pointer: its pixels are just above the contact point
        near = red_centroid(second_png) - np.asarray(FLOOR_END)
        assert abs(near[0]) < 8 and -30 < near[1] < 0, near
        assert tab.console_errors == []
    finally:
        tab.close()
