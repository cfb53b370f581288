"""Named scene descriptions: ``demo-room``, ``asym-room``, ``small-room``.

=============  ===============================================================================
preset         what it is for
=============  ===============================================================================
demo-room      the project's own example scene, kept in ``examples/demo-room/`` for ``make
               demo``: 4.0 x 5.0 x 2.8 m room, one box, a plain Mitsuba spot, 320 x 240,
               1024 spp (deliberately unlike the shared ``example-room``: other size,
               reflectances, light, box)
asym-room      an asymmetric luminaire: a spot with a projected texture (brighter off-axis
               towards +u, a coloured lobe), two boxes, 320 x 240, 512 spp
small-room     a fast test scene: 160 x 120, 32 spp, 8 bounces (renders in well under 10 s)
=============  ===============================================================================

All rooms use z up and polygon names as in :mod:`examples.scene_description`; the known
reflectance is the left wall, 0.7 grey, as in the paper (Grosch, Müller, Kresse 2003).
"""

from __future__ import annotations

import numpy as np

from examples.scene_description import (
    Box,
    Camera,
    RenderSettings,
    Room,
    SceneDescription,
    Sphere,
    SpotLight,
)


class UnknownPresetError(ValueError):
    """No preset of that name."""


def demo_room() -> SceneDescription:
    return SceneDescription(
        name="demo-room",
        room=Room(
            size=(4.0, 5.0, 2.8),
            floor=(0.35, 0.30, 0.25),
            ceiling=(0.85, 0.85, 0.80),
            left_wall=(0.7, 0.7, 0.7),
            right_wall=(0.45, 0.55, 0.65),
            front_wall=(0.55, 0.50, 0.45),
            back_wall=(0.60, 0.50, 0.40),
        ),
        boxes=(Box("box", lo=(2.3, 2.9, 0.0), hi=(2.9, 3.5, 0.6), rgb=(0.30, 0.55, 0.35)),),
        camera=Camera(
            position=(3.4, 0.4, 1.7), look_at=(1.6, 3.6, 0.6), fov_x_deg=70.0, width=320, height=240
        ),
        light=SpotLight(
            position=(3.2, 3.6, 2.7),
            target=(2.3, 3.0, 0.0),
            rgb=(12.0, 11.0, 10.0),
            cutoff_deg=65.0,
            beam_deg=30.0,
        ),
        known_reflectance="left_wall",
        sphere=Sphere(center=(1.5, 3.4, 0.3), radius=0.3, rgb=(0.8, 0.25, 0.2)),
        render=RenderSettings(spp=1024, max_depth=24, seed=3, second_seed=4),
    )


def asym_texture(rows: int = 16, cols: int = 16) -> np.ndarray:
    """The asymmetric luminaire's projected texture, float64 (rows, cols, 3) in [0.2, 1]:
    a bright lobe off-axis at (u, v) = (0.68, 0.38), brighter towards +u, slightly coloured."""
    v, u = np.meshgrid(
        (np.arange(rows) + 0.5) / rows, (np.arange(cols) + 0.5) / cols, indexing="ij"
    )
    lobe = np.exp(-((u - 0.68) ** 2 + (v - 0.38) ** 2) / 0.06)
    base = 0.25 + 0.35 * u + 0.4 * lobe
    tint = np.stack([np.ones_like(u), 0.85 + 0.15 * v, 0.7 + 0.3 * (1 - u)], axis=-1)
    return np.clip(base[..., None] * tint, 0.0, 1.0)


def asym_room() -> SceneDescription:
    return SceneDescription(
        name="asym-room",
        room=Room(
            size=(3.8, 4.4, 2.7),
            floor=(0.40, 0.38, 0.30),
            ceiling=(0.80, 0.80, 0.82),
            left_wall=(0.7, 0.7, 0.7),
            right_wall=(0.60, 0.45, 0.40),
            front_wall=(0.50, 0.55, 0.60),
            back_wall=(0.45, 0.60, 0.50),
        ),
        boxes=(
            Box("box", lo=(1.9, 2.5, 0.0), hi=(2.4, 3.0, 0.55), rgb=(0.60, 0.45, 0.30)),
            Box("pillar", lo=(0.8, 3.0, 0.0), hi=(1.15, 3.35, 0.9), rgb=(0.35, 0.40, 0.60)),
        ),
        camera=Camera(
            position=(2.9, 0.35, 1.6),
            look_at=(1.3, 3.2, 0.5),
            fov_x_deg=72.0,
            width=320,
            height=240,
        ),
        light=SpotLight(
            position=(2.9, 3.2, 2.6),
            target=(1.8, 2.6, 0.0),
            rgb=(16.0, 16.0, 16.0),
            cutoff_deg=60.0,
            beam_deg=50.0,
            texture=asym_texture(),
        ),
        known_reflectance="left_wall",
        sphere=Sphere(center=(1.45, 2.1, 0.25), radius=0.25, rgb=(0.2, 0.5, 0.8)),
        render=RenderSettings(spp=512, max_depth=24, seed=5, second_seed=6),
    )


def small_room() -> SceneDescription:
    return SceneDescription(
        name="small-room",
        room=Room(
            size=(3.0, 3.5, 2.5),
            floor=(0.30, 0.32, 0.35),
            ceiling=(0.80, 0.78, 0.75),
            left_wall=(0.7, 0.7, 0.7),
            right_wall=(0.50, 0.60, 0.45),
            front_wall=(0.60, 0.55, 0.50),
            back_wall=(0.55, 0.45, 0.60),
        ),
        boxes=(Box("box", lo=(1.5, 1.9, 0.0), hi=(2.0, 2.4, 0.5), rgb=(0.65, 0.40, 0.30)),),
        camera=Camera(
            position=(0.4, 0.3, 1.5), look_at=(1.7, 2.4, 0.4), fov_x_deg=70.0, width=160, height=120
        ),
        light=SpotLight(
            position=(2.6, 2.2, 2.4),
            target=(1.6, 2.0, 0.0),
            rgb=(8.0, 8.5, 9.0),
            cutoff_deg=65.0,
            beam_deg=35.0,
        ),
        known_reflectance="left_wall",
        sphere=Sphere(center=(1.0, 2.4, 0.25), radius=0.25, rgb=(0.8, 0.3, 0.2), subdivisions=2),
        render=RenderSettings(spp=32, max_depth=8, seed=1, second_seed=2, spp_per_pass=32),
    )


PRESETS = {"demo-room": demo_room, "asym-room": asym_room, "small-room": small_room}


def preset(name: str) -> SceneDescription:
    """The description of preset ``name`` (one of :data:`PRESETS`)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise UnknownPresetError(
            f"unknown preset {name!r}; choose one of {sorted(PRESETS)}"
        ) from None
