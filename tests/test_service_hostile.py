"""Hostile and broken input against a live server with small limits (issue 7): every case
must be a 4xx whose message names the problem, never a 5xx; afterwards the server is
healthy, no job was created by any of them, nothing is left in its incoming folder, and its
log holds no traceback. ``CASES`` is the table the README counts."""

# ruff: noqa: E501  (the CASES table keeps one case per line)
from __future__ import annotations

import hashlib
import io
import json
import re
import sqlite3
import stat
import struct
import tarfile
import tempfile
import uuid
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from relight.service.webhooks import WebhookUrlError, check_url
from tests.test_engine import write_toy_bundle
from tests.test_service_harness import Server, submit, toy_zip, wait_job, wait_render, zip_dir

pytestmark = pytest.mark.timeout(300)

LIMITS = {
    "RELIGHT_LIMIT_MAX_UPLOAD_BYTES": "2000000",
    "RELIGHT_LIMIT_MAX_PART_BYTES": "100000",
    "RELIGHT_LIMIT_MAX_JSON_BYTES": "20000",
    "RELIGHT_LIMIT_MAX_JSON_DEPTH": "16",
    "RELIGHT_LIMIT_MAX_UNPACKED_BYTES": "1500000",
    "RELIGHT_LIMIT_MAX_ZIP_ENTRIES": "50",
    "RELIGHT_LIMIT_MAX_BUNDLE_FILES": "30",
    "RELIGHT_LIMIT_MAX_COMPRESSION_RATIO": "50",
    "RELIGHT_LIMIT_MAX_IMAGE_PIXELS": "1000000",
    "RELIGHT_LIMIT_MAX_MESH_BYTES": "200000",
    "RELIGHT_LIMIT_MAX_MESH_ELEMENTS": "5000",
    "RELIGHT_LIMIT_MAX_RENDER_OBJECTS": "4",
    "RELIGHT_LIMIT_MAX_CHUNKED_UPLOAD_BYTES": "3000000",
}


@dataclass(frozen=True)
class Case:
    id: str
    category: str
    send: Callable[[httpx.Client, dict], httpx.Response]
    status: int
    text: str
    """A substring of the error's detail or problems that names the problem."""


# ---- building bad bundles ---------------------------------------------------------------
def bundle_with(change: Callable[[Path], None]) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        root = write_toy_bundle(Path(tmp) / "b")
        change(root)
        return zip_dir(root)


def manifest_edit(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def change(root: Path) -> None:
        manifest = json.loads((root / "scene.json").read_text())
        edit(manifest)
        (root / "scene.json").write_text(json.dumps(manifest))

    return change


def write(rel: str, data: bytes | str) -> Callable[[Path], None]:
    def change(root: Path) -> None:
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data.encode() if isinstance(data, str) else data)

    return change


