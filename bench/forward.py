"""Benchmark of the forward model at the example room's size: form factors, direct light, solve.

Each figure is printed next to its error: form factors with their row-sum standard errors and
reciprocity, direct light with its standard error, the radiosity solve with its true error
bound (Grosch, Müller, Kresse 2003: B = rho (E + F B)). A last section counts GMRES
matrix-vector products against Jacobi sweeps to the same true bound for rho = 0.5 ... 0.999.
Every section is a function printing its own block, so more (a view render) can be added.

    .venv/bin/python bench/forward.py [--target-size-m 0.25] [--seed 0] [--max-sweeps 2000]

The room is ``/work/shared/data/scenes/example-room`` (``../shared/data`` beside the checkout),
cut into patches by :mod:`relight.transport.patch_split`; the light is the scene's truth (a
Mitsuba spot), its reflectances the truth's. Timings are wall seconds on this machine (2 cores,
shared).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from relight.core.light import Light  # noqa: E402
from relight.core.mesh_io import load_polygon_mesh  # noqa: E402
from relight.core.sampling import LightSampler  # noqa: E402
from relight.pipeline.executor import plugin_stages  # noqa: E402
from relight.transport.direct_light import direct_irradiance  # noqa: E402
from relight.transport.form_factor_sampling import dense_memory_bytes, form_factors  # noqa: E402
from relight.transport.patch_split import make_patches  # noqa: E402
from relight.transport.radiosity_solver import solve_radiosity  # noqa: E402
from relight.transport.raycast import RayCaster  # noqa: E402

ROOM = REPO.parent / "shared" / "data" / "scenes" / "example-room"
RHOS = (0.5, 0.9, 0.99, 0.999)
TOL = 1e-6
LIGHT_GRID_LEVELS = 8
"""The bench's light grid is split 2^8 times, finer than :meth:`Light.with_sampler` would for
its 16 rays (2^4), with ``LIGHT_POINTS_PER_CELL`` points per cell instead of the library's 8:
the figures of this section have always been measured on this grid."""
LIGHT_POINTS_PER_CELL = 4


def header(title: str) -> None:
    print(f"\n== {title} " + "=" * max(0, 76 - len(title)))


def default_target_size() -> float:
    """The ``patches`` stage's default ``target_size_m`` (declared once, in its params model)."""
    spec = plugin_stages(("relight.dag",))["patches"]
    return float(spec.params.model_fields["target_size_m"].default)


def spot_intensity(truth: dict):
    """The truth light as I(dir_in_world): Mitsuba's spot (1 inside beam, linear to cutoff)."""
    axis = np.asarray(truth["light_axis"], dtype=np.float64)
    axis /= np.linalg.norm(axis)
    rgb = np.asarray(truth["light_rgb_on_axis"], dtype=np.float64)
    beam, cutoff = math.radians(truth["beam_deg"]), math.radians(truth["cutoff_deg"])

    def intensity(d: np.ndarray) -> np.ndarray:
        angle = np.arccos(np.clip(d @ axis, -1.0, 1.0))
        profile = np.clip((cutoff - angle) / (cutoff - beam), 0.0, 1.0)
        return profile[:, None] * rgb

    return intensity


class TruthSpot:
    """The truth's spot as a light's intensity table (world directions; no frame)."""

    def __init__(self, truth: dict) -> None:
        self.intensity = spot_intensity(truth)

    def intensity_world(self, dir_in_world: np.ndarray, luminaire_from_world) -> np.ndarray:
        return self.intensity(dir_in_world)


