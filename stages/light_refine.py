"""Photometric refinement of the light position from the shadows in the HDR photographs.

Grosch, Müller, Kresse 2003 (section 2.4) fit the light to a few annotated shadow lines and
planes (:mod:`stages.light_fit`); with half-pixel annotation noise on short shadows that is
good to ~0.1-0.3 m. The photograph holds every pixel of every shadow boundary; this module
finds the light position whose predicted shadows best explain the photographs.

1. *Pixels*: those whose predicted direct light changes for lights sampled in the initial
   ``search_sigma`` ellipsoid, plus windows around annotated shadow pixels (and along the
   segments between them), dilated; pixels straddling two polygons are dropped. They are
   grouped by (view, polygon, square tile). Candidate lights stay in the free space of the
   start, pulled back before the first surface (never behind a wall or inside a box); a start
   that lights few pixels (above the ceiling) is replaced by the nearest sample that does.
2. *Prediction*: ``G(x) = A_lit(x) cos⁺θ / r²`` per pixel, ``A_lit`` the lit fraction of the
   pixel's square (a box pixel filter), exact for a straight shadow edge: the corners and the
   centre are tested with Embree occlusion rays, the sides whose corners differ multisected
   to 1/4096 px, the lit polygon's area taken (shoelace), and squares holding a shadow corner
   split 2×2 (twice): those a straight edge contradicts, and those within a pixel of where a
   mesh vertex's shadow falls (rays from the light past every vertex). So ``χ²`` is
   continuous in ``x``. A light box (``light_extent``) whose penumbra would reach a pixel is
   four points with the box's second moments (a narrower one moves no fitted edge).
3. *Observation model*, per group: ``L ≈ G (a0 + a1 u + a2 v) + (b0 + b1 u + b2 v)`` (RGB
   mean radiance; unknown local intensity × reflectance and indirect light, both smooth: what
   absorbs textures, the luminaire's profile and interreflections). ``χ²(x)`` is the
   noise-weighted residual sum of squares after the least-squares fit of those six (variable
   projection), summed over groups; ``σ_g`` is the photograph's own pixel noise (median
   second difference). The objective is ``χ²/s0² + zᵀz``: ``z`` the offset whitened by the
   initial covariance (the prior), ``s0²`` the reduced chi-square, floored at 1.
4. *Search*: a grid of spacing σ/2 in the ellipsoid, at pixel centres (binary visibility),
   with ``coarse_tile_px`` tiles (a wide basin); short Nelder-Mead runs on the fine objective,
   in the prior's whitened frame, from its three best points 1.5σ apart; the best goes on,
   and once more with the noise scale ``s0²`` set there; groups inconsistent with a shadow
   (lit side darker, or misfit far beyond the rest) are dropped and it runs again.
5. *Uncertainty*: a quadratic fitted to χ² on a 3×3×3 design of ±8σ (re-scaled until the
   fit agrees with its design), giving the posterior covariance ``(½ ∇²χ²/s0² + C0⁻¹)⁻¹``, and
   a bootstrap over the groups (edge segments); the reported covariance is at least both in
   every direction. In the prior's whitened frame, directions where the shadows carry less
   than ``WEAK_RATIO`` × the prior's information are left to the prior (its curvature and
   gradient alone) and reported: e.g. when only the edges cast from one box corner are
   visible, they are planes through the line from that corner to the light, and along that
   line the light stays where the initial estimate puts it.

Failures return the initial position, ``converged=False`` and the reason: no predicted shadow
boundary, no significant shadow edge in the photographs, a flat objective, a search that
does not settle, a best point beyond the search region, or no direction determined.

=====================  ==================================================================
``tile_px``            group size of the refinement, pixels (square tiles per polygon)
``coarse_tile_px``     group size of the coarse grid search, pixels
``window_px``          half-size of the windows around annotated pixels, pixels
``dilate_px``          dilation of the region where the predicted light changes, pixels
``region_samples``     light positions sampled in the ellipsoid to find that region
``search_sigma``       radius of the search region, in initial standard deviations
``min_step_m``         smallest half-width of the curvature design, metres
``edge_chi2``          χ² drop (vs. the smooth-only model) a group needs to count as an edge
``bootstrap``          bootstrap replicates over groups (0: none)
``max_pixels``         cap on the pixels used (a random subset of tiles beyond it)
``max_evaluations``    Nelder-Mead's budget of objective evaluations per run

Cost: on the 320 × 240 test rooms (1-3 k pixels), ~1300 objective evaluations, 15-30 M rays,
4-9 s on 2 cores; it grows with the pixels near shadows (``max_pixels``) and with the mesh's
vertices (one ray each per evaluation).
=====================  ==================================================================
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from stages.cameras import ViewCamera
from stages.mesh_io import PolygonMesh
from stages.raycast import RayCaster, offset_origins

logger = logging.getLogger(__name__)

RAY_EPS_M = 1e-4
"""Shadow-ray origins are moved this far off their surface, and stop this short of the light."""
PARAMS = 6
"""Coefficients of the per-group observation model (G·(1, u, v) and (1, u, v))."""
MIN_GROUP_PIXELS = 3 * PARAMS
MIN_SIDE_PIXELS = 3
"""An edge group has at least this many predicted-lit and predicted-shadowed pixels."""
OUTLIER_FACTOR = 8.0
"""A group whose reduced chi-square exceeds this × the median is dropped as unmodelled."""
CORNERS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
"""A pixel's corners around it, offsets from its centre in pixels."""
SECTION_POINTS, SECTION_ROUNDS = 15, 3
"""A shadow edge on a pixel side is located by 3 rounds of 15 points: to 16⁻³ = 1/4096 px."""
CHORD_PROBE = 0.05
"""A square's edge counts as straight when points this far (× the side) either side of the
chord between its crossings (at ¼, ½, ¾) are lit and shadowed as the chord says."""
BOX_SAMPLES = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / (2 * math.sqrt(3))
"""Light-box samples (× extent): zero mean, the uniform box's variance extent²/12 per axis."""
REGION_PIXELS = 200_000
"""The region where the light may change is found on at most this many pixels per view (every
stride-th pixel of a larger photo, the region then dilated by a stride)."""
PENUMBRA_PX = 1.0
"""The light box is sampled when its penumbra (90th percentile at the start) reaches this many
pixels; a narrower one, symmetric about the point light's edge, moves no fitted edge."""
NM_FATOL = 0.2
"""Nelder-Mead stops when its simplex spans less than this of the objective (σ² units)."""
GRID_STEP = 0.5
"""Spacing of the coarse grid, in initial σ."""
STARTS, START_DISTANCE, START_EVALUATIONS = 3, 1.5, 40
"""Nelder-Mead starts from the best grid points at least ``START_DISTANCE`` σ apart, each for
``START_EVALUATIONS``; the best one goes on."""
WEAK_RATIO = 25.0
"""A direction is determined by the shadows when they carry at least this × the prior's
information along it (σ at most a fifth of the prior's); weaker ones are left to the prior."""
DESIGN_SIGMA = 8.0
"""Half-width of the curvature design in posterior σ (Δχ² ≈ 64 s0² at its edge, far above
the objective's kinks where a square's subdivision changes)."""
DESIGN_ROUNDS = 8
FLAT_CHI2 = 25.0
"""The objective is flat when the whole search region spans less than this (χ² units)."""
TRIM, TRIM_FACTOR = 0.95, 0.8771091946780277
"""Bootstrap: the fraction of replicates kept (by Mahalanobis distance), and the variance
factor of a 3D Gaussian so truncated (E[χ²₃ | χ²₃ < q₀.₉₅] / 3)."""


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
    search_sigma: float = 3.0
    min_step_m: float = 0.003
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
    curvature_covariance, bootstrap_covariance : the two uncertainty estimates, m² (None where
        not computed)
    reduced_chi2 : χ²/dof at the best position (1 for a perfect model and noise estimate)
    determined_directions : how many of the 3 directions the shadows determine better than
        the initial covariance; ``weak_directions`` (k, 3): world unit vectors of the others
        (along them the position stays the initial estimate's)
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
    curvature_covariance: np.ndarray | None = None
    bootstrap_covariance: np.ndarray | None = None
    reduced_chi2: float = math.nan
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
            "determined_directions": int(self.determined_directions),
            "weak_directions": [[float(c) for c in w] for w in self.weak_directions],
            "curvature_covariance_m2": mat(self.curvature_covariance),
            "bootstrap_covariance_m2": mat(self.bootstrap_covariance),
            "rays_cast": int(self.rays_cast),
            "evaluations": int(self.evaluations),
            "warnings": list(self.warnings),
        }


