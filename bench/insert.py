"""Benchmark: the direct-light update of an object insertion (Grosch et al. 2003, sections 3-4).

On the example room (``../shared/data/scenes/example-room``, its true light and reflectances)
with the camera scaled to 512x341 and 1920x1080, for placements of the room's sphere (a small
shadow, a large one right under the light), at 1, 4, 16 and 64 shadow rays and supersampling
1 and 3, prints side by side:

* the update time (shaft query, shadow rays, the objects' pixels with their anti-aliasing
  "(aa)", composite) and its error against a 256-ray reference (mean |difference| over the
  changed pixels, photo units);
* the time of a brute-force recompute of every pixel's direct light (plus the same pass over
  the objects' pixels, which it needs too) and the ratio;
* candidates / truly affected pixels (and the pixels missed: must be 0);
* the update without the objects' pixels over its shadow rays alone cast on bare Embree (one
  embreex call, one thread, scene and object in one world-space BVH: the floor);
* the Pixel Data Array's memory per pixel, and the time of the indirect-light update.

Writes ``bench/insert_error_vs_time.png``. Run:
``.venv/bin/python bench/insert.py [--quick] [--rays=1,4,16,64]`` (``--quick``: 512x341 only,
1 and 16 rays; ``--rays``: these ray counts instead).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from embreex import mesh_construction, rtcore_scene  # noqa: E402

from relight.insertion.differential import insert_objects  # noqa: E402
from relight.insertion.inserted_object import InsertedObject, build_instances  # noqa: E402
from relight.insertion.pixel_data_array import pixel_data_from_render  # noqa: E402
from relight.insertion.request import InsertionSettings  # noqa: E402
from relight.insertion.shadow_rays import direct_change  # noqa: E402
from relight.transport.direct_light import direct_irradiance  # noqa: E402
from relight.transport.raycast import CompositeCaster  # noqa: E402
from relight.transport.render_view import render_view  # noqa: E402
from tests.test_insertion import load_example_room, room_radiosity  # noqa: E402

SCENE = ROOT.parent / "shared" / "data" / "scenes" / "example-room"
RAY_OFFSET_M = 1e-4
REFERENCE_RAYS = 256
BRUTE_RAYS = 16
"""Shadow rays per pixel of the brute-force pass that finds the truly affected pixels."""
REPEATS = 5
"""The update and its floor are timed best of this many calls (the machine is shared)."""
PATCH_SIZE_M = 0.8
RESOLUTIONS = ((512, 341), (1920, 1080))
RAYS = (1, 4, 16, 64)
SUPERSAMPLE = (1, 3)


def scaled_camera(cam, width: int, height: int):
    """The view's camera with the same vertical field of view at another resolution."""
    s = height / cam.height
    fx, fy = cam.params[0] * s, cam.params[1] * s
    return dataclasses.replace(
        cam, width=width, height=height, params=np.array([fx, fy, width / 2, height / 2])
    )


def timed(fn, repeats: int = 1):
    """(seconds, result) of the fastest of ``repeats`` calls."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        seconds = time.perf_counter() - t0
        if seconds < best:
            best, out = seconds, result
    return best, out


def bare_embree_floor(mesh, obj: InsertedObject, pd, light, mask: np.ndarray, n: int) -> float:
    """Seconds to cast the update's shadow rays (candidates x n) in one bare embreex call."""
    v = np.concatenate([mesh.vertices, obj.world_vertices]).astype(np.float32)
    f = np.concatenate([mesh.faces, obj.faces + len(mesh.vertices)]).astype(np.int32)
    scene = rtcore_scene.EmbreeScene()
    keep = mesh_construction.TriangleMesh(scene, v, f)  # noqa: F841 (the scene uses it)
    idx = np.flatnonzero(mask.ravel())
    if idx.size == 0:
        return 0.0
    x = np.asarray(pd.point).reshape(-1, 3)[idx]
    nrm = np.asarray(pd.normal, np.float64).reshape(-1, 3)[idx]
    m = light.samples_for(n)
    lp = light.sampler.samples(m, idx).reshape(-1, 3)
    o = np.repeat(x + RAY_OFFSET_M * nrm, m, axis=0)
    d = lp - o
    dist = np.linalg.norm(d, axis=1)
    o32, d32 = o.astype(np.float32), (d / dist[:, None]).astype(np.float32)
    tfar = (dist - RAY_OFFSET_M).astype(np.float32)
    scene.run(o32[:1], d32[:1], dists=tfar[:1].copy(), query="OCCLUDED")
    t, _ = timed(lambda: scene.run(o32, d32, dists=tfar.copy(), query="OCCLUDED"), REPEATS)
    return t


