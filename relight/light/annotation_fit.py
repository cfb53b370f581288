"""The light position from the annotations' candidate readings: the best 3D fit, then its
maximum-likelihood polish in the image (section 2.4).

Every shadow line and plane has one or two readings (:mod:`relight.light.shadow_annotations`:
the first surface its pixels' rays meet, and the first beyond the occluder). Every
combination of readings is fitted (:func:`relight.light.shadow_fit.fit_light_position`, robust)
and the one with the fewest outliers, then the smallest residual, wins (first hits win ties);
:class:`AnnotationFit` counts the shadow points taken from behind an occluder. The image fit
(:mod:`relight.light.image_fit`) then weighs the inliers' pixels by their actual sensitivity
(``noise_px`` per pixel coordinate); its position and covariance are the prior of the
photometric refinement, and the answer where the photographs' shadows say nothing.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from relight.light.image_fit import ImageFit, ImageFitError, fit_in_image
from relight.light.shadow_annotations import Candidate
from relight.light.shadow_constraints import LightFitError
from relight.light.shadow_fit import LightFit, fit_light_position

MAX_COMBINATIONS = 1024
"""At most this many combinations of readings are fitted (the first, in product order)."""
FIT_SEED = 0
"""Seed of every combination's fit (its minimal subsets, when there are too many)."""


@dataclass(frozen=True, eq=False)
class AnnotationFit:
    """The 3D fit of the best candidate combination and its image-space polish.

    fit : the paper's fit, robust, with outliers
    image : the image fit over the inliers, or None if it failed (``image_error`` says why)
    position, covariance : the image fit's, else the 3D fit's
    behind : shadow points taken from behind an occluder; tried : combinations fitted
    """

    fit: LightFit
    image: ImageFit | None
    behind: int
    tried: int
    image_error: str | None = None

    @property
    def position(self) -> np.ndarray:
        return self.fit.position if self.image is None else self.image.position

    @property
    def covariance(self) -> np.ndarray:
        return self.fit.covariance if self.image is None else self.image.covariance


def fit_best_combination(
    line_options: list[list[Candidate]], plane_options: list[list[Candidate]], loss: str
) -> tuple[LightFit, int, int, list[Candidate]]:
    """The fit over the candidate combination with the fewest outliers, then the least
    residual; returns (fit, points taken from behind an occluder, combinations tried, the
    picked candidates, lines first)."""
    options = line_options + plane_options
    n_lines = len(line_options)
    choices = [range(len(o)) for o in options]
    combos = list(itertools.islice(itertools.product(*choices), MAX_COMBINATIONS))
    best, best_score, error = None, None, None
    for combo in combos:
        picked = [options[k][c] for k, c in enumerate(combo)]
        try:
            fit = fit_light_position(
                [p.constraint for p in picked[:n_lines]],
                [p.constraint for p in picked[n_lines:]],
                loss=loss,
                rng=np.random.default_rng(FIT_SEED),
            )
        except LightFitError as exc:
            error = error or exc
            continue
        behind = sum(p.behind for p in picked)
        score = (int((~fit.inlier).sum()), round(fit.rms_distance_m, 6), behind)
        if best_score is None or score < best_score:
            best, best_score = (fit, behind, picked), score
    if best is None:
        raise error
    return best[0], best[1], len(combos), best[2]


def fit_annotations(
    line_options: list[list[Candidate]],
    plane_options: list[list[Candidate]],
    loss: str,
    noise_px: float,
) -> AnnotationFit:
    """The robust 3D fit (:func:`fit_best_combination`), then the maximum-likelihood fit of
    its inliers' pixels in the image (:mod:`relight.light.image_fit`) from its position; when
    that fails, the 3D fit stands and ``image_error`` says why."""
    fit, behind, tried, picked = fit_best_combination(line_options, plane_options, loss)
    inliers = [p.image for p, ok in zip(picked, fit.inlier, strict=True) if ok]
    is_line = [k < len(line_options) for k, ok in enumerate(fit.inlier) if ok]
    lines = [c for c, line in zip(inliers, is_line, strict=True) if line]
    planes = [c for c, line in zip(inliers, is_line, strict=True) if not line]
    try:
        image = fit_in_image(lines, planes, noise_px, fit.position)
    except ImageFitError as exc:
        return AnnotationFit(fit, None, behind, tried, image_error=str(exc))
    return AnnotationFit(fit, image, behind, tried)