def raw_zip(entries: list[tuple[str | zipfile.ZipInfo, bytes]], base: bool = True) -> bytes:
    """A zip of the toy bundle (if ``base``) plus raw entries."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        if base:
            with zipfile.ZipFile(io.BytesIO(toy_zip())) as toy:
                for info in toy.infolist():
                    zf.writestr(info.filename, toy.read(info))
        for name, data in entries:
            zf.writestr(name, data)
    return buf.getvalue()


def symlink_entry() -> zipfile.ZipInfo:
    info = zipfile.ZipInfo("photos/link.exr")
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return info


def patched_zip(patch: Callable[[bytearray], None]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        with zipfile.ZipFile(io.BytesIO(toy_zip())) as toy:
            for info in toy.infolist():
                zf.writestr(info.filename, toy.read(info))
    data = bytearray(buf.getvalue())
    patch(data)
    return bytes(data)


def flip_scene_json_byte(data: bytearray) -> None:
    at = data.index(b'"format"')
    data[at + 2] ^= 0x20  # stored bytes no longer match the CRC


def unknown_method(data: bytearray) -> None:
    for signature, offset in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):
        start = 0
        while (at := data.find(signature, start)) >= 0:
            data[at + offset : at + offset + 2] = struct.pack("<H", 99)
            start = at + 4


def tar_with(member: tarfile.TarInfo, data: bytes = b"") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        with tempfile.TemporaryDirectory() as tmp:
            root = write_toy_bundle(Path(tmp) / "b")
            for path in sorted(root.rglob("*")):
                tf.add(path, path.relative_to(root).as_posix(), recursive=False)
        tf.addfile(member, io.BytesIO(data) if data else None)
    return buf.getvalue()


def tar_member(name: str, kind: bytes = tarfile.REGTYPE, size: int = 0, link: str = ""):
    info = tarfile.TarInfo(name)
    info.type, info.size, info.linkname = kind, size, link
    return info


def png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", zlib.crc32(chunk[4:]))


def exr_header(width: int, height: int) -> bytes:
    box = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    return (
        b"\x76\x2f\x31\x01"
        + struct.pack("<I", 2)
        + b"dataWindow\0box2i\0"
        + struct.pack("<i", 16)
        + box
        + b"\0"
    )


def jpeg_header(width: int, height: int) -> bytes:
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\0\x01\x01\0\0\x01\0\x01\0\0"
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


def tiff_header(width: int, height: int) -> bytes:
    entries = struct.pack("<HHII", 256, 4, 1, width) + struct.pack("<HHII", 257, 4, 1, height)
    return b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 2) + entries + b"\0\0\0\0"


def glb(uri: str) -> bytes:
    doc = json.dumps({"asset": {"version": "2.0"}, "buffers": [{"uri": uri, "byteLength": 4}]})
    body = doc.encode() + b" " * (-len(doc) % 4)
    chunk = struct.pack("<II", len(body), 0x4E4F534A) + body
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunk)) + chunk


def nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def job_case(bundle: bytes | Callable[[], bytes], **kwargs) -> Callable:
    def send(client: httpx.Client, ctx: dict) -> httpx.Response:
        data = bundle() if callable(bundle) else bundle
        return submit(client, data, **kwargs)

    return send


def form_case(files: dict | list, data: dict | None = None) -> Callable:
    def send(client: httpx.Client, ctx: dict) -> httpx.Response:
        return client.post("/v1/jobs", files=files, data=data or {})

    return send


def render_case(body: dict | None = None, **kwargs) -> Callable:
    def send(client: httpx.Client, ctx: dict) -> httpx.Response:
        url = f"/v1/jobs/{ctx['job']}/renders"
        return (
            client.post(url, json=body, **kwargs)
            if body is not None
            else client.post(url, **kwargs)
        )

    return send


def placement(**changes) -> dict:
    obj = {"name": "cube", "mesh": "objects/cube.obj", "albedo": [0.5, 0.5, 0.5]}
    obj.update(changes.pop("obj", {}))
    return {"view": "view0", "objects": [obj], **changes}


def upload_case(steps: Callable[[httpx.Client], httpx.Response]) -> Callable:
    return lambda client, ctx: steps(client)


def init_upload(client: httpx.Client, data: bytes, sha: str | None = None) -> str:
    body = {
        "filename": "b.zip",
        "size": len(data),
        "sha256": sha or hashlib.sha256(data).hexdigest(),
    }
    response = client.post("/v1/uploads", json=body)
    assert response.status_code == 201, response.text
    return response.json()["id"]


def put(client, upload_id, data, offset=0, sha=None):
    return client.put(
        f"/v1/uploads/{upload_id}/parts",
        params={"offset": offset},
        content=data,
        headers={
            "X-Part-SHA256": sha or hashlib.sha256(data).hexdigest(),
            "Content-Type": "application/octet-stream",
        },
    )


def _upload_gap(client):
    data = toy_zip()
    return put(client, init_upload(client, data), data[10:], offset=10)


def _upload_bad_part_sha(client):
    data = toy_zip()
    return put(client, init_upload(client, data), data, sha="0" * 64)


def _upload_beyond_size(client):
    data = toy_zip()
    return put(client, init_upload(client, data), data + b"extra")


def _upload_conflict(client):
    data = toy_zip()
    upload_id = init_upload(client, data)
    assert put(client, upload_id, data[:100]).status_code == 200
    return put(client, upload_id, b"X" * 50, offset=20)


def _commit_incomplete(client):
    data = toy_zip()
    upload_id = init_upload(client, data)
    put(client, upload_id, data[:100])
    return client.post(f"/v1/uploads/{upload_id}/commit", json={})


def _commit_wrong_sha(client):
    data = toy_zip()
    upload_id = init_upload(client, data, sha="a" * 64)
    put(client, upload_id, data)
    return client.post(f"/v1/uploads/{upload_id}/commit", json={})


def _commit_bad_bundle(client):
    data = b"this is not an archive at all" * 10
    upload_id = init_upload(client, data)
    put(client, upload_id, data)
    return client.post(f"/v1/uploads/{upload_id}/commit", json={})


def _chunked_body(client):
    def body():
        yield b'--x\r\nContent-Disposition: form-data; name="bundle"; filename="b.zip"\r\n\r\n'
        for _ in range(30):
            yield b"\0" * 100_000

    return client.post(
        "/v1/jobs", content=body(), headers={"Content-Type": "multipart/form-data; boundary=x"}
    )


def _deep_restart(client):
    return client.post(
        f"/v1/jobs/{uuid.uuid4()}/restart",
        content=f'{{"params": {nested(40)}}}',
        headers={"Content-Type": "application/json"},
    )


def _chunked_render_json(client, ctx):
    def body():
        yield b'{"view": "view0", "objects": [], "pad": "'
        for _ in range(30):
            yield b"x" * 1000

    return client.post(
        f"/v1/jobs/{ctx['job']}/renders",
        content=body(),
        headers={"Content-Type": "application/json"},
    )


def sized_photo(root: Path) -> None:
    """The toy bundle with a 64 x 48 EXR header as its photograph (toy stages never decode it)."""
    (root / "photos" / "view0.exr").write_bytes(exr_header(64, 48))


def placed(on) -> dict:
    return placement(obj={"place": {"on": on}})


def manifest_render_place(on) -> Callable[[Path], None]:
    def change(root: Path) -> None:
        sized_photo(root)
        manifest_edit(lambda m: m.update(render=placed(on)))(root)

    return change


def artifact(path: str, method: str = "GET", **headers) -> Callable:
    def send(client: httpx.Client, ctx: dict) -> httpx.Response:
        url = path.format(**ctx)
        return client.request(method, url, headers=headers)

    return send


OBJ_ESCAPE = "mtllib ../../../../etc/passwd\nv 0 0 0\nf 1 1 1\n"
# One case per line: id, category, request, expected status, text the message must name.
# fmt: off
CASES = [
    # the archive
    Case("not-an-archive", "archive", job_case(b"hello" * 100), 422, "not a .zip or .tar"),
    Case("gzip-tar", "archive", job_case(b"\x1f\x8b\x08" + b"\0" * 100), 422, "compressed tar"),
    Case("truncated-zip", "archive", job_case(lambda: toy_zip()[:300]), 422, "zip"),
    Case("crc-mismatch", "archive", job_case(lambda: patched_zip(flip_scene_json_byte)), 422, "CRC"),
    Case("unknown-method", "archive", job_case(lambda: patched_zip(unknown_method)), 422, "unreadable"),
    Case("dotdot-entry", "archive", job_case(lambda: raw_zip([("../evil.txt", b"x")])), 422, "'..'"),
    Case("absolute-entry", "archive", job_case(lambda: raw_zip([("/etc/evil", b"x")])), 422, "absolute"),
    Case("drive-entry", "archive", job_case(lambda: raw_zip([("C:/evil", b"x")])), 422, "absolute"),
    Case("symlink-entry", "archive", job_case(lambda: raw_zip([(symlink_entry(), b"/etc/passwd")])), 422, "links"),
    Case("zip-bomb", "archive", job_case(lambda: raw_zip([("bomb.bin", b"\0" * 1_000_000)])), 422, "zip bomb"),
    Case("unpacked-too-big", "archive", job_case(lambda: raw_zip([("big.bin", bytes(range(256)) * 7000)])), 422, "limit 1500000"),
    Case("too-many-entries", "archive", job_case(lambda: raw_zip([(f"d{i}/", b"") for i in range(60)])), 422, "the limit is 50"),
    Case("too-many-files", "archive", job_case(lambda: raw_zip([(f"f{i}.txt", b"x") for i in range(30)])), 422, "the limit is 30"),
    Case("empty-zip", "archive", job_case(lambda: raw_zip([], base=False)), 422, "scene.json"),
    Case("tar-symlink", "archive", job_case(lambda: tar_with(tar_member("evil", tarfile.SYMTYPE, link="/etc/passwd"))), 422, "regular files"),
    Case("tar-dotdot", "archive", job_case(lambda: tar_with(tar_member("../x", size=1), b"x")), 422, "'..'"),
    Case("tar-device", "archive", job_case(lambda: tar_with(tar_member("dev", tarfile.CHRTYPE))), 422, "regular files"),
    # the manifest
    Case("manifest-not-json", "manifest", job_case(lambda: bundle_with(write("scene.json", "{nope"))), 422, "invalid JSON"),
    Case("manifest-not-utf8", "manifest", job_case(lambda: bundle_with(write("scene.json", b"\xff\xfe{}"))), 422, "UTF-8"),
    Case("manifest-deep", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m.update(extra=json.loads(nested(40)))))), 422, "nested deeper"),
    Case("manifest-unknown-key", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m.update(colour=1)))), 422, "unknown key"),
    Case("manifest-missing-file", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m.update(geometry="geometry/none.obj")))), 422, "not found in the bundle"),
    Case("manifest-dotdot-path", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m["views"][0].update(hdr="../../etc/passwd")))), 422, "escapes the bundle"),
    Case("manifest-absolute-path", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m["views"][0].update(hdr="/etc/passwd")))), 422, "absolute"),
    Case("manifest-nan", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m["light"].update(position=[float("nan"), 0, 1])))), 422, "light.position[0]"),
    Case("manifest-infinity", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m["light"].update(position=[0, float("inf"), 1])))), 422, "finite number"),
    Case("manifest-1e308", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m["light"].update(position=[1e308, 0, 1])))), 422, "light.position[0]"),
    Case("manifest-place-outside-image", "manifest", job_case(lambda: bundle_with(manifest_render_place({"view": "view0", "pixel": [500, 10]}))), 422, "outside the 64x48 image of view 'view0'"),
    Case("manifest-missing-key", "manifest", job_case(lambda: bundle_with(manifest_edit(lambda m: m.pop("known_reflectance")))), 422, "known_reflectance"),
    # images: sizes from headers, before any decoder runs
    Case("png-bomb", "image", job_case(lambda: bundle_with(write("photos/a.png", png_header(100_000, 100_000)))), 422, "decompression bomb"),
    Case("exr-bomb", "image", job_case(lambda: bundle_with(write("photos/view0.exr", exr_header(50_000, 50_000)))), 422, "decompression bomb"),
    Case("jpeg-bomb", "image", job_case(lambda: bundle_with(write("photos/a.jpg", jpeg_header(60_000, 60_000)))), 422, "decompression bomb"),
    Case("tiff-bomb", "image", job_case(lambda: bundle_with(write("photos/a.tif", tiff_header(40_000, 40_000)))), 422, "decompression bomb"),
    Case("hdr-bomb", "image", job_case(lambda: bundle_with(write("photos/a.hdr", "#?RADIANCE\n\n-Y 90000 +X 90000\n"))), 422, "decompression bomb"),
    Case("png-truncated", "image", job_case(lambda: bundle_with(write("photos/a.png", b"\x89PNG\r\n\x1a\n\0\0"))), 422, "PNG"),
    Case("exr-zero-size", "image", job_case(lambda: bundle_with(write("photos/view0.exr", exr_header(0, 10)))), 422, "0x10"),
    # meshes
    Case("obj-mtllib-dotdot", "mesh", job_case(lambda: bundle_with(write("geometry/scene.obj", "g floor\n" + OBJ_ESCAPE))), 422, "mtllib"),
    Case("obj-mtllib-absolute", "mesh", job_case(lambda: bundle_with(write("geometry/scene.obj", "g floor\nmtllib /etc/x.mtl\n"))), 422, "absolute"),
    Case("mtl-map-dotdot", "mesh", job_case(lambda: bundle_with(write("geometry/scene.mtl", "newmtl a\nmap_Kd ../../../x.png\n"))), 422, "map_Kd"),
    Case("gltf-uri-dotdot", "mesh", job_case(lambda: bundle_with(write("objects/a.gltf", json.dumps({"buffers": [{"uri": "../../../x.bin"}]})))), 422, "leaves the bundle"),
    Case("gltf-uri-http", "mesh", job_case(lambda: bundle_with(write("objects/a.gltf", json.dumps({"images": [{"uri": "http://169.254.169.254/x"}]})))), 422, "URL"),
    Case("gltf-uri-file", "mesh", job_case(lambda: bundle_with(write("objects/a.gltf", json.dumps({"buffers": [{"uri": "file:///etc/passwd"}]})))), 422, "URL"),
    Case("glb-uri-dotdot", "mesh", job_case(lambda: bundle_with(write("objects/a.glb", glb("%2e%2e/%2e%2e/%2e%2e/x.bin")))), 422, "leaves the bundle"),
    Case("mesh-too-big", "mesh", job_case(lambda: bundle_with(write("objects/big.obj", "".join(f"# {uuid.uuid4().hex}\n" for _ in range(6000))))), 422, "mesh larger"),
    Case("obj-too-many-elements", "mesh", job_case(lambda: bundle_with(write("objects/many.obj", "".join(f"v {i} {i * 7 % 13} {i * 3}\n" for i in range(6000))))), 422, "vertices+faces"),
    Case("ply-too-many-elements", "mesh", job_case(lambda: bundle_with(write("objects/a.ply", "ply\nformat ascii 1.0\nelement vertex 99999999\nend_header\n"))), 422, "elements"),
    # the request
    Case("upload-too-large", "request", job_case(b"\0" * 2_100_000), 413, "limit of 2000000"),
    Case("upload-chunked-too-large", "request", lambda c, ctx: _chunked_body(c), 413, "limit of 2000000"),
    Case("json-too-deep", "request", lambda c, ctx: _deep_restart(c), 400, "nested deeper"),
    Case("json-too-large", "request", lambda c, ctx: c.post(f"/v1/jobs/{uuid.uuid4()}/restart", json={"set": ["a.b=" + "x" * 30_000]}), 413, "limit of 20000"),
    Case("params-too-deep", "request", job_case(toy_zip, params=json.loads(nested(30))), 400, "nested deeper"),
    Case("params-not-json", "request", form_case({"bundle": ("b.zip", b"x")}, {"params": "{oops"}), 422, "invalid JSON"),
    Case("params-unknown-stage", "request", job_case(toy_zip, params={"warp": {"x": 1}}), 422, "unknown stage"),
    Case("params-infinity", "request", job_case(toy_zip, set="toy_c.seconds=inf"), 422, "finite number"),
    Case("params-out-of-range", "request", job_case(toy_zip, params={"toy_c": {"megabytes": -1}}), 422, "megabytes"),
    Case("set-malformed", "request", form_case({"bundle": ("b.zip", b"x")}, {"set": "nonsense"}), 422, "STAGE.PARAM=VALUE"),
    Case("two-files", "request", form_case([("bundle", ("a.zip", b"x")), ("bundle", ("b.zip", b"y"))]), 400, "files"),
    Case("no-bundle-field", "request", form_case({"other": ("a.zip", b"x")}), 422, "bundle"),
    Case("bad-multipart", "request", lambda c, ctx: c.post("/v1/jobs", content=b"--x\r\nno headers", headers={"Content-Type": "multipart/form-data; boundary=x"}), 400, ""),
    Case("bad-idempotency-key", "request", lambda c, ctx: c.post("/v1/jobs", headers={"Idempotency-Key": "a b"}, files={"bundle": ("b.zip", b"x")}), 422, "Idempotency-Key"),
    Case("webhook-not-http", "request", job_case(toy_zip, webhook_url="file:///etc/passwd", webhook_secret="s" * 20), 422, "http(s)"),
    Case("webhook-without-secret", "request", job_case(toy_zip, webhook_url="http://127.0.0.1:9/x"), 422, "webhook_secret"),
    Case("webhook-credentials", "request", job_case(toy_zip, webhook_url="http://u:p@example.com/", webhook_secret="s" * 20), 422, "credentials"),
    Case("job-id-path-escape", "request", lambda c, ctx: c.get("/v1/jobs/..%2f..%2fetc%2fpasswd"), 404, "Not Found"),
    Case("job-id-garbage", "request", lambda c, ctx: c.get("/v1/jobs/not-a-uuid"), 422, "job_id"),
    Case("job-id-unknown", "request", lambda c, ctx: c.get(f"/v1/jobs/{uuid.uuid4()}"), 404, "job not found"),
    Case("no-api-key", "auth", lambda c, ctx: httpx.get(f"{ctx['url']}/v1/jobs"), 401, "X-API-Key"),
    Case("wrong-api-key", "auth", lambda c, ctx: httpx.get(f"{ctx['url']}/v1/jobs", headers={"X-API-Key": "rlk_000000000000_" + "A" * 43}), 401, "invalid"),
    Case("huge-api-key", "auth", lambda c, ctx: httpx.get(f"{ctx['url']}/v1/jobs", headers={"X-API-Key": "k" * 8000}), 401, "invalid"),
    Case("other-tenant-job", "auth", lambda c, ctx: ctx["bob"].get(f"/v1/jobs/{ctx['job']}"), 404, "job not found"),
    # downloads
    Case("artifact-traversal", "download", lambda c, ctx: c.get(f"/v1/jobs/{ctx['job']}/artifacts/..%2f..%2f..%2fetc%2fpasswd"), 404, "not found"),
    Case("range-garbage-ignored", "download", artifact("/v1/jobs/{job}/artifacts/report.json", Range="bytes=zz"), 200, "application/json"),
    Case("range-reversed-ignored", "download", artifact("/v1/jobs/{job}/artifacts/report.json", Range="bytes=5-2"), 200, "application/json"),
    Case("range-not-bytes-ignored", "download", artifact("/v1/jobs/{job}/artifacts/report.json", Range="lines=1-2"), 200, "application/json"),
    Case("range-beyond", "download", artifact("/v1/jobs/{job}/artifacts/report.json", Range="bytes=99999999-"), 416, "Range"),
    Case("range-too-many", "download", artifact("/v1/jobs/{job}/artifacts/report.json", Range="bytes=" + ",".join(f"{i}-{i}" for i in range(150))), 416, "Range"),
    Case("head-artifact", "download", artifact("/v1/jobs/{job}/artifacts/report.json", "HEAD"), 200, "application/json"),
    Case("head-render-image", "download", artifact("/v1/jobs/{job}/renders/{render}/image", "HEAD"), 404, ""),
    Case("failed-render-image", "download", artifact("/v1/jobs/{job}/renders/{failed_render}/image"), 409, "render failed"),
    # renders
    Case("render-bad-albedo", "render", render_case(placement(obj={"albedo": [2, 0, 0]})), 422, "albedo"),
    Case("render-too-many-objects", "render", render_case({"view": "view0", "objects": [dict(placement()["objects"][0], name=f"o{i}") for i in range(5)]}), 422, "limit 4"),
    Case("render-mesh-missing", "render", render_case(placement(obj={"mesh": "objects/none.obj"})), 422, "neither sent"),
    Case("render-mesh-dotdot", "render", render_case(placement(obj={"mesh": "../../scene.json"})), 422, "escapes"),
    Case("render-unknown-view", "render", render_case(placement(view="nope")), 422, "unknown view"),
    Case("render-mesh-mtllib", "render", render_case(data={"placement": json.dumps(placement(obj={"mesh": "x.obj"}))}, files={"meshes": ("x.obj", OBJ_ESCAPE.encode())}), 422, "mtllib"),
    Case("render-too-deep", "render", render_case(content=nested(40), headers={"Content-Type": "application/json"}), 400, "nested deeper"),
    Case("render-wrong-type", "render", render_case(content=b"x", headers={"Content-Type": "text/plain"}), 415, "application/json"),
    Case("render-no-placement", "render", render_case(data={"other": "x"}, files={"meshes": ("x.obj", b"v 0 0 0")}), 422, "placement"),
    Case("render-json-over-json-limit", "render", render_case(dict(placement(), pad="x" * 30_000)), 413, "limit of 20000"),
    Case("render-json-chunked-over-limit", "render", _chunked_render_json, 413, "limit of 20000"),
    Case("render-nan", "render", render_case(content=json.dumps(placed([0.5, float("nan"), 0.0])), headers={"Content-Type": "application/json"}), 422, "render.objects.0.place.on"),
    Case("render-infinity-transform", "render", render_case(content=json.dumps(placement(obj={"transform": [[1, 0, 0, float("inf")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]})), headers={"Content-Type": "application/json"}), 422, "finite number"),
    Case("render-1e308", "render", render_case(placement(obj={"place": {"on": [1e308, 0, 0]}})), 422, "less than or equal to 1000000"),
    Case("render-offset-1e308", "render", render_case(placement(obj={"place": {"on": [0, 0, 0], "offset_m": 1e308}})), 422, "offset_m"),
    Case("render-place-outside-image", "render", lambda c, ctx: c.post(f"/v1/jobs/{ctx['sized']}/renders", json=placed({"view": "view0", "pixel": [10, 49]})), 422, "render.objects[0].place.on.pixel"),
    Case("render-place-unknown-view", "render", lambda c, ctx: c.post(f"/v1/jobs/{ctx['sized']}/renders", json=placed({"view": "nope", "pixel": [1, 1]})), 422, "unknown view 'nope'"),
    Case("render-failed-job", "render", lambda c, ctx: c.post(f"/v1/jobs/{ctx['failed']}/renders", json=placement()), 409, "failed"),
    # resumable uploads
    Case("upload-gap", "upload", upload_case(_upload_gap), 409, "gap"),
    Case("upload-part-sha", "upload", upload_case(_upload_bad_part_sha), 422, "hash to"),
    Case("upload-beyond-size", "upload", upload_case(_upload_beyond_size), 422, "beyond the declared size"),
    Case("upload-conflict", "upload", upload_case(_upload_conflict), 409, "differ"),
    Case("upload-commit-incomplete", "upload", upload_case(_commit_incomplete), 409, "incomplete"),
    Case("upload-commit-wrong-sha", "upload", upload_case(_commit_wrong_sha), 422, "SHA-256"),
    Case("upload-commit-bad-bundle", "upload", upload_case(_commit_bad_bundle), 422, "not a .zip"),
    Case("upload-declared-too-big", "upload", lambda c, ctx: c.post("/v1/uploads", json={"filename": "b.zip", "size": 10**9, "sha256": "a" * 64}), 413, "limit"),
    Case("upload-bad-sha-format", "upload", lambda c, ctx: c.post("/v1/uploads", json={"filename": "b.zip", "size": 10, "sha256": "xyz"}), 422, "sha256"),
    Case("upload-part-too-big", "upload", lambda c, ctx: put(c, init_upload(c, b"x" * 200_000), b"x" * 150_000), 413, "limit of 100000"),
]
# fmt: on


@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory):
    server = Server(tmp_path_factory.mktemp("hostile") / "data", env=LIMITS).start()
    client = server.client()
    ok = submit(client, toy_zip())
    assert ok.status_code == 202, ok.text
    job = wait_job(client, ok.json()["id"])
    assert job["state"] == "succeeded", job
    failed = submit(client, toy_zip(views=2), {"toy_crash": {"crash": True}})
    sized = submit(client, bundle_with(sized_photo))
    assert sized.status_code == 202, sized.text
    renders = [client.post(f"/v1/jobs/{job['id']}/renders", json=placement()) for _ in range(2)]
    for created in renders:
        assert created.status_code == 202, created.text
        wait_render(client, job["id"], created.json()["id"])
    failed_render = renders[1].json()["id"]
    with sqlite3.connect(server.data / "relight.db") as db:  # a render that failed
        db.execute("UPDATE renders SET state = 'failed' WHERE id = ?", (failed_render,))
    ctx = {
        "url": server.url,
        "job": job["id"],
        "render": renders[0].json()["id"],
        "failed_render": failed_render,
        "failed": wait_job(client, failed.json()["id"])["id"],
        "sized": wait_job(client, sized.json()["id"])["id"],
        "bob": server.client("bob"),
        "jobs_before": client.get("/v1/jobs").json()["count"],
    }
    try:
        yield server, client, ctx
    finally:
        server.stop()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input_is_a_4xx_naming_the_problem(hostile_server, case):
    _, client, ctx = hostile_server
    response = case.send(client, ctx)
    assert response.status_code == case.status, (response.status_code, response.text)
    if case.status < 300:  # answered (a Range ignored, a HEAD): the whole file, or its headers
        assert case.text in response.headers["content-type"], response.headers
        assert "content-range" not in response.headers, response.headers
        size = int(response.headers["content-length"])
        assert size > 0 and len(response.content) == (0 if case.id.startswith("head") else size)
        return
    if response.request.method == "HEAD":
        assert response.content == b""
        return
    body = response.json()
    assert set(body) == {"detail", "problems"}, body
    message = (
        body["detail"] + " " + " ".join(f"{p['where']} {p['message']}" for p in body["problems"])
    )
    assert case.text in message, message


def test_after_the_hostile_inputs_nothing_was_created_or_left_behind(hostile_server):
    server, client, ctx = hostile_server
    assert client.get("/healthz").status_code == 200
    assert client.get("/v1/jobs").json()["count"] == ctx["jobs_before"]
    incoming = server.data / "incoming"
    assert [p.name for p in incoming.iterdir()] == []
    assert "Traceback" not in server.log_text(), server.log_text()
    assert not re.search(r'"status": 5\d\d|Exception in ASGI', server.log_text())  # no 5xx


@pytest.mark.parametrize(
    "url",
    [
        "http://127.0.0.1/hook",
        "http://localhost:8080/hook",
        "http://10.1.2.3/hook",
        "http://169.254.169.254/latest/meta-data",
        "http://[::1]/hook",
        "ftp://example.com/hook",
    ],
)
def test_webhook_urls_to_private_addresses_are_refused_by_default(url):
    with pytest.raises(WebhookUrlError):
        check_url(url, allow_private=False)
