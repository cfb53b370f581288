"""Scenes with known answers, rendered by an independent renderer (Mitsuba 3), and the demo.

The accuracy tests of relight (Grosch, Müller, Kresse 2003) compare its reconstruction and
forward model with a renderer nobody on the project wrote. This package describes small rooms
of axis-aligned quads in Python (:mod:`examples.scene_description`, :mod:`examples.presets`),
renders them with Mitsuba 3 (:mod:`examples.mitsuba_render`) and writes a scene bundle in the
format of ``shared/spec/scene-bundle.md`` plus a ``truth.json`` of what the pipeline should
recover (:mod:`examples.mitsuba_scene`, the CLI). ``examples/demo-room/`` is one such scene,
generated once and kept in the repository for ``make demo``.

This is a development tool, not part of the ``service → pipeline ← stages`` packages: it may
import Mitsuba (a dev dependency), and it writes images through :mod:`relight.core.imageio`.
"""
