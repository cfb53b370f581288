"""The light source as every stage sees it: one value from the inverse to the insertion.

A :class:`Light` is what the ``light`` artifact holds (written by ``inverse_radiosity``) and
what the forward render, the radiosity solve, the re-render check and the object insertion
read: where the light is, how big it is, how much it emits in each direction and in which
frame. Its jittered sample grid (section 3.1 of Grosch, Müller, Kresse 2003) is made by
:meth:`Light.with_sampler`, the one place that decides how finely the light's box is split for
a given number of shadow rays.

=========================  ==================================================================
``position_in_world``      light centre, world metres, (3,)
``extent_m``               box size, metres, (3,), axis-aligned in world and centred on the
                           position; zeros: a point light
``goniometric``            RGB luminous intensity per direction in the luminaire frame
                           (photo radiance units x m^2): a
                           :class:`relight.core.goniometric.Goniometric`, or anything with
                           its ``intensity_world(dir_in_world, luminaire_from_world)``
``luminaire_from_world``   3x3 rotation whose rows are the luminaire's axes in world
``sampler``                the jittered grid of the box (None until :meth:`with_sampler`)
=========================  ==================================================================
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from relight.core.sampling import LIGHT_POINTS_PER_CELL, LightSampler, light_grid_levels

MIN_DISTANCE_M = 1e-3
"""Smallest light distance (metres) used in I/r^2, for any light (a point light too)."""


class IntensityTable(Protocol):
    """What a light's emission must answer: RGB intensity (N, 3) toward world directions."""

    def intensity_world(
        self, dir_in_world: np.ndarray, luminaire_from_world: np.ndarray
    ) -> np.ndarray: ...


@dataclass(frozen=True)
class Isotropic:
    """The same RGB intensity in every direction (photo radiance units x m^2): a bare bulb,
    or a light known only by its strength."""

    rgb: tuple[float, float, float]

    def intensity_world(
        self, dir_in_world: np.ndarray, luminaire_from_world: np.ndarray
    ) -> np.ndarray:
        n = np.asarray(dir_in_world).reshape(-1, 3).shape[0]
        return np.broadcast_to(np.asarray(self.rgb, np.float64), (n, 3)).copy()


@dataclass(frozen=True)
class Light:
    """One light source: position, extent, goniometric, frame and (once drawn) its sampler."""

    position_in_world: np.ndarray
    extent_m: np.ndarray
    goniometric: IntensityTable
    luminaire_from_world: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    sampler: LightSampler | None = None

    @classmethod
    def make(
        cls,
        position_in_world: np.ndarray,
        extent_m: np.ndarray | None,
        goniometric: IntensityTable,
        luminaire_from_world: np.ndarray | None = None,
    ) -> Light:
        """A light from loosely typed values: float64 arrays, no extent for a point light."""
        return cls(
            np.asarray(position_in_world, np.float64).reshape(3),
            np.zeros(3) if extent_m is None else np.asarray(extent_m, np.float64).reshape(3),
            goniometric,
            np.eye(3) if luminaire_from_world is None else np.asarray(luminaire_from_world),
        )

    @property
    def is_point(self) -> bool:
        return bool((np.asarray(self.extent_m) == 0).all())

    @property
    def extent_or_none(self) -> np.ndarray | None:
        """The extent, or None for a point light (as :class:`LightSampler` takes it)."""
        return None if self.is_point else self.extent_m

    @property
    def min_distance_m(self) -> float:
        """The clamp on r in I cos / r^2: the 1/r^2 law does not hold inside the light."""
        return max(MIN_DISTANCE_M, 0.5 * float(np.max(self.extent_m)))

    def intensity_world(self, dir_in_world: np.ndarray) -> np.ndarray:
        """RGB intensity (N, 3) toward unit world directions (N, 3) pointing from the light."""
        return self.goniometric.intensity_world(dir_in_world, self.luminaire_from_world)

    def intensity_toward(self, points_in_world: np.ndarray) -> np.ndarray:
        """float64 (N, 3): the intensity toward points (N, 3) world metres from the light's
        centre (0 at a point on the centre, which no shadow ray can reach)."""
        u = np.asarray(points_in_world, dtype=np.float64) - self.position_in_world
        length = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2])
        u /= length[:, None]
        away = length > 0
        if away.all():
            return np.asarray(self.intensity_world(u), dtype=np.float64)
        out = np.zeros((u.shape[0], 3))
        out[away] = np.asarray(self.intensity_world(u[away]), dtype=np.float64)
        return out

    def make_sampler(self, levels: int, rng: np.random.Generator) -> LightSampler:
        """The jittered grid of the light's box split ``levels`` times (section 3.1)."""
        return LightSampler(
            self.position_in_world, self.extent_or_none, levels, LIGHT_POINTS_PER_CELL, rng
        )

    def with_sampler(self, max_rays: int, rng: np.random.Generator) -> Light:
        """This light with a grid split finely enough for ``max_rays`` samples per point."""
        return dataclasses.replace(
            self, sampler=self.make_sampler(light_grid_levels(max_rays), rng)
        )

    def drawn(self) -> LightSampler:
        """The sampler (:meth:`with_sampler` must have made it)."""
        if self.sampler is None:
            raise ValueError("this light has no sampler yet: call Light.with_sampler first")
        return self.sampler

    def samples_for(self, n: int, at_least: int = 1) -> int:
        """The sample count used for n asked: 1 for a point light, else n clipped to
        [at_least, the grid's cells] (an error estimate needs 2)."""
        if self.is_point:
            return 1
        return max(int(at_least), min(int(n), self.drawn().max_samples))