# ---------------------------------------------------------------------------------------------
# Geometry: surface points, visibility, the lit fraction of a pixel


def _surface(cam: ViewCamera, pixels: np.ndarray, caster: RayCaster, face_polygon: np.ndarray):
    """First hits of pixel rays: points (N,3), camera-side unit normals (N,3), polygon (N,)
    (-1 on a miss)."""
    origins, dirs = cam.pixel_rays(pixels)
    hits = caster.intersect(origins, dirs)
    polygon = np.where(hits.hit, face_polygon[np.maximum(hits.prim_id, 0)], -1)
    points = origins + np.where(hits.hit, hits.t, 0.0)[:, None] * dirs
    normals = caster.face_normals[np.maximum(hits.prim_id, 0)]
    normals = np.where((np.einsum("ij,ij->i", normals, dirs) > 0)[:, None], -normals, normals)
    return points, normals, polygon


def _visible(origins: np.ndarray, lights: np.ndarray, caster: RayCaster) -> np.ndarray:
    """bool (M,): nothing between the (offset) surface points and the lights, (M,3) each."""
    d = lights - origins
    r = np.linalg.norm(d, axis=1)
    return ~caster.occluded(origins, d, 0.0, np.maximum(r - RAY_EPS_M, 0.0))


def _shading(centres: np.ndarray, normals: np.ndarray, light: np.ndarray) -> np.ndarray:
    """cos⁺θ / r² (N,) at the pixel centres for one light position, m⁻²."""
    d = light - centres
    r2 = np.einsum("ij,ij->i", d, d)
    return np.maximum(np.einsum("ij,ij->i", normals, d), 0.0) / r2**1.5


def _bilinear(st: np.ndarray) -> np.ndarray:
    """Weights (..., 4) of a square's corners (``CORNERS`` order) at offsets ``st`` (..., 2)
    from its centre, in units of its side."""
    s, t = st[..., 0] + 0.5, st[..., 1] + 0.5
    return np.stack([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t], -1)


def _subdivide(corners: np.ndarray) -> np.ndarray:
    """The 2×2 sub-squares (4M, 4, 3) of squares (M, 4, 3) (corners in ``CORNERS`` order),
    bilinear on the surface (a pixel's footprint is planar)."""
    child = np.array([0.5 * CORNERS + 0.5 * c for c in CORNERS])  # (4 children, 4 corners, 2)
    return np.einsum("kcp,mpx->mkcx", _bilinear(child), corners).reshape(-1, 4, 3)


