"""Photometric refinement of the light position from the shadows in the HDR photographs.

Grosch, Müller, Kresse 2003 (section 2.4) fit the light to a few annotated shadow lines and
planes (:mod:`relight.light.shadow_fit`, :mod:`relight.light.image_fit`); with half-pixel annotation
noise on short shadows that is good to ~0.05-0.3 m. The photograph holds every pixel of every
visible shadow boundary; this module finds the light position whose predicted shadows best
explain the photographs, with that fit as the prior. Where the visible shadows do not move
when the light does (every visible shadow edge cast by edges through one occluder corner: the
light may slide along the line to that corner), the photographs hold no information along
that line; the answer there is the prior's, and the result says so (``weak_directions``).

Modules: :mod:`relight.light.visibility` (what a light lights of a pixel),
:mod:`relight.light.pixels` (step 1), :mod:`relight.light.objective` (steps 2-3),
:mod:`relight.light.search` (step 4), :mod:`relight.light.posterior` (the local search and
step 5); this one holds the options, the result and the sequence.

1. *Pixels*: those whose predicted direct light changes for lights sampled in the initial
   ``search_sigma`` ellipsoid, plus windows around annotated shadow pixels (and along the
   segments between them), dilated; pixels straddling two polygons are dropped. They are
   grouped by (view, polygon, square tile). Candidate lights stay in the free space of the
   start, pulled back before the first surface (never behind a wall or inside a box); a start
   that lights few pixels (above the ceiling) is replaced by the nearest sample that does.
2. *Prediction*: ``G(x) = A_lit(x) cos⁺θ(x) / r²`` per pixel, ``A_lit`` the lit fraction
   of the pixel's square (a box pixel filter), exact for a straight shadow edge: the corners
   and the centre are tested with Embree occlusion rays, the sides whose corners differ
   multisected to 1/4096 px, the lit polygon's area taken (shoelace), and squares holding a
   shadow corner split 2×2 (twice): those a straight edge contradicts, and those within a
   pixel of where a mesh vertex's shadow falls (rays from the light past every vertex). So
   ``χ²`` is continuous in ``x``. A light box (``light_extent``) whose penumbra would reach a
   pixel is four points with the box's second moments (a narrower one moves no fitted edge).
   The distance ``r`` is from a fixed point (the start, then the search's best point), not
   from x: with the luminaire's profile unknown, only the shadows, cast and attached (the
   cosine's zero), locate the light (:class:`relight.light.objective.ShadowObjective`).
3. *Observation model*, per group: ``L ≈ G (a0 + a1 u + a2 v) + (b0 + b1 u + b2 v)`` (RGB
   mean radiance; unknown local intensity × reflectance and indirect light, both smooth: what
   absorbs textures, the luminaire's profile and interreflections). ``χ²(x)`` is the
   noise-weighted residual sum of squares after the least-squares fit of those six (variable
   projection), summed over groups: the negative log-likelihood of Gaussian pixel noise with
   the six profiled out. ``σ_g`` is the photograph's own pixel noise (median |second
   difference| / sqrt(1.5), over the median of |N(0, 1)|). The objective is ``χ²/s0² + zᵀz``:
   ``z`` the offset whitened by the initial covariance (the prior), ``s0²`` the reduced
   chi-square, floored at 1.
4. *Search*: a grid of spacing 2σ/3 in the ellipsoid, at pixel centres (binary visibility),
   with ``coarse_tile_px`` tiles (a wide basin); short Nelder-Mead runs on the fine objective,
   in the prior's whitened frame, from its three best points 1.5σ apart; the best goes on,
   and once more with the noise scale ``s0²`` set there; groups inconsistent with a shadow
   (lit side darker, or misfit far beyond the rest) are dropped and it runs again.
5. *Uncertainty*: the shadows' Fisher information ``F`` at the minimum (the Gauss-Newton
   Hessian of χ², from central differences of the predicted pixels, the six coefficients
   profiled out), the posterior covariance ``(F/s0² + C0⁻¹)⁻¹``, and a bootstrap over the
   groups (edge segments); the reported covariance is at least both in every direction. In
   the prior's whitened frame, directions where the shadows carry less than ``WEAK_RATIO`` ×
   the prior's information are reported, and a line search on the objective takes the
   position along them to the posterior's minimum: e.g. when only the edges cast from one box
   corner are visible, they are planes through the line from that corner to the light, ``F``
   is zero along it, and there the answer is the initial estimate's, conditioned on the rest.

Failures return the initial position, ``converged=False`` and the reason: no predicted shadow
boundary, no significant shadow edge in the photographs, a flat objective, a search that
does not settle, a best point beyond the search region, or no direction determined.

=====================  ==================================================================
``tile_px``            group size of the refinement, pixels (square tiles per polygon)
``coarse_tile_px``     group size of the coarse grid search, pixels
``window_px``          half-size of the windows around annotated pixels, pixels
``dilate_px``          dilation of the region where the predicted light changes, pixels
``region_samples``     light positions sampled in the ellipsoid to find that region
``search_sigma``       radius of the search region, in initial standard deviations (4: a
                       calibrated 3D Gaussian prior holds the truth inside with 99.9 %)
``diff_step_m``        step of the Fisher information's central differences, metres
``edge_chi2``          χ² drop (vs. the smooth-only model) a group needs to count as an edge
``bootstrap``          bootstrap replicates over groups (0: none)
``max_pixels``         cap on the pixels used (a random subset of tiles beyond it)
``max_evaluations``    Nelder-Mead's budget of objective evaluations per run

Cost: on the 320 × 240 test rooms (1-3 k pixels), ~1300 objective evaluations, 16-30 M rays,
6-13 s on 2 (shared) cores; it grows with the pixels near shadows (``max_pixels``), with the
mesh's vertices (one ray each per evaluation) and with ``search_sigma`` (the coarse grid).
=====================  ==================================================================
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from relight.core.cameras import ViewCamera
from relight.core.mesh_io import PolygonMesh
from relight.light.objective import MIN_GROUP_PIXELS, SearchSpace, ShadowObjective
from relight.light.pixels import Grouping, ShadowPixels, grouping, penumbra_px, select_pixels
from relight.light.posterior import WEAK_RATIO, at_least_both, bootstrap, posterior_at
from relight.light.search import best_start, coarse_grid, edge_groups, no_edges, settle
from relight.transport.raycast import RayCaster

logger = logging.getLogger(__name__)

BOX_SAMPLES = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / (2 * math.sqrt(3))
"""Light-box samples (× extent): zero mean, the uniform box's variance extent²/12 per axis."""
PENUMBRA_PX = 1.0
"""The light box is sampled when its penumbra (90th percentile at the start) reaches this many
pixels; a narrower one, symmetric about the point light's edge, moves no fitted edge."""
FLAT_CHI2 = 25.0
"""The objective is flat when the whole search region spans less than this (χ² units)."""


