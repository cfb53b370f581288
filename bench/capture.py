"""Benchmark of the capture stages; for now the HDR merge: time of each merge next to its error.

For every real bracket stack in ``../shared/data`` and both methods (Debevec, Robertson) it
times the response calibration and the merge (best of ``REPEATS``) and prints them beside
the errors: the calibration's log residual, the frames' RMS log disagreement, and, where a
reference radiance exists (memorial.hdr, the example room's view0.exr), the log-luminance
correlation and the median relative error up to scale. Run with
``.venv/bin/python bench/capture.py [--json OUT.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relight.capture.hdr_align import detect_registration_border  # noqa: E402
from relight.capture.hdr_brackets import resolve_exposure_times  # noqa: E402
from relight.capture.hdr_response import calibrate_response  # noqa: E402
from relight.capture.radiance_map import merge_hdr  # noqa: E402
from relight.core import imageio  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
REPEATS = 2
LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


def best_of(fn):
    """(fastest wall time of REPEATS calls in seconds, the last result)."""
    best, result = float("inf"), None
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def image_list(folder: Path):
    rows = [
        line.split()
        for line in (folder / "image_list.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    return [folder / r[0] for r in rows], [float(r[1]) for r in rows]


def stacks(data: Path):
    """(name, bracket images, times, ignore mask or None, reference radiance or None)."""
    memorial = data / "hdr_brackets" / "memorial_debevec"
    if memorial.is_dir():
        files, times = image_list(memorial)
        images = [imageio.read_ldr_u8(f) for f in files]
        ignore = np.stack([detect_registration_border(im) for im in images])
        yield "memorial", images, times, ignore, imageio.read_image(memorial / "memorial.hdr")
    taipei = data / "hdr_brackets" / "taipei_ssarcandy"
    if taipei.is_dir():
        files, times = image_list(taipei)
        yield "taipei", [imageio.read_ldr_u8(f) for f in files], times, None, None
    bundle = data / "scenes" / "example-room" / "bundle"
    if (bundle / "scene.json").is_file():
        view = json.loads((bundle / "scene.json").read_text())["views"][0]
        files = [bundle / e["file"] for e in view["exposures"]]
        times = resolve_exposure_times(files, [e.get("exposure_time") for e in view["exposures"]])
        reference = imageio.read_image(bundle / view["hdr"])
        yield "example-room", [imageio.read_ldr_u8(f) for f in files], times, None, reference


def measure(name, images, times, ignore, reference, method) -> dict:
    t_cal, response = best_of(
        lambda: calibrate_response(images, times, method=method, ignore=ignore)
    )
    t_merge, result = best_of(
        lambda: merge_hdr(images, times, response, method=method, ignore=ignore)
    )
    row = {
        "stack": name,
        "method": method,
        "pixels": int(result.valid.size),
        "frames": len(images),
        "calibrate_s": t_cal,
        "merge_s": t_merge,
        "residual_log_rms": response.residual_log_rms,
        "rms_log_std": result.rms_log_std,
        "monotonic": response.monotonic(),
        "saturated_px": result.n_saturated,
        "black_px": result.n_black,
        "log_lum_corr": None,
        "median_rel": None,
    }
    if reference is not None:
        mask = result.valid & ~result.saturated & ~result.black & (reference @ LUMA > 0)
        a = np.log(result.radiance[mask] @ LUMA)
        b = np.log(reference[mask] @ LUMA)
        row["log_lum_corr"] = float(np.corrcoef(a, b)[0, 1])
        row["median_rel"] = float(np.median(np.abs(np.exp(a - b - np.median(a - b)) - 1)))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA, help="the shared test data folder")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"no test data at {args.data}: nothing to benchmark")
        return
    rows = [
        measure(*stack, method)
        for stack in stacks(args.data)
        for method in ("debevec", "robertson")
    ]
    print(f"HDR merge, {os.cpu_count()} cpus, best of {REPEATS}")
    header = (
        f"{'stack':13} {'method':9} {'size':>13} {'calib s':>8} {'merge s':>8} "
        f"{'resid':>6} {'logstd':>6} {'corr':>8} {'rel err':>8} {'sat':>5} {'black':>6}"
    )
    print(header)
    for r in rows:
        corr = f"{r['log_lum_corr']:.5f}" if r["log_lum_corr"] is not None else "-"
        rel = f"{100 * r['median_rel']:.2f}%" if r["median_rel"] is not None else "-"
        size = f"{r['frames']} x {r['pixels'] / 1e6:.2f} MP"
        print(
            f"{r['stack']:13} {r['method']:9} {size:>13} {r['calibrate_s']:8.3f} "
            f"{r['merge_s']:8.3f} {r['residual_log_rms']:6.3f} {r['rms_log_std']:6.3f} "
            f"{corr:>8} {rel:>8} {r['saturated_px']:5d} {r['black_px']:6d}"
        )
    print("resid: calibration log residual; logstd: RMS log spread of the frames (ln units);")
    print("corr, rel err: log-luminance correlation, median relative error up to scale")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


# --- reconstruction
# Camera and geometry reconstruction (issue 6) on the Mitsuba-rendered multi-view room of
# tests/multiview_scene.py: the time of each stage next to its error against the known truth
# (camera centres after a similarity, metric scale, up, room planes, coverage, point distances).


def _plane_error_m(scene, mesh, world_from_mesh) -> float:
    """Largest distance of a true face's corners to its reconstructed polygon's plane, metres."""
    worst = 0.0
    for face in scene.faces:
        best = None
        for k in range(len(mesh.polygon_names)):
            tri = world_from_mesh(mesh.vertices[mesh.faces[mesh.face_polygon == k]].reshape(-1, 3))
            n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
            n /= np.linalg.norm(n)
            if best is None or n @ face.normal > best[0]:
                best = (float(n @ face.normal), n, tri[0])
        worst = max(worst, float(np.abs((face.corners - best[2]) @ best[1]).max()))
    return worst


def reconstruction_bench() -> None:
    import math
    import tempfile

    import relight.dag  # noqa: F401
    from relight.capture.reconstruct_geometry import (
        ReconstructGeometryParams,
        reconstruct_geometry,
    )
    from relight.core.cameras import load_cameras
    from relight.core.mesh_io import load_polygon_mesh
    from relight.pipeline.stage import StageContext, registered_stages
    from tests.multiview_scene import (
        distance_scale,
        make_scene,
        run_camera_stage,
        stage_inputs,
        umeyama,
        write_colmap_text,
    )

    rows = []
    with tempfile.TemporaryDirectory(prefix="relight-bench-recon-") as tmp:
        root = Path(tmp)
        start = time.perf_counter()
        scene = make_scene(root / "room")
        rows.append(("render (Mitsuba, 8 views 480x360)", time.perf_counter() - start, ""))
        names = sorted(scene.views)
        truth = np.array([scene.cameras[n].center_in_world for n in names])
        scales = {
            "distance": distance_scale(scene, "view0", [[60.0, 100.0], [240.0, 340.0]]),
            "aruco": {"aruco": {"dictionary": "DICT_4X4_50", "marker_size_m": scene.marker_size_m}},
        }
        models = {}
        for label, scale in scales.items():
            start = time.perf_counter()
            model, figures = run_camera_stage(scene, scale, root / f"cameras_{label}")
            seconds = time.perf_counter() - start
            cams = load_cameras(model)
            recon = np.array([cams[n].center_in_world for n in names])
            s, R, _, residuals = umeyama(recon, truth)
            up = math.degrees(math.acos(min(1.0, float(R[:, 2] @ [0, 0, 1]))))
            error = (
                f"centres {residuals.max() / scene.room_diagonal_m:.3%} of diag, scale "
                f"{s - 1:+.3%} (stated {figures['scale_rel_std']:.3%}), up {up:.2f} deg, "
                f"reproj {figures['mean_reprojection_error_px']:.3f} px"
            )
            rows.append((f"reconstruct_cameras ({label} scale)", seconds, error))
            models[label] = model
        sources = {"true cameras": (write_colmap_text(scene, root / "true"), None)}
        sources["distance-scaled cameras"] = (models["distance"], load_cameras(models["distance"]))
        for label, (model, cams) in sources.items():
            out = root / f"geometry_{len(rows)}"
            inputs = stage_inputs(out, scene, None)
            inputs = {"hdr": inputs["hdr"], "views": inputs["views"], "cameras": model}
            (out / "geometry").mkdir()
            spec = registered_stages()["reconstruct_geometry"]
            ctx = StageContext(
                spec, ReconstructGeometryParams(), inputs, {"geometry.source": out / "geometry"}
            )
            start = time.perf_counter()
            reconstruct_geometry(ctx)
            seconds = time.perf_counter() - start
            mesh = load_polygon_mesh(out / "geometry" / "mesh.ply")
            if cams is None:
                transform = lambda x: x  # noqa: E731
            else:
                recon = np.array([cams[n].center_in_world for n in names])
                _, R, t, _ = umeyama(recon, truth, with_scale=False)
                transform = lambda x, R=R, t=t: x @ R.T + t  # noqa: E731
            f = ctx.figures
            error = (
                f"planes {1000 * _plane_error_m(scene, mesh, transform):.1f} mm, "
                f"{len(mesh.polygon_names)} polygons, closed {f['closed_room']}, coverage min "
                f"{f['min_view_coverage']:.3f}, points {f['points']} at median "
                f"{1000 * f['point_distance_median_m']:.1f} / p90 "
                f"{1000 * f['point_distance_p90_m']:.1f} mm"
            )
            rows.append((f"reconstruct_geometry ({label})", seconds, error))
    print(f"\nCamera and geometry reconstruction, {os.cpu_count()} cpus, multi-view Mitsuba room")
    print(f"{'stage':45} {'seconds':>8}  error")
    for stage, seconds, error in rows:
        print(f"{stage:45} {seconds:8.2f}  {error}")


if __name__ == "__main__":
    main()
    reconstruction_bench()