def _lit_fraction(
    corners: np.ndarray,
    lights: np.ndarray,
    caster: RayCaster,
    depth: int = 2,
    force: np.ndarray | None = None,
):
    """Lit fraction (M,) of squares on the surface whose corners are ``corners`` (M, 4, 3)
    (offset surface points, ``CORNERS`` order), each for its point light ``lights`` (M, 3);
    and the rays cast.

    The corners and the centre are tested, sides whose corners differ multisected to the
    shadow edge, and the lit polygon's area taken: exact for a straight edge. A square where
    the centre or probes either side of the chord contradict a straight edge (a shadow corner
    inside it), or with more than two crossed sides, is split 2×2, ``depth`` times; squares
    where ``force`` (M,) is set are split at every level (the caller knows a shadow corner is
    near: one poking through a side, missing the centre, is not seen otherwise).
    """
    n = len(corners)
    force = np.zeros(n, dtype=bool) if force is None else force
    tests = np.concatenate([corners.reshape(-1, 3), corners.mean(axis=1)])
    seen = _visible(tests, np.concatenate([np.repeat(lights, 4, axis=0), lights]), caster)
    lit, mid = seen[: 4 * n].reshape(n, 4), seen[4 * n :]
    cross = lit != np.roll(lit, -1, axis=1)  # side k: from corner k to corner k + 1
    rows, side = np.nonzero(cross)
    p0, p1 = corners[rows, side], corners[rows, (side + 1) % 4]
    # Multisect the sides whose corners differ, to the shadow edge (its first crossing)
    lo, hi, state, at = np.zeros(len(rows)), np.ones(len(rows)), lit[rows, side], lights[rows]
    steps = np.arange(1, SECTION_POINTS + 1) / (SECTION_POINTS + 1)
    for _ in range(SECTION_ROUNDS if len(rows) else 0):
        t = lo[:, None] + (hi - lo)[:, None] * steps  # (S, K)
        p = p0[:, None] + t[..., None] * (p1 - p0)[:, None]
        seen = _visible(p.reshape(-1, 3), np.repeat(at, SECTION_POINTS, axis=0), caster)
        differ = seen.reshape(t.shape) != state[:, None]
        j = np.where(differ.any(axis=1), np.argmax(differ, axis=1), SECTION_POINTS)
        grid = np.concatenate([lo[:, None], t, hi[:, None]], axis=1)
        lo, hi = grid[np.arange(len(j)), j], grid[np.arange(len(j)), j + 1]
    rays = 5 * n + SECTION_ROUNDS * SECTION_POINTS * len(rows)
    frac = lit.all(axis=1).astype(np.float64)
    split = ~cross.any(axis=1) & (mid != lit[:, 0])
    edge = np.flatnonzero(cross.any(axis=1))
    if len(edge):
        # The lit polygon: lit corners and edge points in order around the square (shoelace)
        t = np.zeros((n, 4))
        t[rows, side] = 0.5 * (lo + hi)
        at_cross = CORNERS + t[edge][..., None] * (np.roll(CORNERS, -1, axis=0) - CORNERS)
        verts = np.stack([np.broadcast_to(CORNERS, at_cross.shape), at_cross], 2).reshape(-1, 8, 2)
        valid = np.stack([lit[edge], cross[edge]], 2).reshape(-1, 8)
        order = np.argsort(~valid, axis=1, kind="stable")
        v = np.take_along_axis(verts, order[..., None], axis=1)
        count = valid.sum(axis=1, keepdims=True)
        j = np.arange(8)[None]
        w = np.take_along_axis(v, np.where(j + 1 < count, j + 1, 0)[..., None], axis=1)
        term = np.where(j < count, v[..., 0] * w[..., 1] - w[..., 0] * v[..., 1], 0.0)
        frac[edge] = np.clip(0.5 * np.abs(term.sum(axis=1)), 0.0, 1.0)
        # Is the edge straight? The centre, and points either side of the chord's middle
        two = np.flatnonzero(cross[edge].sum(axis=1) == 2)
        first = np.argsort(~cross[edge][two], axis=1, kind="stable")[:, :2]
        a, b = (np.take_along_axis(at_cross[two], first[:, k, None, None], 1)[:, 0] for k in (0, 1))
        ab = b - a
        lit_corner = CORNERS[np.argmax(lit[edge][two], axis=1)]

        def lit_side(p):  # does the straight edge put p on the lit corner's side?
            cr = lambda q: ab[:, 0] * (q - a)[:, 1] - ab[:, 1] * (q - a)[:, 0]  # noqa: E731
            return np.sign(cr(p)) == np.sign(cr(lit_corner))

        normal = np.stack([-ab[:, 1], ab[:, 0]], 1) / np.linalg.norm(ab, axis=1, keepdims=True)
        probes = [a + f * ab + k * CHORD_PROBE * normal for f in (0.25, 0.5, 0.75) for k in (-1, 1)]
        sq = corners[edge[two]]
        pts = np.concatenate([np.einsum("mc,mcx->mx", _bilinear(p), sq) for p in probes])
        at = np.tile(lights[edge[two]], (len(probes), 1))
        seen = _visible(pts, at, caster).reshape(len(probes), -1)
        rays += seen.size
        ok = lit_side(np.zeros_like(a)) == mid[edge[two]]
        for p, s in zip(probes, seen, strict=True):
            ok &= lit_side(p) == s
        split[edge] = True
        split[edge[two]] = ~ok
    split |= force
    if depth and split.any():
        sub, more = _lit_fraction(
            _subdivide(corners[split]), np.repeat(lights[split], 4, axis=0), caster, depth - 1,
            np.repeat(force[split], 4),
        )  # fmt: skip
        frac[split] = sub.reshape(-1, 4).mean(axis=1)
        rays += more
    return frac, rays


def _reachable(x0: np.ndarray, points: np.ndarray, caster: RayCaster) -> np.ndarray:
    """``points`` (M,3) pulled back towards ``x0`` to just before the first surface between."""
    d = points - x0
    r = np.linalg.norm(d, axis=1)
    out, move = points.copy(), r > 2 * RAY_EPS_M
    if move.any():
        hits = caster.intersect(np.broadcast_to(x0, d[move].shape), d[move], 0.0, r[move])
        t = np.where(hits.hit, np.maximum(hits.t - 10 * RAY_EPS_M, 0.0), r[move])
        out[move] = x0 + d[move] / r[move, None] * t[:, None]
    return out


# ---------------------------------------------------------------------------------------------
# Pixels near the shadows


@dataclass
class _Pixels:
    """The pixels of the objective, all views pooled (N pixels)."""

    view: np.ndarray  # (N,) int
    uv: np.ndarray  # (N, 2) pixel centre, pixels
    polygon: np.ndarray  # (N,) int
    L: np.ndarray  # (N,) observed radiance, RGB mean, photo units
    noise: np.ndarray  # (N, 2) |second differences| / sqrt(1.5) along v and u (NaN: none)
    centre: np.ndarray  # (N, 3) offset surface point of the pixel centre, metres
    normal: np.ndarray  # (N, 3) camera-side unit normal
    corners: np.ndarray  # (N, 4, 3) offset surface points of the pixel corners, metres


def _annotation_mask(shape, polylines, half: int) -> np.ndarray:
    """Pixels within ``half`` of annotated pixels and of the segments between them."""
    mask = np.zeros(shape, dtype=bool)
    for line in polylines:
        pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
        dense = [pts[:1]]
        for p, q in zip(pts[:-1], pts[1:], strict=True):
            steps = np.linspace(0, 1, max(2, int(np.ceil(np.linalg.norm(q - p))) + 1))[1:]
            dense.append(p + steps[:, None] * (q - p))
        for u, v in np.concatenate(dense):
            i, j = int(v), int(u)
            mask[
                max(i - half, 0) : max(i + half + 1, 0), max(j - half, 0) : max(j + half + 1, 0)
            ] = 1
    return mask