def section_scene(target_size_m: float):
    header("scene")
    t0 = time.perf_counter()
    mesh = load_polygon_mesh(ROOM / "bundle" / "geometry" / "scene.obj")
    patches = make_patches(mesh, target_size_m)
    tri = patches.vertices[patches.triangles]
    caster = RayCaster(patches.vertices, patches.triangles)
    truth = json.loads((ROOM / "truth.json").read_text())
    bundle = json.loads((ROOM / "bundle" / "scene.json").read_text())
    p = len(patches)
    print(
        f"{len(mesh.faces)} faces, {len(mesh.polygon_names)} polygons -> P = {p} patches at "
        f"target {target_size_m} m ({time.perf_counter() - t0:.2f} s with the BVH)"
    )
    print(
        f"dense F: {dense_memory_bytes(p) / 1e6:.0f} MB float32 "
        f"({dense_memory_bytes(p, True) / 1e6:.0f} MB with entry stderr; "
        f"{2 * dense_memory_bytes(p) / 1e6:.0f} MB as the solver's float64 copy)"
    )
    return patches, tri, caster, truth, bundle


def section_form_factors(patches, tri, caster, seed: int):
    header("form factors")
    ff = form_factors(
        tri, caster, rng=np.random.default_rng(seed), normals=patches.normals, entry_stderr=True
    )
    A = patches.areas
    live = ~ff.degenerate
    G = A[:, None] * ff.F.astype(np.float64)
    recip = np.abs(G - G.T).sum() / max(G.sum(), 1e-300)
    z = np.abs(ff.raw_row_sum - ff.row_sum) / np.hypot(ff.raw_row_stderr, ff.row_stderr)
    print(
        f"{ff.seconds:.1f} s: {ff.near_pairs} near + {ff.far_pairs} far pairs, "
        f"{ff.rays / 1e6:.1f} M rays ({ff.rays / ff.seconds / 1e6:.2f} M rays/s overall)"
    )
    print(
        f"row sums {ff.row_sum[live].min():.4f}..{ff.row_sum[live].max():.4f}, "
        f"stderr median {np.median(ff.row_stderr[live]):.4f} max {ff.row_stderr[live].max():.4f}; "
        f"pair sums alone: stderr median {np.median(ff.raw_row_stderr[live]):.4f}, "
        f"{int((z[live] > 4).sum())} rows > 4 sigma from the hemisphere measurement"
    )
    print(
        f"reciprocity: sum|A_i F_ij - A_j F_ji| / sum A_i F_ij = {recip:.4f}; "
        f"{int(ff.degenerate.sum())} degenerate patches"
    )
    return ff


def section_direct_light(patches, caster, truth, bundle, seed: int, n_samples: int = 16):
    header("direct light at patch centres")
    extent = bundle["light"].get("extent")
    light = Light.make(truth["light_position"], extent, TruthSpot(truth))
    sampler = LightSampler(
        light.position_in_world,
        light.extent_or_none,
        LIGHT_GRID_LEVELS,
        LIGHT_POINTS_PER_CELL,
        np.random.default_rng(seed),
    )
    t0 = time.perf_counter()
    d = direct_irradiance(
        patches.centers, patches.normals, light.intensity_world, sampler, caster, n_samples
    )
    seconds = time.perf_counter() - t0
    lit = d.E[:, 1] > 0
    rel = d.stderr[lit, 1] / d.E[lit, 1]
    print(
        f"{seconds:.2f} s, {d.rays} shadow rays ({n_samples} per patch, light {extent} m): "
        f"{int(lit.sum())} lit patches, relative stderr median {np.median(rel):.4f} "
        f"max {rel.max():.4f}; {int(d.near_light.sum())} patches near the light"
    )
    return d