def main(quick: bool = False, rays: tuple[int, ...] | None = None) -> None:
    if not SCENE.is_dir():
        sys.exit(f"example room not found at {SCENE}")
    room = load_example_room(SCENE)
    light = room.light.with_sampler(REFERENCE_RAYS, np.random.default_rng(0))
    base = room.sphere
    big = np.diag([2.0, 2.0, 2.0, 1.0])
    big[:3, 3] = [1.3, 2.4, 1.2]
    placements = {
        "small shadow (the bundle's sphere)": base.world_from_object,
        "large shadow (r=0.5 m under the light)": big,
    }
    resolutions = RESOLUTIONS[:1] if quick else RESOLUTIONS
    rays = rays or ((1, 16) if quick else RAYS)
    curve = []
    cache: dict = {}
    brute_times: dict = {}
    print(
        f"example room, true light; reference {REFERENCE_RAYS} rays; times in ms (the update "
        f"and its floor best of {REPEATS}, the rest of 1)"
    )
    t_rad, rad = timed(lambda: room_radiosity(room, light, PATCH_SIZE_M, np.random.default_rng(3)))
    print(
        f"radiosity cache ({len(rad.solution.patches)} patches of {PATCH_SIZE_M} m): {t_rad:.1f} s"
    )
    for W, H in resolutions:
        cam = scaled_camera(room.camera, W, H)
        t_pd, render = timed(
            lambda cam=cam: render_view(
                cam,
                room.mesh,
                room.scene,
                room.rho_poly,
                room.light,
                rad.solution,
                rng=np.random.default_rng(1),
                shadow_rays=2,
                indirect="vertex",
                ray_offset_m=RAY_OFFSET_M,
            )
        )
        pd = pixel_data_from_render(
            render, room.light, shadow_rays=2, ray_offset_m=RAY_OFFSET_M, scene=room.scene
        )
        # A photo at this resolution: the model's own render (the bench measures the update)
        photo = np.asarray(render.radiance, np.float32)  # float32, as the pipeline reads it
        valid = np.flatnonzero(np.asarray(pd.valid).ravel())
        print(
            f"\n=== {W}x{H}: Pixel Data Array {pd.bytes_per_pixel:.0f} bytes/pixel "
            f"({pd.memory_bytes / 2**20:.0f} MB), built in {t_pd:.1f} s; "
            f"{valid.size} pixels see geometry",
            flush=True,
        )
        for label, m in placements.items():
            _placement(
                curve,
                label,
                base.moved(m),
                room,
                light,
                pd,
                photo,
                cam,
                rays,
                cache,
                rad,
                brute_times,
            )
    _plot(curve)