def _noise_map(radiance: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(H, W, 2): |L - (L₋ + L₊)/2| / sqrt(1.5) along v and u within one polygon (NaN where a
    neighbour is missing or on another polygon); its median estimates the pixel noise."""
    out = np.full(radiance.shape + (2,), np.nan)
    for axis in (0, 1):
        lo, hi = np.roll(radiance, 1, axis), np.roll(radiance, -1, axis)
        ok = (np.roll(polygon, 1, axis) == polygon) & (np.roll(polygon, -1, axis) == polygon)
        ok &= polygon >= 0
        border = np.zeros_like(ok)
        (border[[0, -1], :] if axis == 0 else border[:, [0, -1]]).fill(True)
        ok &= ~border
        out[..., axis] = np.where(ok, np.abs(radiance - 0.5 * (lo + hi)) / math.sqrt(1.5), np.nan)
    return out


def _select_pixels(views, caster, mesh, x0, A, annotations, opt, rng):
    """The pixels near the shadows (step 1), or None; the anchor of the free space; the rays.

    The anchor is x0, unless x0 lights less than half as many pixels as the best light
    sampled in the ellipsoid (it lies behind a wall or above the ceiling): then the sample
    nearest to x0 (whitened) that lights at least that many.
    """
    from scipy import ndimage

    r = opt.search_sigma
    z = rng.normal(size=(opt.region_samples, 3))
    z *= r * rng.uniform(size=(len(z), 1)) ** (1 / 3) / np.linalg.norm(z, axis=1)[:, None]
    z = np.concatenate([np.zeros((1, 3)), np.eye(3) * r, -np.eye(3) * r, z])
    probe = np.stack(np.meshgrid([-0.5, 0.0, 0.5], [-0.5, 0.0, 0.5]), -1).reshape(-1, 2)
    rays, surfaces = 0, []
    for cam, _ in views:
        centres = cam.pixel_centers()
        points, normals, polygon = _surface(cam, centres, caster, mesh.face_polygon)
        # Where the light may change is found on every stride-th pixel of a large photo
        stride = max(1, math.ceil(math.sqrt(cam.width * cam.height / REGION_PIXELS)))
        u, v = np.floor(centres).astype(np.int64).T
        hit = np.flatnonzero((polygon >= 0) & (u % stride == 0) & (v % stride == 0))
        surfaces.append((stride, points, normals, polygon, hit,
                         offset_origins(points[hit], normals[hit], RAY_EPS_M)))  # fmt: skip
        rays += len(centres)

    def lit_by(lights):  # per view: bool (lights, sampled pixels)
        out = []
        for _, _, normals, _, hit, origins in surfaces:
            lit = np.zeros((len(lights), len(hit)), dtype=bool)
            for j, light in enumerate(lights):
                lit[j] = _shading(origins, normals[hit], light) > 0
                lit[j] &= _visible(origins, np.broadcast_to(light, origins.shape), caster)
            out.append(lit)
        return out

    # The anchor, then lights in the search region kept in its free space
    lit = lit_by(x0 + z @ A.T)
    count = sum(v.sum(axis=1) for v in lit)
    enough = np.flatnonzero(count >= 0.5 * count.max())
    anchor = x0 + z[enough[np.argmin(np.linalg.norm(z[enough], axis=1))]] @ A.T
    lit = lit_by(_reachable(anchor, x0 + z @ A.T, caster))
    rays += 2 * sum(v.size for v in lit)
    chunks = []
    for k, (cam, hdr) in enumerate(views):
        h, w = cam.height, cam.width
        stride, points, normals, polygon, hit, _ = surfaces[k]
        centres = cam.pixel_centers()

        # Where the predicted direct light changes for lights in the ellipsoid (dilated)
        coarse = np.zeros((-(-h // stride), -(-w // stride)), dtype=bool)
        coarse[hit // w // stride, hit % w // stride] = lit[k].any(axis=0) & ~lit[k].all(axis=0)
        grow = -(-opt.dilate_px // stride) + (stride > 1)
        coarse = ndimage.binary_dilation(coarse, iterations=grow) if grow else coarse
        region = coarse[np.arange(h)[:, None] // stride, np.arange(w)[None] // stride]
        if annotations is not None and annotations[k] is not None:
            region |= _annotation_mask((h, w), annotations[k], opt.window_px)
        idx = np.flatnonzero(region.ravel() & (polygon >= 0))
        if not len(idx):
            continue

        # Keep the pixels whose corners, side midpoints and centre see one polygon
        sp, sn, spoly = _surface(cam, (centres[idx][:, None] + probe).reshape(-1, 2), caster,
                                 mesh.face_polygon)  # fmt: skip
        rays += len(sp)
        same = np.all(spoly.reshape(len(idx), 9) == polygon[idx][:, None], axis=1)
        rows = [int(np.flatnonzero(np.all(probe == c, axis=1))[0]) for c in CORNERS]
        sp, sn = (a.reshape(len(idx), 9, 3)[same][:, rows] for a in (sp, sn))
        idx = idx[same]
        radiance = np.asarray(hdr, dtype=np.float64).mean(axis=2)
        chunks.append(dict(
            view=np.full(len(idx), k), uv=centres[idx], polygon=polygon[idx],
            L=radiance.ravel()[idx],
            noise=_noise_map(radiance, polygon.reshape(h, w)).reshape(-1, 2)[idx],
            centre=offset_origins(points[idx], normals[idx], RAY_EPS_M), normal=normals[idx],
            corners=offset_origins(
                sp.reshape(-1, 3), sn.reshape(-1, 3), RAY_EPS_M).reshape(sp.shape),
        ))  # fmt: skip
    if not chunks or not sum(len(c["view"]) for c in chunks):
        return None, anchor, rays
    cat = {key: np.concatenate([c[key] for c in chunks]) for key in chunks[0]}
    if len(cat["view"]) > opt.max_pixels:  # too many: a random subset of tiles
        keys = np.stack([cat["view"], *np.floor(cat["uv"].T / opt.tile_px)], axis=1)
        tiles = np.unique(keys, axis=0, return_inverse=True)[1].ravel()
        counts = np.bincount(tiles)
        order = rng.permutation(len(counts))
        keep = np.isin(tiles, order[np.cumsum(counts[order]) <= opt.max_pixels])
        cat = {key: value[keep] for key, value in cat.items()}
    return _Pixels(**cat), anchor, rays


def _penumbra_px(pix: _Pixels, light: np.ndarray, extent: np.ndarray, caster) -> float:
    """90th percentile over the shadowed pixels of the penumbra a light box of ``extent`` at
    ``light`` casts, in pixels: extent × (occluder to surface) / (light to occluder) over the
    pixel's footprint."""
    d = light - pix.centre
    r = np.linalg.norm(d, axis=1)
    hits = caster.intersect(pix.centre, d, 0.0, r - RAY_EPS_M)
    if not hits.hit.any():
        return 0.0
    t = hits.t[hits.hit].astype(np.float64)
    c = pix.corners[hits.hit]
    footprint = np.sqrt(np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 3] - c[:, 0]), axis=1))
    width = float(extent.max()) * t / np.maximum(r[hits.hit] - t, 1e-9)
    return float(np.percentile(width / np.maximum(footprint, 1e-12), 90))


