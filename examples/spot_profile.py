"""The exact goniometric profile of Mitsuba 3's ``spot`` emitter, with and without a texture.

relight recovers a light's intensity per direction (Grosch, Müller, Kresse 2003, sec. 4.2); the
tests need the true one. Read from Mitsuba 3.9's ``src/emitters/spot.cpp`` and
``src/textures/bitmap.cpp`` and checked numerically against direct-light-only renders
(``max_depth=2``; :func:`examples.mitsuba_render.direct_light_check`, relative error ~1e-5):

- In the light's frame (``to_world`` maps local +z to the axis), a direction ``d`` (unit, from
  the light) with ``cos θ = d_z`` has the falloff
  ``f = 1`` if ``cos θ >= cos(beam)``; ``f = (cutoff - θ) / (cutoff - beam)`` (linear in the
  angle, radians) if ``cos(cutoff) < cos θ < cos(beam)``; ``f = 0`` otherwise.
- With a ``texture`` T (rows x cols x 3, linear, ``raw``), the direction maps to
  ``u = 0.5 + 0.5 d_x / (d_z tan(cutoff))``, ``v = 0.5 + 0.5 d_y / (d_z tan(cutoff))``, and T
  is sampled bilinearly at texel coordinates ``(u cols - 0.5, v rows - 0.5)`` (texel (i, j) =
  column i, row j of the array, row 0 first, its centre at ((i + 0.5)/cols, (j + 0.5)/rows)),
  indices clamped to the image (``wrap_mode: clamp``). The cone's circle is inscribed in the
  texture square: u = 1 on the cutoff along local +x.
- The emitter returns ``intensity * T(u, v) * f / r²`` for a point at distance r, and the
  diffuse BSDF multiplies by ``ρ/π cos θ_surface``. So in the bundle's convention
  ``L = ρ/π (I(ω) cos θ / r² + E_indirect)`` the luminous intensity is **exactly**
  ``I(ω) = intensity * T(u, v) * f`` per RGB channel, in the HDR photo's units x m²: Mitsuba's
  ``intensity`` parameter needs no factor of π or anything else (``rgb`` variants).

:func:`true_intensity` evaluates this from a ``truth.json`` dict; :class:`SpotGeometry` is the
typed core that also serves the scene generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LUMA_709 = np.array([0.2126, 0.7152, 0.0722])
"""Linear Rec. 709 luminance weights (the same ones Mitsuba's ``luminance()`` uses)."""


class SpotProfileError(ValueError):
    """Bad input to the spot profile: a zero direction, or a truth dict missing a key."""


def light_frame_rows(position, target, up) -> np.ndarray:
    """float64 (3, 3): rows = the light's local x, y, z axes in world (z = the axis).

    The same frame as Mitsuba's ``look_at(origin, target, up)``: z = normalize(target -
    origin), x = normalize(up x z), y = z x x. The generator passes this matrix to Mitsuba
    explicitly, so the frame is defined here and nowhere else.
    """
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def bilinear_clamp(texture: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mitsuba's bilinear texture lookup with ``wrap_mode: clamp``.

    Parameters
    ----------
    texture : float (rows, cols, C)
    u, v : float (N,), texture coordinates (u along columns, v along rows)

    Returns
    -------
    float64 (N, C)
    """
    tex = np.asarray(texture, dtype=float)
    rows, cols = tex.shape[:2]
    x = np.asarray(u, float) * cols - 0.5
    y = np.asarray(v, float) * rows - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]

    def at(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
        return tex[np.clip(yy, 0, rows - 1), np.clip(xx, 0, cols - 1)]

    top = (1 - wx) * at(y0, x0) + wx * at(y0, x0 + 1)
    bottom = (1 - wx) * at(y0 + 1, x0) + wx * at(y0 + 1, x0 + 1)
    return (1 - wy) * top + wy * bottom


@dataclass(frozen=True)
class SpotGeometry:
    """A Mitsuba spot: position (m), frame, cutoff / beam (degrees), RGB intensity, texture."""

    position: np.ndarray
    frame_rows: np.ndarray
    """float64 (3, 3), rows = local x, y, z axes in world."""
    cutoff_deg: float
    beam_deg: float
    intensity: np.ndarray
    """float64 (3,): Mitsuba's ``intensity`` parameter."""
    texture: np.ndarray | None = None
    """float (rows, cols, 3) or None."""

    @classmethod
    def from_light(cls, light) -> SpotGeometry:
        """From a :class:`examples.scene_description.SpotLight`."""
        return cls(
            np.array(light.position, float),
            light_frame_rows(light.position, light.target, light.up),
            float(light.cutoff_deg),
            float(light.beam_deg),
            np.array(light.rgb, float),
            light.texture_array,
        )

    @classmethod
    def from_truth(cls, truth: dict) -> SpotGeometry:
        """From a ``truth.json`` dict written by :mod:`examples.mitsuba_scene`."""
        try:
            tex = truth["light_texture"]
            return cls(
                np.array(truth["light_position"], float),
                np.array(truth["light_frame_rows"], float),
                float(truth["cutoff_deg"]),
                float(truth["beam_deg"]),
                np.array(truth["light_intensity_param"], float),
                None if tex is None else np.array(tex["rgb"], float),
            )
        except KeyError as exc:
            raise SpotProfileError(
                f"truth.json has no key {exc} (not written by examples.mitsuba_scene?)"
            ) from exc

    def local(self, dir_in_world: np.ndarray) -> np.ndarray:
        """Unit directions in the light's frame, float64 (N, 3)."""
        d = np.atleast_2d(np.asarray(dir_in_world, dtype=float))
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        if d.shape[-1] != 3 or np.any(norm == 0) or not np.isfinite(d).all():
            raise SpotProfileError("directions must be finite, non-zero 3-vectors")
        return (d / norm) @ self.frame_rows.T

    def falloff(self, dir_in_light: np.ndarray) -> np.ndarray:
        """Mitsuba's falloff f in [0, 1], float64 (N,) (see the module docstring)."""
        cos_theta = dir_in_light[:, 2]
        cutoff, beam = np.radians(self.cutoff_deg), np.radians(self.beam_deg)
        ramp = (cutoff - np.arccos(np.clip(cos_theta, -1, 1))) / (cutoff - beam)
        f = np.where(cos_theta >= np.cos(beam), 1.0, ramp)
        return np.where(cos_theta > np.cos(cutoff), f, 0.0)

    def uv(self, dir_in_light: np.ndarray) -> np.ndarray:
        """Texture coordinates (u, v) of directions in the light's frame, float64 (N, 2)."""
        k = np.tan(np.radians(self.cutoff_deg))
        z = np.where(dir_in_light[:, 2] > 1e-12, dir_in_light[:, 2], 1e-12)
        return np.stack(
            [0.5 + 0.5 * dir_in_light[:, 0] / (z * k), 0.5 + 0.5 * dir_in_light[:, 1] / (z * k)],
            axis=1,
        )

    def intensity_rgb(self, dir_in_world: np.ndarray) -> np.ndarray:
        """I(ω) per RGB channel, float64 (N, 3), photo units x m² (zero outside the cone)."""
        local = self.local(dir_in_world)
        f = self.falloff(local)
        rgb = np.broadcast_to(self.intensity, (len(local), 3)) * f[:, None]
        if self.texture is not None:
            uv = self.uv(local)
            rgb = rgb * bilinear_clamp(self.texture, uv[:, 0], uv[:, 1])
        return np.where(f[:, None] > 0, rgb, 0.0)

    def on_axis_rgb(self) -> np.ndarray:
        """I along the axis, float64 (3,)."""
        return self.intensity_rgb(self.frame_rows[2][None])[0]

    def max_luminance(self) -> float:
        """Largest luminance of I over the cone (the texture's brightest texel at f = 1)."""
        texels = np.ones((1, 3)) if self.texture is None else self.texture.reshape(-1, 3)
        return float(((self.intensity * texels) @ LUMA_709).max())

    def relative_brightness(self, dir_in_world: np.ndarray) -> float:
        """Luminance of I(dir) over :meth:`max_luminance` (for one direction), in [0, 1]."""
        return float(self.intensity_rgb(dir_in_world)[0] @ LUMA_709 / self.max_luminance())


def true_intensity(truth: dict, dir_in_world) -> np.ndarray:
    """The true RGB luminous intensity of a scene's light in world direction(s) ``dir_in_world``.

    Parameters
    ----------
    truth : the ``truth.json`` dict of a scene written by :mod:`examples.mitsuba_scene`
    dir_in_world : float (3,) or (N, 3): directions *from* the light (need not be unit)

    Returns
    -------
    float64 (3,) or (N, 3): I(ω) in the bundle's convention L = ρ/π (I cos θ / r² + E_ind),
    photo-radiance units x m²; zero outside the cone.
    """
    d = np.asarray(dir_in_world, dtype=float)
    rgb = SpotGeometry.from_truth(truth).intensity_rgb(d)
    return rgb[0] if d.ndim == 1 else rgb