def _placement(
    curve, label, obj, room, light, pd, photo, cam, rays, cache, rad, brute_times
) -> None:
    """One placement at one resolution: the table rows and the error-vs-time points
    (``brute_times``: the brute-force pass's seconds by (width, rays), kept across placements)."""
    mesh, scene, rho_poly = room.mesh, room.scene, room.rho_poly
    W = cam.width
    inst = build_instances([obj], cache)
    both = CompositeCaster(scene, inst)
    valid = np.flatnonzero(np.asarray(pd.valid).ravel())
    x = np.asarray(pd.point).reshape(-1, 3)[valid]
    nrm = np.asarray(pd.normal, np.float64).reshape(-1, 3)[valid]

    def run(n, k, indirect=None):
        s = InsertionSettings(shadow_rays=n, supersample=k)
        return insert_objects(
            pd,
            photo,
            cam,
            mesh,
            scene,
            light,
            [obj],
            rho_poly,
            indirect,
            rng=np.random.default_rng(2),
            settings=s,
            bvh_cache=cache,
        )

    # Truly affected: a brute-force pass over every pixel (some ray changed), with the
    # reference's changed pixels
    t_all, brute = timed(
        lambda: direct_change(x, nrm, valid, BRUTE_RAYS, light, inst, scene, RAY_OFFSET_M)
    )
    ref = {k: run(REFERENCE_RAYS, k) for k in SUPERSAMPLE}
    cand = ref[1].candidates
    affected = np.zeros(pd.valid.shape, bool).ravel()
    affected[valid[brute.changed]] = True
    affected = affected.reshape(pd.valid.shape) | (ref[1].dL.any(axis=2) & cand)
    missed = int((affected & ~cand).sum())
    share = affected.sum() / valid.size
    print(
        f"\n--- {label}: {affected.sum()} pixels truly affected ({100 * share:.1f}%), "
        f"{cand.sum()} candidates ({cand.sum() / max(affected.sum(), 1):.2f}x), "
        f"missed {missed}, shafts tested {ref[1].figures['shaft_tests']}"
        f"{' (fallback)' if ref[1].figures['culling_fallback'] else ''}; "
        f"brute-force pass ({BRUTE_RAYS} rays per pixel, object first) {t_all:.2f} s",
        flush=True,
    )
    print(
        f"{'rays':>5} {'ss':>3} {'update':>9} {'(aa)':>8} {'error':>9} {'brute':>9} "
        f"{'ratio':>7} {'floor':>8} {'upd/floor':>9} {'rays cast':>10}"
    )
    for n in rays:
        if (W, n) not in brute_times:
            brute_times[(W, n)] = timed(
                lambda n=n: direct_irradiance(
                    x,
                    nrm,
                    light.intensity_world,
                    light.sampler,
                    both,
                    light.samples_for(n, 2),
                    pixel_index=valid,
                    ray_offset_m=RAY_OFFSET_M,
                )
            )[0]
        t_brute = brute_times[(W, n)]
        floor = bare_embree_floor(mesh, obj, pd, light, cand, n)
        for k in SUPERSAMPLE:
            t_upd, res = timed(lambda n=n, k=k: run(n, k), REPEATS)
            ch = res.changed | ref[k].changed
            err = float(np.abs(res.composite - ref[k].composite)[ch].mean()) if ch.any() else 0
            curve.append((W, label, n, k, t_upd, err))
            # The brute force renders the objects' pixels too: the same anti-aliasing pass
            aa = res.figures["seconds_by_phase"]["antialias"]
            print(
                f"{n:>5} {k:>3} {1e3 * t_upd:>9.1f} {1e3 * aa:>8.1f} {err:>9.2e} "
                f"{1e3 * (t_brute + aa):>9.1f} {(t_brute + aa) / t_upd:>7.1f} {1e3 * floor:>8.1f} "
                f"{(t_upd - aa) / max(floor, 1e-9):>9.2f} {res.figures['shadow_rays']:>10}",
                flush=True,
            )
    if rad is not None:
        t_ind, res = timed(lambda: run(16, 3, rad))
        f = res.figures["indirect"]
        print(
            f"  with the indirect-light update (16 rays, ss 3): {t_ind:.2f} s "
            f"({f.get('pixels_gathered', 0)} pixels gathered, "
            f"{f.get('radiosity_iterations', 0)} GMRES iterations)"
        )


def _plot(curve) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted({(c[0], c[1], c[3]) for c in curve})
    for W, label, k in keys:
        pts = [(c[4], c[5], c[2]) for c in curve if (c[0], c[1], c[3]) == (W, label, k)]
        t, e, n = zip(*pts, strict=True)
        ax.plot(np.array(t) * 1e3, e, "o-", label=f"{W}px, {label.split(' (')[0]}, ss={k}")
        for ti, ei, ni in pts:
            ax.annotate(str(ni), (ti * 1e3, ei), fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("update time (ms)")
    ax.set_ylabel(f"mean |error| vs {REFERENCE_RAYS} rays (photo units)")
    ax.set_title("object insertion: direct-light update, error vs time (labels: shadow rays)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = ROOT / "bench" / "insert_error_vs_time.png"
    fig.savefig(out, dpi=120)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    counts = [a.split("=", 1)[1] for a in sys.argv[1:] if a.startswith("--rays=")]
    main(
        quick="--quick" in sys.argv,
        rays=tuple(int(c) for c in counts[-1].split(",")) if counts else None,
    )