# ---------------------------------------------------------------------------------------------
# Groups and the objective


@dataclass
class _Grouping:
    """Pixels grouped by (view, polygon, tile); groups too small are left out (group -1)."""

    group: np.ndarray  # (N,) int, -1: not used
    n: int
    uv: np.ndarray  # (N, 2) position in the tile, in [-1, 1]
    L: np.ndarray  # (N,) radiance / the group's scale (its 90th percentile)
    sigma: np.ndarray  # (n,) pixel noise in the same units
    size: np.ndarray  # (n,) pixels per group


def _grouping(pix: _Pixels, tile: int) -> _Grouping:
    t = np.floor(pix.uv / tile)
    keys = np.stack([pix.view, pix.polygon, t[:, 0], t[:, 1]], axis=1)
    _, group, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    group, ok = group.ravel(), counts[group.ravel()] >= MIN_GROUP_PIXELS
    out = np.full(len(group), -1)
    out[ok] = np.unique(group[ok], return_inverse=True)[1].ravel()
    n = int(out.max()) + 1
    size = np.bincount(out[ok], minlength=n)
    order = np.argsort(np.where(ok, out, n), kind="stable")[: ok.sum()]
    spans = [order[a:b] for a, b in itertools.pairwise(np.concatenate([[0], np.cumsum(size)]))]
    scale = np.maximum([np.percentile(pix.L[s], 90) for s in spans], 1e-30)
    sigma = np.array([np.nanmedian(pix.noise[s]) if np.isfinite(pix.noise[s]).any() else np.nan
                      for s in spans]) / scale  # fmt: skip
    floor = 0.25 * np.nanmedian(sigma) if np.isfinite(sigma).any() else 1e-3
    sigma = np.maximum(np.where(np.isfinite(sigma), sigma, floor), max(floor, 1e-6))
    L = np.where(ok, pix.L / scale[np.maximum(out, 0)], 0.0)
    return _Grouping(out, n, (pix.uv - (t + 0.5) * tile) / (0.5 * tile), L, sigma, size)


class _Objective:
    """χ²(x) per group; ``fine``: lit fractions of the pixel squares (and the light box's
    samples ``offsets``), else binary visibility of the pixel centres from the point x.
    ``__call__`` is χ²/s0² of the active groups + the prior."""

    def __init__(self, pix, grouping, fine, offsets, caster, x0, A, anchor, cams, vertices):
        self.gr, self.fine, self.caster, self.x0, self.A = grouping, fine, caster, x0, A
        self.cams, self.vertices = cams, vertices  # where shadow corners can come from
        self.width = max(c.width for c in cams)
        self.raster = max(c.width * c.height for c in cams)
        self.A_inv, self.anchor = np.linalg.inv(A), anchor  # lights stay in anchor's free space
        used = grouping.group >= 0
        self.centre, self.normal, self.corners = (
            pix.centre[used],
            pix.normal[used],
            pix.corners[used],
        )
        self.group, self.L, self.uv = grouping.group[used], grouping.L[used], grouping.uv[used]
        u, v = np.floor(pix.uv[used]).astype(np.int64).T
        self.key = pix.view[used] * self.raster + v * self.width + u  # (view, pixel)
        self.offsets = offsets if fine else np.zeros((1, 3))
        s0 = _shading(self.centre, self.normal, x0)
        self.g_ref = float(np.median(s0[s0 > 0])) if (s0 > 0).any() else 1.0
        self.active = np.ones(grouping.n, dtype=bool)
        self.s0_sq = 1.0
        self.rays = self.evaluations = 0

    @property
    def pixels(self) -> int:
        return int(np.sum(self.active[self.group]))

    @property
    def dof(self) -> int:
        return max(self.pixels - PARAMS * int(self.active.sum()) - 3, 1)

    def predicted(self, xs: np.ndarray) -> np.ndarray:
        """G (K, N) at light positions xs (K, 3), in units of its median cos⁺θ/r² at the start
        (all K, and the light box's samples, in the same ray batches)."""
        xs = np.atleast_2d(xs)
        self.evaluations += len(xs)
        shade = np.stack([_shading(self.centre, self.normal, x) for x in xs]) / self.g_ref
        k, i = np.nonzero(shade > 0)
        m = len(self.offsets)
        lights = (xs[k][:, None, :] + self.offsets[None]).reshape(-1, 3)
        if self.fine:
            near = np.repeat(self._near_vertex_shadows(xs, k, i), m)
            frac, n = _lit_fraction(
                np.repeat(self.corners[i], m, axis=0), lights, self.caster, force=near
            )
        else:
            frac, n = (
                _visible(np.repeat(self.centre[i], m, axis=0), lights, self.caster),
                len(lights),
            )
        lit = np.zeros(shade.shape)
        lit[k, i] = frac.reshape(-1, m).mean(axis=1)
        self.rays += n
        return lit * shade

    def _near_vertex_shadows(self, xs: np.ndarray, k: np.ndarray, i: np.ndarray) -> np.ndarray:
        """bool (len(k),): is pixel i within a pixel of where light xs[k] casts the shadow of
        a mesh vertex (a shadow corner)? Rays from the light past every vertex, projected."""
        n_v = len(self.vertices)
        origin = np.repeat(xs, n_v, axis=0)
        d = np.tile(self.vertices, (len(xs), 1)) - origin
        hits = self.caster.intersect(origin, d, np.linalg.norm(d, axis=1) + RAY_EPS_M)
        self.rays += len(d)
        points, which = hits.points(origin, d)[hits.hit], np.flatnonzero(hits.hit) // n_v
        keys = []
        for view, cam in enumerate(self.cams):
            px, depth = cam.project(points)
            inside = (depth > 0) & np.all(np.isfinite(px), axis=1)
            u, v = np.floor(px[inside]).astype(np.int64).T
            for du, dv in itertools.product((-1, 0, 1), repeat=2):
                ok = (u + du >= 0) & (u + du < cam.width) & (v + dv >= 0) & (v + dv < cam.height)
                pixel = view * self.raster + (v + dv) * self.width + (u + du)
                keys.append((which[inside] * len(self.cams) * self.raster + pixel)[ok])
        keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
        return np.isin(k * len(self.cams) * self.raster + self.key[i], keys)

    def per_group(self, xs: np.ndarray, details: bool = False):
        """χ² per group (K, n) at light positions xs (K, 3) (or (n,) for one (3,)); with
        ``details`` (one position) also the smooth-only χ², the predicted-lit and -shadowed
        pixel counts and the observed lit-minus-shadowed contrast per group."""
        n, u, v = self.gr.n, self.uv[:, 0], self.uv[:, 1]
        out = []
        for G in self.predicted(xs):
            cols = np.stack([G, G * u, G * v, np.ones_like(G), u, v], axis=1)
            out.append(_projection_residual(cols, self.L, self.group, n) / self.gr.sigma**2)
        chi = out[0] if np.ndim(xs) == 1 else np.array(out)
        if not details:
            return chi
        chi0 = _projection_residual(cols[:, 3:], self.L, self.group, n) / self.gr.sigma**2
        lit = G > 0.02 * max(G.max(), 1e-300)
        n1, n0 = np.bincount(self.group, lit, n), np.bincount(self.group, ~lit, n)
        with np.errstate(invalid="ignore", divide="ignore"):
            contrast = (np.bincount(self.group, self.L * lit, n) / n1
                        - np.bincount(self.group, self.L * ~lit, n) / n0)  # fmt: skip
        return chi, chi0, n1, n0, contrast

    def prior(self, x: np.ndarray) -> float:
        z = self.A_inv @ (x - self.x0)
        return float(z @ z)

    def __call__(self, x: np.ndarray) -> float:
        """χ²/s0² of the active groups + prior; inf where x is not in the anchor's free space."""
        d = x - self.anchor
        r = float(np.linalg.norm(d))
        if r > 2 * RAY_EPS_M and self.caster.occluded(self.anchor[None], d[None], 0.0, r)[0]:
            return math.inf
        return float(self.per_group(x)[self.active].sum()) / self.s0_sq + self.prior(x)


