"""Annotating the demo room's photo in a real headless Chromium (issue 14, part 3).

The light annotations are taken out of examples/demo-room/bundle/scene.json and put back by
clicking on the photo: each shadow corner at the bundle's ``shadow_pixel``, each casting
corner at the pixel where the bundle's camera sees that world vertex (projected here with the
COLMAP model, independently of the app). The test zooms in with the mouse wheel before each
click, as a user would for sub-pixel placement, reads back the ``scene.json`` inside the zip
the browser uploaded (reassembled from the parts it PUT), and checks each point to 0.1 px.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests import test_service_harness as harness
from tests.test_webapp import Page, browser, enter_key, page, server, shot  # noqa: F401 (fixtures)

DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo-room" / "bundle"
TOLERANCE_PX = 0.1


def project(world: list[float]) -> list[float]:
    """The pixel (bundle convention) where the demo camera sees a world point."""
    cam = (DEMO / "cameras" / "cameras.txt").read_text().split("\n")
    intr = [line for line in cam if line and not line.startswith("#")][0].split()
    fx, fy, cx, cy = map(float, intr[4:8])
    img = (DEMO / "cameras" / "images.txt").read_text().split("\n")
    pose = [line for line in img if line and not line.startswith("#")][0].split()
    w, x, y, z = map(float, pose[1:5])
    t = np.array(list(map(float, pose[5:8])))
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    p = r @ np.asarray(world, float) + t
    return [fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy]


def demo_without_light_annotations(tmp: Path) -> tuple[Path, dict[str, Any]]:
    """A copy of the demo bundle whose scene.json has no shadow lines or planes."""
    root = tmp / "demo-room"
    shutil.copytree(DEMO, root)
    manifest = json.loads((root / "scene.json").read_text())
    original = json.loads(json.dumps(manifest["light"]))
    manifest["light"]["shadow_lines"] = []
    manifest["light"]["shadow_planes"] = []
    (root / "scene.json").write_text(json.dumps(manifest, indent=2))
    return root, original


def click_photo(tab: Page, point: list[float], zoom_steps: int = 9) -> None:
    """Zoom in on ``point`` with the wheel, click it, zoom back out (the Fit button)."""
    p = tab.page
    p.locator("#photo").scroll_into_view_if_needed()
    box = p.locator("#photo").bounding_box()
    x, y = p.evaluate("pt => window.relightApp.annotator().toCanvas(pt)", point)
    p.mouse.move(box["x"] + x, box["y"] + y)
    for _ in range(zoom_steps):
        p.mouse.wheel(0, -100)
    if zoom_steps:
        p.wait_for_function("window.relightApp.annotator().zoom > 6")
    x, y = p.evaluate("pt => window.relightApp.annotator().toCanvas(pt)", point)
    p.mouse.click(box["x"] + x, box["y"] + y)
    p.click("#zoom-fit")


def capture_upload(tab: Page) -> dict[int, bytes]:
    parts: dict[int, bytes] = {}

    def keep(route: Any) -> None:
        parts[int(route.request.url.split("offset=")[1])] = route.request.post_data_buffer
        route.continue_()

    tab.page.route("**/v1/uploads/*/parts*", keep)
    return parts


def uploaded_manifest(parts: dict[int, bytes]) -> dict[str, Any]:
    data = b"".join(parts[k] for k in sorted(parts))
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return json.loads(zf.read("scene.json"))


def annotate_light(tab: Page, light: dict[str, Any]) -> None:
    """Click every shadow line and plane of ``light`` (the bundle's) on the photo."""
    tab.page.check("input[name=tool][value=line]")
    for line in light["shadow_lines"]:
        click_photo(tab, line["shadow_pixel"])
        click_photo(tab, project(line["vertex"]))
    tab.page.check("input[name=tool][value=plane]")
    for plane in light["shadow_planes"]:
        for pixel in plane["shadow_pixels"]:
            click_photo(tab, pixel)
        for vertex in plane["edge"]:
            click_photo(tab, project(vertex))


def close_to(got: list[float], want: list[float]) -> bool:
    return float(np.max(np.abs(np.subtract(got, want)))) <= TOLERANCE_PX


def test_clicks_become_the_manifest(page: Page, server: harness.Server, tmp_path: Path):  # noqa: F811
    folder, light = demo_without_light_annotations(tmp_path)
    enter_key(page)
    page.page.set_input_files("#pick-folder", str(folder))
    page.page.wait_for_selector("#annotate-photo:has-text('320×240')")
    annotate_light(page, light)
    # the known reflectance as a polygon, closed from the keyboard, and the scale
    page.page.check("input[name=tool][value=polygon]")
    corners = [[20.25, 40.5], [60.75, 42.0], [58.5, 120.25], [22.0, 118.0]]
    for corner in corners:
        click_photo(page, corner)
    page.page.fill("#rgb-g", "0.65")
    page.page.focus("#photo")
    page.page.keyboard.press("Enter")
    page.page.fill("#scale-m", "0.6")
    page.page.check("input[name=tool][value=scale]")
    ends = [project([2.3, 2.9, 0.6]), project([2.9, 2.9, 0.6])]
    for end in ends:
        click_photo(page, end)
    assert page.page.locator("#annotations li").count() == 3 + 3 + 1 + 1
    shot(page, "4-annotate")
    parts = capture_upload(page)
    page.page.click("#upload-start")
    page.page.wait_for_selector("#job-state:text-is('succeeded')", timeout=60_000)
    sent = uploaded_manifest(parts)

    assert "position" not in sent["light"]
    assert sent["light"]["extent"] == light["extent"]  # what was not annotated is kept
    assert len(sent["light"]["shadow_lines"]) == len(light["shadow_lines"])
    for got, want in zip(sent["light"]["shadow_lines"], light["shadow_lines"], strict=True):
        assert got["view"] == "view0" and got["vertex"]["view"] == "view0"
        assert close_to(got["shadow_pixel"], want["shadow_pixel"]), (got, want)
        assert close_to(got["vertex"]["pixel"], project(want["vertex"])), (got, want)
    for got, want in zip(sent["light"]["shadow_planes"], light["shadow_planes"], strict=True):
        for g, w in zip(got["shadow_pixels"], want["shadow_pixels"], strict=True):
            assert close_to(g, w), (got, want)
        for g, w in zip(got["edge"], want["edge"], strict=True):
            assert close_to(g["pixel"], project(w)), (got, want)
    known = sent["known_reflectance"]
    assert known["view"] == "view0" and known["rgb"] == [0.7, 0.65, 0.7]
    assert all(close_to(g, w) for g, w in zip(known["pixels"], corners, strict=True))
    assert sent["scale"]["distance_m"] == 0.6
    assert all(close_to(g["pixel"], w) for g, w in zip(sent["scale"]["between"], ends, strict=True))
    assert page.console_errors == []


def test_errors_show_at_the_annotation(page: Page, tmp_path: Path):  # noqa: F811
    folder, light = demo_without_light_annotations(tmp_path)
    enter_key(page)
    page.page.set_input_files("#pick-folder", str(folder))
    page.page.wait_for_selector("#annotate-photo:has-text('320×240')")
    line = light["shadow_lines"][0]
    click_photo(page, line["shadow_pixel"])
    click_photo(page, project(line["vertex"]))
    page.page.check("input[name=tool][value=polygon]")
    for corner in ([20, 40], [60, 42], [58, 120]):
        click_photo(page, corner, zoom_steps=0)
    page.page.fill("#rgb-r", "1.5")  # a reflectance above 1
    page.page.click("#polygon-close")
    page.page.click("#upload-start")
    page.page.wait_for_selector("#annotations li.bad", timeout=30_000)
    polygon = page.page.locator("#annotations li[data-kind=polygon]")
    assert "bad" in polygon.get_attribute("class")
    assert "less than or equal to 1" in polygon.locator(".error").inner_text()
    assert page.page.locator("#annotations li[data-kind=line].bad").count() == 0
    # one line alone cannot fix the light: said at the annotations, not as a bare 422
    assert "too few shadow constraints" in page.page.inner_text("#annotate-error")
    shot(page, "5-annotate-errors")


@pytest.mark.parametrize("width,height", [(1280, 800), (390, 844)])
def test_annotating_by_keyboard_alone_on_a_phone_and_a_laptop(
    browser,  # noqa: F811
    server: harness.Server,  # noqa: F811
    tmp_path: Path,
    width: int,
    height: int,
):
    tab = Page(browser, server, width, height)
    try:
        folder, _ = demo_without_light_annotations(tmp_path)
        enter_key(tab)
        tab.page.set_input_files("#pick-folder", str(folder))
        tab.page.wait_for_selector("#annotate-photo:has-text('320×240')")
        assert tab.page.evaluate("document.documentElement.scrollWidth") <= width
        reached = set()
        tab.page.focus("#annotate-view")
        for _ in range(12):
            tab.page.keyboard.press("Tab")
            focused = "document.activeElement.id || document.activeElement.name"
            reached.add(tab.page.evaluate(focused))
        assert {"tool", "zoom-in", "zoom-out", "zoom-fit", "photo"} <= reached, reached
        tab.page.focus("#photo")
        start = tab.page.evaluate("window.relightApp.annotator().toPhoto(0, 0)")
        tab.page.keyboard.press("Space")  # the keyboard cursor starts at the canvas centre
        for _ in range(3):
            tab.page.keyboard.press("Shift+ArrowRight")
        tab.page.keyboard.press("+")
        tab.page.keyboard.press("Space")
        items = tab.page.evaluate("window.relightApp.annotator().items")
        assert len(items) == 1 and items[0]["kind"] == "line"
        (u0, v0), (u1, v1) = items[0]["points"]
        zoom = tab.page.evaluate("window.relightApp.annotator().zoom")
        assert v1 == pytest.approx(v0, abs=1e-3) and u1 - u0 == pytest.approx(
            30 / (zoom / 1.25), rel=1e-3
        )
        assert u0 > start[0]
        shot(tab, f"annotate-{width}")
    finally:
        tab.close()