class LightRefineError(ValueError):
    """Malformed input to :func:`refine_light_position` (the message says which and where)."""


@dataclass(frozen=True)
class RefineOptions:
    """Tuning of the refinement (see the module table)."""

    tile_px: int = 8
    coarse_tile_px: int = 32
    window_px: int = 8
    dilate_px: int = 3
    region_samples: int = 32
    search_sigma: float = 4.0
    diff_step_m: float = 0.003
    edge_chi2: float = 25.0
    bootstrap: int = 200
    max_pixels: int = 100_000
    max_evaluations: int = 600


@dataclass(frozen=True, eq=False)
class LightRefinement:
    """The refined light position and how it was found.

    position : float (3,), world metres; the initial position when ``converged`` is False
    covariance : float (3, 3), m²; the initial covariance when ``converged`` is False
    objective_before, objective_after : χ²/s0² + prior at the initial and the best position
    pixels_used, groups_used, edge_groups : pixels and groups in the objective; groups whose
        predicted shadow edge is significant in the photograph at the best position
    converged : the refinement succeeded; ``why`` says what happened either way
    best_position : float (3,), the search's best point even when it is not trusted
    fisher_covariance, bootstrap_covariance : the two uncertainty estimates, m² (None where
        not computed): ``(F/s0² + C0⁻¹)⁻¹`` from the shadows' Fisher information ``F``, and
        the bootstrap over the groups; ``covariance`` is at least both in every direction
    reduced_chi2 : χ²/dof at the best position (1 for a perfect model and noise estimate)
    information_ratio, information_axes : (3,) the shadows' information / the initial
        covariance's, ascending, along the world unit vectors (3, 3) (rows); 0 where no
        shadow moves with the light
    determined_directions : how many of the 3 directions the shadows determine (ratio at
        least ``WEAK_RATIO``); ``weak_directions`` (k, 3): world unit vectors of the others
        (along them the position leans on the initial estimate's, all of it at ratio 0)
    rays_cast, evaluations : cost
    warnings : what a reader should know
    """

    position: np.ndarray
    covariance: np.ndarray
    objective_before: float
    objective_after: float
    pixels_used: int
    groups_used: int
    edge_groups: int
    converged: bool
    why: str
    best_position: np.ndarray
    fisher_covariance: np.ndarray | None = None
    bootstrap_covariance: np.ndarray | None = None
    reduced_chi2: float = math.nan
    information_ratio: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    information_axes: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    determined_directions: int = 0
    weak_directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rays_cast: int = 0
    evaluations: int = 0
    warnings: tuple[str, ...] = field(default=())

    @property
    def std_m(self) -> np.ndarray:
        """1-sigma uncertainty of each coordinate, metres, (3,)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def to_json(self) -> dict:
        """The ``refinement`` block of ``light.json`` (plain JSON types; NaN as None)."""

        def num(v):
            return float(v) if math.isfinite(v) else None

        def mat(m):
            return None if m is None else [[float(c) for c in row] for row in m]

        return {
            "position": [float(c) for c in self.position],
            "std_m": [float(s) for s in self.std_m],
            "covariance_m2": mat(self.covariance),
            "converged": bool(self.converged),
            "why": self.why,
            "best_position": [float(c) for c in self.best_position],
            "objective_before": num(self.objective_before),
            "objective_after": num(self.objective_after),
            "reduced_chi2": num(self.reduced_chi2),
            "pixels_used": int(self.pixels_used),
            "groups_used": int(self.groups_used),
            "edge_groups": int(self.edge_groups),
            "information_ratio": [num(v) for v in self.information_ratio],
            "information_axes": [[num(c) for c in a] for a in self.information_axes],
            "determined_directions": int(self.determined_directions),
            "weak_directions": [[float(c) for c in w] for w in self.weak_directions],
            "fisher_covariance_m2": mat(self.fisher_covariance),
            "bootstrap_covariance_m2": mat(self.bootstrap_covariance),
            "rays_cast": int(self.rays_cast),
            "evaluations": int(self.evaluations),
            "warnings": list(self.warnings),
        }


def _check(initial_position, covariance, views, light_extent, annotations):
    """Validated inputs: x0, C0, A (C0 = A Aᵀ), extent, annotations as lists of polylines."""
    x0 = np.asarray(initial_position, dtype=np.float64)
    if x0.shape != (3,) or not np.isfinite(x0).all():
        raise LightRefineError(f"initial_position must be 3 finite metres, got {x0.tolist()}")
    C = np.asarray(covariance, dtype=np.float64)
    if C.shape != (3, 3) or not np.isfinite(C).all():
        raise LightRefineError(f"covariance must be a finite (3, 3) matrix in m², got {C.shape}")
    lam, V = np.linalg.eigh(0.5 * (C + C.T))
    if lam.min() <= 0:
        raise LightRefineError(
            f"covariance must be positive definite; eigenvalue {lam.min():.3g} m² along "
            f"{np.round(V[:, 0], 4).tolist()}"
        )
    if not views:
        raise LightRefineError("no views: give at least one (camera, hdr) pair")
    for k, (cam, hdr) in enumerate(views):
        if np.shape(hdr) != (cam.height, cam.width, 3):
            raise LightRefineError(
                f"view {k} ({cam.name}): hdr has shape {np.shape(hdr)}, the camera is "
                f"{cam.height}x{cam.width}x3"
            )
        if not np.isfinite(hdr).all():
            raise LightRefineError(f"view {k} ({cam.name}): hdr has non-finite pixels")
    extent = None
    if light_extent is not None:
        extent = np.asarray(light_extent, dtype=np.float64)
        if extent.shape != (3,) or not np.isfinite(extent).all() or (extent < 0).any():
            raise LightRefineError(f"light_extent must be 3 metres >= 0, got {extent.tolist()}")
    if annotations is None:
        return x0, C, V * np.sqrt(lam), extent, None
    if len(annotations) != len(views):
        raise LightRefineError(
            f"annotations must have one entry per view ({len(views)}), got {len(annotations)}"
        )
    polylines = []
    for k, a in enumerate(annotations):
        if a is not None:
            a = list(a.reshape(-1, 1, 2)) if isinstance(a, np.ndarray) and a.ndim == 2 else a
            a = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in a]
            if not all(np.isfinite(p).all() for p in a):
                raise LightRefineError(f"annotations of view {k}: pixels must be finite")
        polylines.append(a)
    return x0, C, V * np.sqrt(lam), extent, polylines


@dataclass
class _Run:
    """One refinement as it goes: the prior (x0, C0 = A Aᵀ), the options, the warnings so far
    and what the result reports of its cost and progress (``done``)."""

    x0: np.ndarray
    C0: np.ndarray
    A: np.ndarray
    opt: RefineOptions
    warnings: list[str] = field(default_factory=list)
    done: dict = field(
        default_factory=lambda: dict(pixels_used=0, groups_used=0, rays_cast=0, evaluations=0)
    )

    def failed(self, why: str) -> LightRefinement:
        """The result of a refinement that did not succeed: the initial position."""
        logger.warning("light refinement: %s; keeping the initial position", why)
        given = {"objective_before": math.nan, "objective_after": math.nan, "edge_groups": 0,
                 "best_position": self.x0, **self.done}  # fmt: skip
        return LightRefinement(position=self.x0, covariance=self.C0, converged=False, why=why,
                               warnings=tuple(self.warnings), **given)  # fmt: skip


@dataclass(frozen=True, eq=False)
class _Objectives:
    """The coarse and the fine objective over the chosen pixels, the fine one's groups, and
    the rays spent choosing the pixels."""

    coarse: ShadowObjective
    fine: ShadowObjective
    groups: Grouping
    rays: int

    def cost(self) -> dict:
        c, f = self.coarse, self.fine
        return dict(pixels_used=f.pixels, groups_used=int(f.active.sum()),
                    rays_cast=self.rays + c.rays + f.rays,
                    evaluations=c.evaluations + f.evaluations)  # fmt: skip


def _objectives(
    run: _Run, pix: ShadowPixels, scene: tuple, anchor: np.ndarray, extent, rays: int
) -> _Objectives | None:
    """The coarse and fine objectives (None when no group has enough pixels); ``scene`` is
    (views, caster, mesh). The light box is sampled when its penumbra would reach a pixel."""
    views, caster, mesh = scene
    opt = run.opt
    coarse_groups = grouping(pix, opt.coarse_tile_px, MIN_GROUP_PIXELS)
    fine_groups = grouping(pix, opt.tile_px, MIN_GROUP_PIXELS)
    if min(coarse_groups.n, fine_groups.n) == 0:
        return None
    offsets = np.zeros((1, 3))
    if extent is not None and penumbra_px(pix, anchor, extent, caster) >= PENUMBRA_PX:
        offsets = BOX_SAMPLES * extent
    cams, vertices = [cam for cam, _ in views], np.unique(mesh.vertices, axis=0)
    space = SearchSpace(caster, run.x0, run.A, anchor, cams, vertices)
    return _Objectives(
        ShadowObjective(pix, coarse_groups, False, offsets, space),
        ShadowObjective(pix, fine_groups, True, offsets, space),
        fine_groups,
        rays,
    )


def _choose_pixels(
    run: _Run, scene: tuple, annotated: list | None, extent, rng: np.random.Generator
) -> tuple[_Objectives | None, np.ndarray]:
    """Choose the pixels; the coarse and the fine objective over them (None: no group), and
    the anchor of the free space; ``scene`` is (views, caster, mesh)."""
    views, caster, mesh = scene
    x0 = run.x0
    pix, anchor, rays = select_pixels(views, caster, mesh, x0, run.A, annotated, run.opt, rng)
    run.done["rays_cast"] = rays
    if not np.array_equal(anchor, x0):
        run.warnings.append(
            f"the initial position {np.round(x0, 3).tolist()} m lights few pixels (behind a "
            f"surface?); candidate lights stay in the free space of {np.round(anchor, 3).tolist()}"
        )
    return (None if pix is None else _objectives(run, pix, scene, anchor, extent, rays)), anchor


def _distrust(run: _Run, spread: float, settled: bool, zb: float) -> str | None:
    """Why the search's best point is not trusted, its shadow edges being in the photographs
    (None when it is)."""
    if spread < FLAT_CHI2:
        return f"flat objective: χ² spans only {spread:.3g} over the search region"
    if not settled:
        return "the refinement did not settle (Nelder-Mead used its budget)"
    if zb > run.opt.search_sigma:
        return (
            f"best point beyond the search region ({zb:.2f}σ from the start): the initial "
            "position or its covariance is wrong, or the shadows are mismatched"
        )
    return None


def _answer(
    run: _Run, fine: ShadowObjective, post: tuple, chi: np.ndarray, rng: np.random.Generator
) -> LightRefinement:
    """Uncertainty, and the directions the shadows leave to the prior; ``post`` is the
    posterior at the answer and the per-group Fisher information and half-gradients
    (:func:`relight.light.posterior.posterior_at`)."""
    q, F, b = post
    x, x0, opt, done = q.x, run.x0, run.opt, run.done
    cov = np.linalg.inv(q.information)
    cov = 0.5 * (cov + cov.T)
    boot = bootstrap(fine, F, b, x, opt.bootstrap, rng)
    logger.info(
        "light refinement: data / prior information %s along %s", np.round(q.ratio, 3).tolist(),
        np.round(q.axes.T, 3).tolist(),
    )  # fmt: skip
    weak = [q.axes[:, k] for k in range(3) if q.ratio[k] < WEAK_RATIO]
    if len(weak) == 3:
        return run.failed(
            f"the shadows carry less than {WEAK_RATIO:g}× the initial covariance's information "
            "in every direction: nothing to add to the initial estimate"
        )
    if weak:
        dirs = "; ".join(", ".join(f"{c:+.3f}" for c in w) for w in weak)
        run.warnings.append(
            f"the shadows determine only {3 - len(weak)} of 3 directions; along ({dirs}) they "
            f"carry less than {WEAK_RATIO:g}× the initial covariance's information, and the "
            "position there leans on the initial estimate"
        )
    zb = float(np.linalg.norm(fine.A_inv @ (x - x0)))
    why = (
        f"refined from {done['edge_groups']} shadow-edge groups: objective "
        f"{done['objective_before']:.4g} -> {done['objective_after']:.4g}, "
        f"moved {np.linalg.norm(x - x0) * 100:.1f} cm ({zb:.2f}σ); {3 - len(weak)} of 3 "
        "directions determined by the shadows"
    )
    logger.info("light refinement: %s", why)
    return LightRefinement(
        position=x, covariance=at_least_both(cov, boot), converged=True, why=why,
        fisher_covariance=cov, bootstrap_covariance=boot,
        reduced_chi2=float(chi[fine.active].sum()) / fine.dof,
        information_ratio=q.ratio, information_axes=q.axes.T,
        determined_directions=3 - len(weak), weak_directions=np.array(weak).reshape(-1, 3),
        warnings=tuple(run.warnings), **done,
    )  # fmt: skip


def refine_light_position(
    initial_position: np.ndarray,
    covariance: np.ndarray,
    views: list[tuple[ViewCamera, np.ndarray]],
    caster: RayCaster,
    mesh: PolygonMesh,
    light_extent: np.ndarray | None = None,
    annotations: list | None = None,
    rng: np.random.Generator | None = None,
    options: RefineOptions | None = None,
) -> LightRefinement:
    """The light position whose predicted shadows best explain the HDR photographs.

    Parameters
    ----------
    initial_position : float (3,), world metres (e.g. the annotation fit)
    covariance : float (3, 3), m², positive definite: its ``search_sigma`` ellipsoid is the
        search region, and it is the prior
    views : [(camera, hdr)], hdr float (H, W, 3) linear radiance matching the camera
    caster : the scene geometry (Embree), built over ``mesh``'s vertices and faces
    mesh : the same geometry with its polygons (the groups are per polygon)
    light_extent : float (3,) metres, the light's axis-aligned box, or None (a point)
    annotations : one entry per view: None, or shadow pixels near which to look, as an
        (k, 2) array of points or a list of (k, 2) polylines (a shadow edge's two pixels)
    rng : region sampling, pixel subsets, bootstrap (None: seed 0)
    options : :class:`RefineOptions`

    Returns
    -------
    LightRefinement; on failure the initial position and covariance, ``converged=False``,
    and ``why``.

    Raises
    ------
    LightRefineError
        Malformed position, covariance, views, extent or annotations.
    """
    opt = options or RefineOptions()
    rng = rng if rng is not None else np.random.default_rng(0)
    x0, C0, A, extent, annotated = _check(
        initial_position, covariance, views, light_extent, annotations
    )
    run = _Run(x0, C0, A, opt)

    obj, anchor = _choose_pixels(run, (views, caster, mesh), annotated, extent, rng)
    if obj is None:
        return run.failed(
            "no pixel's predicted direct light changes within the initial "
            f"{opt.search_sigma:g}σ ellipsoid and no annotated window: no shadow boundary to use"
        )
    fine = obj.fine

    # Coarse grid; Nelder-Mead from its best points, on until it settles
    grid = coarse_grid(obj.coarse, anchor, caster, opt.search_sigma)
    x = best_start(fine, grid, opt)
    if edge_groups(fine, x, opt.edge_chi2)[0] == 0:  # fail fast: nothing to refine on
        run.done.update(obj.cost(), best_position=x)
        return run.failed(no_edges(fine, x, opt.edge_chi2))
    x, settled = settle(fine, x, obj.groups, opt, run.warnings)

    # The shadows' Fisher information there; the posterior minimum along weak directions
    post = posterior_at(fine, x, opt)
    x = post[0].x
    logger.info("light refinement: the search ends at %s m", np.round(x, 4).tolist())
    before, after = fine(x0), fine(x)
    run.done.update(obj.cost(), objective_before=before, objective_after=after, best_position=x)

    # Is there a shadow edge in the photograph, and is the objective informative?
    edges, chi = edge_groups(fine, x, opt.edge_chi2)
    run.done["edge_groups"] = edges
    if edges == 0:
        return run.failed(no_edges(fine, x, opt.edge_chi2))
    zb = float(np.linalg.norm(fine.A_inv @ (x - x0)))
    why = _distrust(run, grid.spread, settled, zb)
    if why is not None:
        return run.failed(why)
    return _answer(run, fine, post, chi, rng)