def _projection_residual(cols, L, group, n_groups) -> np.ndarray:
    """min_c |L - cols c|² per group (n_groups,), normal equations with a pseudo-inverse."""
    p = cols.shape[1]
    M = np.zeros((n_groups, p, p))
    for i, j in itertools.combinations_with_replacement(range(p), 2):
        M[:, i, j] = M[:, j, i] = np.bincount(group, cols[:, i] * cols[:, j], n_groups)
    c = np.stack([np.bincount(group, cols[:, i] * L, n_groups) for i in range(p)], axis=1)
    lam, V = np.linalg.eigh(M)
    ok = lam > 1e-9 * np.maximum(lam[:, -1:], 1e-300)
    proj = np.einsum("gij,gi->gj", V, c)
    explained = np.sum(np.where(ok, proj**2 / np.where(ok, lam, 1.0), 0.0), axis=1)
    return np.maximum(np.bincount(group, L * L, n_groups) - explained, 0.0)


# ---------------------------------------------------------------------------------------------
# Local search, curvature and the bootstrap


def _nelder_mead(f: _Objective, x: np.ndarray, scale: float, opt, budget: int | None = None):
    """Nelder-Mead on ``f`` from x in the prior's whitened frame (initial simplex ``scale`` σ
    along its axes); the minimum, its value and whether it converged within the budget."""
    from scipy.optimize import minimize

    z0 = f.A_inv @ (x - f.x0)
    xatol = 0.05 * opt.min_step_m / float(np.linalg.norm(f.A, axis=0).max())
    res = minimize(
        lambda z: f(f.x0 + f.A @ z), z0, method="Nelder-Mead",
        options=dict(initial_simplex=z0 + scale * np.vstack([np.zeros(3), np.eye(3)]),
                     xatol=xatol, fatol=NM_FATOL, maxfev=budget or opt.max_evaluations),
    )  # fmt: skip
    return f.x0 + f.A @ res.x, float(res.fun), bool(res.success)


def _quadratic_fit(d: np.ndarray, y: np.ndarray):
    """Least-squares quadratic y ≈ c + gᵀd + ½ dᵀHd over points d (n, 3): (g, H)."""
    i, j = np.triu_indices(3)
    X = np.concatenate([np.ones((len(d), 1)), d, d[:, i] * d[:, j] * np.where(i == j, 0.5, 1)], 1)
    coef = np.linalg.lstsq(X, y, rcond=None)[0]
    H = np.zeros((3, 3))
    H[i, j] = H[j, i] = coef[4:]
    return coef[1:4], H


@dataclass
class _Posterior:
    """The quadratic fitted to χ² around a design, with the prior: a Gaussian."""

    x: np.ndarray  # its minimum, metres
    information: np.ndarray  # ½ Hessian of χ²/s0² (the determined part) + prior, m⁻²
    ratio: np.ndarray  # (3,) data / prior information along ``axes``, ascending
    axes: np.ndarray  # (3, 3) columns: world unit vectors of those directions
    step_in_design: float  # largest |step| in units of the design's half-axes


def _posterior(x, d, y, B, s0_sq, A, x0) -> _Posterior:
    """Minimum of the quadratic fitted to χ² at the points x + B d, plus the prior.

    In the prior's whitened frame (x = x0 + A z, prior zᵀz) the data's information along its
    eigen-directions is a ratio to the prior's; where it is below ``WEAK_RATIO`` (flat,
    concave, or too weak to trust against the fit's noise) the fit's curvature and gradient
    are both dropped there and the prior alone decides.
    """
    g, H_d = _quadratic_fit(d, y)
    M = A.T @ np.linalg.inv(B).T  # ∂/∂z = Aᵀ B⁻ᵀ ∂/∂d
    lam, V = np.linalg.eigh(M @ H_d @ M.T / (2 * s0_sq))
    keep = lam >= WEAK_RATIO
    D_z = (V * np.where(keep, lam, 0.0)) @ V.T
    g_z = V @ np.where(keep, V.T @ (M @ g), 0.0) / (2 * s0_sq)
    step = A @ -np.linalg.solve(D_z + np.eye(3), g_z + np.linalg.solve(A, x - x0))
    A_inv = np.linalg.inv(A)
    axes = A @ V
    axes /= np.linalg.norm(axes, axis=0)
    in_design = float(np.abs(np.linalg.solve(B, step)).max())
    return _Posterior(x + step, A_inv.T @ (D_z + np.eye(3)) @ A_inv, lam, axes, in_design)