def section_solve(patches, ff, truth, E):
    header("radiosity solve (truth reflectances)")
    names = patches.polygon_names
    rho = np.array([truth["reflectances"][names[k]] for k in patches.polygon])
    out = {}
    for method in ("direct", "gmres"):
        t0 = time.perf_counter()
        sol = solve_radiosity(
            ff.F,
            rho,
            E,
            method=method,
            tol=TOL,
            polygon_of_patch=patches.polygon,
            polygon_names=names,
        )
        seconds = time.perf_counter() - t0
        out[method] = sol
        print(
            f"{method:6s}: {seconds:6.2f} s, iterations {sol.iterations}, relative error bound "
            f"{np.array2string(sol.relative_error_bound, precision=2)}, q {sol.q.round(4)}"
        )
    diff = np.abs(out["gmres"].B - out["direct"].B).max(axis=0) / np.abs(out["direct"].B).max(0)
    print(f"GMRES vs LU: max relative difference {np.array2string(diff, precision=2)}")
    # Carry the form factors' errors into B to first order: (I - rho F) dB = rho dF B
    B = out["direct"].B
    F64 = ff.F.astype(np.float64)
    seen = np.divide(
        F64 @ B, ff.row_sum[:, None], out=np.zeros_like(B), where=ff.row_sum[:, None] > 0
    )
    coherent = ff.row_stderr[:, None] * seen  # every row's sum off by one sigma, same sign
    noise = np.sqrt(ff.entry_stderr.astype(np.float64) ** 2 @ B**2)  # independent entries
    for label, dFB in (("row sums off by 1 sigma", coherent), ("entry noise", noise)):
        dB = solve_radiosity(ff.F, rho, dFB, method="gmres", tol=1e-3).B
        rel = np.abs(dB).max(axis=0) / np.abs(B).max(axis=0)
        med = np.median(np.abs(dB) / np.maximum(np.abs(B), 1e-300), axis=0)
        print(
            f"form-factor error in B ({label}): max {np.array2string(rel, precision=4)} of "
            f"max B, median per patch {np.array2string(med, precision=4)}"
        )
    return out


def section_iterations(ff, E, max_sweeps: int):
    header(f"GMRES matvecs vs Jacobi sweeps to a true relative bound of {TOL} (grey, green E)")
    e = E[:, 1]  # one channel: the solver solves identical channels once
    for rho in RHOS:
        t0 = time.perf_counter()
        g = solve_radiosity(ff.F, rho, e, method="gmres", tol=TOL)
        tg = time.perf_counter() - t0
        t0 = time.perf_counter()
        j = solve_radiosity(
            ff.F, rho, e, method="jacobi", tol=TOL, max_iter=max_sweeps, raise_on_failure=False
        )
        tj = time.perf_counter() - t0
        q = float(g.q[1])
        predicted = math.log(TOL * (1 - q)) / math.log(q)
        jac = f"{j.iterations[1]:6d}" if j.converged else f">{max_sweeps:5d}"
        print(
            f"rho={rho:<6}: GMRES {g.matvecs[1]:4d} matvecs ({tg:5.2f} s, bound "
            f"{g.relative_error_bound[1]:.1e}); Jacobi {jac} sweeps ({tj:6.2f} s, bound "
            f"{j.relative_error_bound[1]:.1e}; Neumann rate predicts ~{predicted:.0f})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target-size-m", type=float, default=default_target_size())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-sweeps", type=int, default=2000)
    parser.add_argument(
        "--only-transport", action="store_true", help="skip the ray and view-render sections"
    )
    args = parser.parse_args()
    if not (ROOM / "truth.json").is_file():
        sys.exit(f"example room not found at {ROOM}")
    patches, tri, caster, truth, bundle = section_scene(args.target_size_m)
    ff = section_form_factors(patches, tri, caster, args.seed)
    d = section_direct_light(patches, caster, truth, bundle, args.seed)
    section_solve(patches, ff, truth, d.E)
    section_iterations(ff, d.E, args.max_sweeps)
    if not args.only_transport:
        # The other two parts of the forward model, in the same run: rays per second of our
        # caster against bare embreex, and the view render at 320x240 and 1920x1080
        import subprocess

        here = Path(__file__).resolve().parent
        for script in ("raycast.py", "forward_view.py"):
            header(f"bench/{script}")
            subprocess.run([sys.executable, str(here / script)], check=True)


if __name__ == "__main__":
    main()
