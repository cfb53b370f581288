"""The light at a view's visible points: direct by shadow rays, indirect from radiosity.

Grosch, Müller, Kresse 2003, section 4: the direct light of every visible point is recomputed
by shadow rays to a jittered grid over the light's box (:mod:`relight.transport.direct_light`,
section 3.1), its indirect light is taken from the radiosity solution
(:mod:`relight.transport.indirect`): final gathering by default, or the paper's interpolation
of vertex radiosities. Used by :func:`relight.transport.render_view.render_view`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from relight.transport.direct_light import DirectModel, DirectResult
from relight.transport.final_gather import GatherLight, gather_indirect, smooth_gathered
from relight.transport.indirect import (
    IndirectLight,
    Interpolation,
    PatchSolution,
    Secondary,
    interpolate_indirect,
)

if TYPE_CHECKING:
    from relight.transport.view_samples import PatchLocation, ViewSamples

logger = logging.getLogger(__name__)

IndirectMethod = Literal["gather", "vertex", "constant"]


def direct_at_samples(samples: ViewSamples, direct: DirectModel, shadow_rays: int) -> DirectResult:
    """Direct light at every hit with ``shadow_rays`` shadow rays (keys: the sample indices);
    0 where a ray hit nothing."""
    n_samples = samples.hit.shape[0]
    E_dir = np.zeros((n_samples, 3))
    E_dir_se = np.zeros((n_samples, 3))
    E_unocc = np.zeros((n_samples, 3))
    vis = np.zeros(n_samples)
    idx = samples.idx
    if idx.size:
        d = direct.shade(
            samples.point[idx], samples.normal[idx], max(int(shadow_rays), direct.min_samples), idx
        )
        E_dir[idx], E_dir_se[idx] = d.E, d.stderr
        E_unocc[idx], vis[idx] = d.E_unoccluded, d.visibility
    return DirectResult(E_dir, E_unocc, vis, E_dir_se)


@dataclass(frozen=True)
class IndirectSettings:
    """How a view's indirect light is found (see :mod:`relight.transport.render_view`)."""

    method: IndirectMethod = "gather"
    gather_strata: int = 6
    gather_radius: int = 1
    secondary: Secondary = "light"
    gather_interpolation: Interpolation = "constant"


@dataclass(frozen=True)
class ViewIndirect:
    """Indirect light at a view's samples, the method's label and the gather rays cast."""

    light: IndirectLight
    method: str
    gather_rays: int


def indirect_at_samples(
    samples: ViewSamples,
    location: PatchLocation,
    solution: PatchSolution | None,
    direct: DirectModel,
    settings: IndirectSettings,
    rng: np.random.Generator,
    ray_offset_m: float,
) -> ViewIndirect:
    """Indirect light at every sample by the method of ``settings`` (none without a solution
    or without hits)."""
    if solution is None or samples.idx.size == 0:
        n_samples = samples.hit.shape[0]
        none = IndirectLight(
            np.zeros((n_samples, 3)), np.zeros((n_samples, 3)), np.zeros(n_samples, np.int64)
        )
        return ViewIndirect(none, "none", 0)
    if settings.method == "gather":
        return _gather_view(samples, solution, direct, settings, rng, ray_offset_m)
    ind = interpolate_indirect(solution, location.patch, location.u, location.v, settings.method)
    lost = int((samples.hit & (location.patch < 0)).sum())
    if lost:
        logger.warning(
            "%d visible samples lie on no patch of the solution (inserted objects?): no "
            "indirect light there with indirect=%r (final gathering has no such gap)",
            lost,
            settings.method,
        )
    return ViewIndirect(ind, settings.method, 0)


def _gather_view(
    samples: ViewSamples,
    solution: PatchSolution,
    direct: DirectModel,
    settings: IndirectSettings,
    rng: np.random.Generator,
    ray_offset_m: float,
) -> ViewIndirect:
    """Final gathering, each pixel's m x m rays dealt over its sub-pixels, then pooled over
    the pixels around on the same surface (:func:`smooth_gathered`)."""

    def relight_hits(p: np.ndarray, n: np.ndarray, r: np.random.Generator) -> np.ndarray:
        keys = r.integers(0, 1 << 62, p.shape[0])
        return direct.shade(p, n, direct.min_samples, keys).E

    grid = samples.grid
    g = gather_indirect(
        grid.group(samples.point),
        grid.group(samples.normal),
        solution,
        rng=rng,
        strata=settings.gather_strata,
        valid=grid.group(samples.hit),
        secondary=settings.secondary,
        interpolation=settings.gather_interpolation,
        light=GatherLight(direct=relight_hits),
        ray_offset_m=ray_offset_m,
    )
    img = lambda a: grid.ungroup(a).reshape(*grid.shape, *a.shape[2:])  # noqa: E731
    pooled = smooth_gathered(
        IndirectLight(img(g.E), img(g.stderr), img(g.rays)),
        samples.point.reshape(*grid.shape, 3),
        samples.normal.reshape(*grid.shape, 3),
        samples.surface_id().reshape(grid.shape),
        int(settings.gather_radius) * grid.s,
    )
    n_s = grid.count
    ind = IndirectLight(
        pooled.E.reshape(n_s, 3), pooled.stderr.reshape(n_s, 3), pooled.rays.reshape(n_s)
    )
    m, radius = settings.gather_strata, settings.gather_radius
    method = (
        f"gather({m}x{m} rays/pixel, {settings.secondary}, "
        f"{settings.gather_interpolation}, pooled over {2 * radius + 1} px)"
    )
    return ViewIndirect(ind, method, int(g.rays.sum()))