def _design(f: _Objective, x: np.ndarray, B: np.ndarray):
    """χ² per active group on the 3×3×3 design x + B d, and the offsets d, without the points
    not in the anchor's free space (pulled back, they would leave the design's axes)."""
    grid = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=3)))
    pts = x + grid @ B.T
    free = np.all(np.isclose(_reachable(f.anchor, pts, f.caster), pts, rtol=0, atol=1e-9), 1)
    free[13] = True
    return f.per_group(pts[free])[:, f.active], grid[free]


def _curvature(f: _Objective, x: np.ndarray, opt):
    """The posterior around x from a 3×3×3 design: from ``min_step_m``, re-scaled to
    ±DESIGN_SIGMA σ of its own fit until that agrees (within a factor 2) with the design,
    then moved to the posterior's minimum (the prior alone along weak directions, which may
    leave the design) until that lies inside it. Returns it, the design's χ², offsets and
    half-axes, and whether it settled."""
    lam, V = np.linalg.eigh(f.A @ f.A.T)
    cap = float(np.sqrt(lam.max()))
    B = V * opt.min_step_m
    for _ in range(DESIGN_ROUNDS):
        per, d = _design(f, x, B)
        q = _posterior(x, d, per.sum(axis=1), B, f.s0_sq, f.A, f.x0)
        lam, V = np.linalg.eigh(np.linalg.inv(q.information))
        B_new = V * np.clip(DESIGN_SIGMA * np.sqrt(lam), opt.min_step_m, cap)
        old, new = np.sort(np.linalg.norm(B, axis=0)), np.sort(np.linalg.norm(B_new, axis=0))
        logger.debug(
            "curvature: x %s, half-axes %s m, ratios %s, step %.2f of the design",
            np.round(x, 4).tolist(), np.round(old, 4).tolist(), np.round(q.ratio, 1).tolist(),
            q.step_in_design,
        )  # fmt: skip
        if not (np.all(new <= 2 * old) and np.all(old <= 2 * new)):
            B = B_new  # first the design's scale, then its centre
            continue
        # Towards the minimum, one design at a time, stopping short of surfaces on the way
        toward = x + (q.x - x) / max(1.0, q.step_in_design)
        q.x = _reachable(x, toward[None], f.caster)[0]
        if q.step_in_design <= 1.0:
            return q, per, d, B, True
        x = q.x
    return q, per, d, B, False


def _bootstrap(f: _Objective, per, d, B, x, n, rng):
    """Covariance of the posterior minimum over resamples of the groups (None if n < 10),
    trimmed to the central ``TRIM`` by Mahalanobis distance."""
    m = per.shape[1]
    if n < 10 or m < 3:
        return None
    mins = []
    for _ in range(n):
        w = np.bincount(rng.integers(0, m, m), minlength=m)
        mins.append(_posterior(x, d, per @ w, B, f.s0_sq, f.A, f.x0).x)
    mins = np.array(mins)
    dev = mins - np.median(mins, axis=0)
    r2 = np.einsum("ni,ij,nj->n", dev, np.linalg.pinv(np.cov(mins.T)), dev)
    c = np.cov(mins[r2 <= np.quantile(r2, TRIM)].T) / TRIM_FACTOR
    return 0.5 * (c + c.T)


def at_least_both(C1: np.ndarray, C2: np.ndarray | None) -> np.ndarray:
    """A covariance at least as large as C1 and C2 in every direction (C2 whitened by C1,
    its eigenvalues floored at 1, un-whitened); C1 if C2 is None."""
    if C2 is None:
        return C1
    lam1, V1 = np.linalg.eigh(C1)
    W = V1 * np.sqrt(np.maximum(lam1, 1e-300))
    W_inv = np.linalg.inv(W)
    lam, V = np.linalg.eigh(W_inv @ C2 @ W_inv.T)
    C = W @ (V * np.maximum(lam, 1.0)) @ V.T @ W.T
    return 0.5 * (C + C.T)


# ---------------------------------------------------------------------------------------------
# The entry point


def _edge_groups(f: _Objective, x: np.ndarray, opt) -> tuple[int, np.ndarray]:
    """Active groups at x with a predicted shadow edge that the photograph shows (χ² drop of
    more than ``edge_chi2`` over the smooth-only model, lit side brighter); and χ² per group."""
    chi, chi0, n1, n0, contrast = f.per_group(x, details=True)
    edge = f.active & (n1 >= MIN_SIDE_PIXELS) & (n0 >= MIN_SIDE_PIXELS)
    return int(np.sum(edge & (chi0 - chi > opt.edge_chi2) & (contrast > 0))), chi


def _no_edges(f: _Objective, x: np.ndarray, opt) -> str:
    _, _, n1, n0, _ = f.per_group(x, details=True)
    predicted = int(np.sum(f.active & (n1 >= MIN_SIDE_PIXELS) & (n0 >= MIN_SIDE_PIXELS)))
    return (
        f"no significant shadow edge in the photographs ({predicted} groups with a predicted "
        f"edge, none explaining more than χ² {opt.edge_chi2:g} over a smooth model with a "
        "lit-brighter-than-shadowed contrast)"
    )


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
    warnings: list[str] = []
    done: dict = dict(pixels_used=0, groups_used=0, rays_cast=0, evaluations=0)

    def failed(why: str) -> LightRefinement:
        logger.warning("light refinement: %s; keeping the initial position", why)
        given = {"objective_before": math.nan, "objective_after": math.nan, "edge_groups": 0,
                 "best_position": x0, **done}  # fmt: skip
        return LightRefinement(position=x0, covariance=C0, converged=False, why=why,
                               warnings=tuple(warnings), **given)  # fmt: skip

    # Choose the pixels; the coarse and the fine objective
    pix, anchor, rays = _select_pixels(views, caster, mesh, x0, A, annotated, opt, rng)
    done["rays_cast"] = rays
    if not np.array_equal(anchor, x0):
        warnings.append(
            f"the initial position {np.round(x0, 3).tolist()} m lights few pixels (behind a "
            f"surface?); candidate lights stay in the free space of {np.round(anchor, 3).tolist()}"
        )
    groups = (
        None if pix is None else (_grouping(pix, opt.coarse_tile_px), _grouping(pix, opt.tile_px))
    )
    if groups is None or min(g.n for g in groups) == 0:
        return failed(
            "no pixel's predicted direct light changes within the initial "
            f"{opt.search_sigma:g}σ ellipsoid and no annotated window: no shadow boundary to use"
        )
    offsets = np.zeros((1, 3))
    if extent is not None and _penumbra_px(pix, anchor, extent, caster) >= PENUMBRA_PX:
        offsets = BOX_SAMPLES * extent
    cams, vertices = [cam for cam, _ in views], np.unique(mesh.vertices, axis=0)
    coarse = _Objective(pix, groups[0], False, offsets, caster, x0, A, anchor, cams, vertices)
    fine = _Objective(pix, groups[1], True, offsets, caster, x0, A, anchor, cams, vertices)

    def cost() -> dict:
        return dict(pixels_used=fine.pixels, groups_used=int(fine.active.sum()),
                    rays_cast=rays + coarse.rays + fine.rays,
                    evaluations=coarse.evaluations + fine.evaluations)  # fmt: skip

    # Coarse grid in the ellipsoid, at pixel centres, with big tiles
    r = opt.search_sigma
    ticks = np.arange(-r, r + 1e-9, GRID_STEP)
    z = np.array([p for p in itertools.product(ticks, repeat=3) if np.linalg.norm(p) <= r])
    grid = _reachable(anchor, x0 + z @ A.T, caster)
    values = coarse.per_group(grid).sum(axis=1) + np.array([coarse.prior(p) for p in grid])
    spread = float(values.max() - values.min())

    # Short Nelder-Mead runs on the fine objective from the best distinct grid points; the
    # best goes on; the noise scale there; again, without outlier groups
    starts: list[int] = []
    for i in np.argsort(values):
        if all(np.linalg.norm(z[i] - z[j]) >= START_DISTANCE for j in starts):
            starts.append(int(i))
        if len(starts) == STARTS:
            break
    runs = [_nelder_mead(fine, grid[i], GRID_STEP, opt, START_EVALUATIONS) for i in starts]
    x = min(runs, key=lambda run: run[1])[0]
    if _edge_groups(fine, x, opt)[0] == 0:  # fail fast: nothing to refine on
        done.update(cost(), best_position=x)
        return failed(_no_edges(fine, x, opt))
    x, _, _ = _nelder_mead(fine, x, 0.5 * GRID_STEP, opt)
    fine.s0_sq = max(float(fine.per_group(x).sum()) / fine.dof, 1.0)
    x, _, settled = _nelder_mead(fine, x, 0.1, opt)
    chi, _, n1, n0, contrast = fine.per_group(x, details=True)
    red = chi / np.maximum(groups[1].size - PARAMS, 1)
    edge = (n1 >= MIN_SIDE_PIXELS) & (n0 >= MIN_SIDE_PIXELS)
    bad = (edge & ~(contrast > 0)) | (red > OUTLIER_FACTOR * np.median(red))
    if bad.any() and not bad.all():
        warnings.append(f"{int(bad.sum())} of {groups[1].n} groups dropped (no shadow or misfit)")
        fine.active = ~bad
        fine.s0_sq = max(float(chi[fine.active].sum()) / fine.dof, 1.0)
        x, _, settled = _nelder_mead(fine, x, 0.1, opt)

    # The curvature there; the prior's step along what the shadows leave open
    q, per, d, B, stable = _curvature(fine, x, opt)
    x = q.x  # the fitted minimum, the prior alone along weak directions
    logger.info("light refinement: the search ends at %s m", np.round(x, 4).tolist())
    before, after = fine(x0), fine(x)
    done.update(cost(), objective_before=before, objective_after=after, best_position=x)

    # Is there a shadow edge in the photograph, and is the objective informative?
    edges, chi = _edge_groups(fine, x, opt)
    done["edge_groups"] = edges
    zb = float(np.linalg.norm(fine.A_inv @ (x - x0)))
    if edges == 0:
        return failed(_no_edges(fine, x, opt))
    if spread < FLAT_CHI2:
        return failed(f"flat objective: χ² spans only {spread:.3g} over the search region")
    if not (settled and stable):
        what = "Nelder-Mead used its budget" if not settled else "the curvature's scale drifted"
        return failed(f"the refinement did not settle ({what})")
    if zb > r:
        return failed(
            f"best point beyond the search region ({zb:.2f}σ from the start): the initial "
            "position or its covariance is wrong, or the shadows are mismatched"
        )

    # Uncertainty, and the directions the shadows leave to the prior
    cov = np.linalg.inv(q.information)
    cov = 0.5 * (cov + cov.T)
    boot = _bootstrap(fine, per, d, B, x, opt.bootstrap, rng)
    logger.info(
        "light refinement: data / prior information %s along %s", np.round(q.ratio, 3).tolist(),
        np.round(q.axes.T, 3).tolist(),
    )  # fmt: skip
    weak = [q.axes[:, k] for k in range(3) if q.ratio[k] < WEAK_RATIO]
    if len(weak) == 3:
        return failed(
            f"the shadows carry less than {WEAK_RATIO:g}× the initial covariance's information "
            "in every direction: nothing to add to the initial estimate"
        )
    if weak:
        dirs = "; ".join(", ".join(f"{c:+.3f}" for c in w) for w in weak)
        warnings.append(
            f"the shadows determine only {3 - len(weak)} of 3 directions; along ({dirs}) they "
            f"carry less than {WEAK_RATIO:g}× the initial covariance's information, and the "
            "position there comes from the initial estimate"
        )
    why = (
        f"refined from {edges} shadow-edge groups: objective {before:.4g} -> {after:.4g}, "
        f"moved {np.linalg.norm(x - x0) * 100:.1f} cm ({zb:.2f}σ); {3 - len(weak)} of 3 "
        "directions determined by the shadows"
    )
    logger.info("light refinement: %s", why)
    return LightRefinement(
        position=x, covariance=at_least_both(cov, boot), converged=True, why=why,
        curvature_covariance=cov, bootstrap_covariance=boot,
        reduced_chi2=float(chi[fine.active].sum()) / fine.dof,
        determined_directions=3 - len(weak), weak_directions=np.array(weak).reshape(-1, 3),
        warnings=tuple(warnings), **done,
    )  # fmt: skip
