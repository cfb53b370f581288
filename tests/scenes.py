"""Scenes with known answers for tests, rendered on the fly by Mitsuba 3, once per session.

Tests of relight (Grosch, Müller, Kresse 2003) that need an independent render call
:func:`render_scene` with a preset name (``small-room`` renders in a few seconds) or a
:class:`examples.scene_description.SceneDescription`; it returns a folder with ``bundle/`` and
``truth.json`` (see :mod:`examples.mitsuba_scene`). Results are cached by their parameters
(description, options, Mitsuba variant and the generator's source code) in a temporary folder
that lives for the test session, or in ``$RELIGHT_SCENE_CACHE`` if set (then across
sessions). Treat the returned folder as read-only; pass ``out_dir`` for a private copy.

    from scenes import render_scene
    scene = render_scene("small-room")            # Path: scene/bundle, scene/truth.json
    truth = json.loads((scene / "truth.json").read_text())
"""

from __future__ import annotations

import atexit
import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # ``examples`` is a folder of the repo, not installed
    sys.path.insert(0, str(REPO_ROOT))

from examples import mitsuba_render  # noqa: E402
from examples.mitsuba_scene import generate_scene  # noqa: E402
from examples.presets import preset  # noqa: E402
from examples.scene_description import SceneDescription  # noqa: E402

CACHE_ENV = "RELIGHT_SCENE_CACHE"
"""Environment variable naming a persistent cache folder (default: a per-session temp dir)."""

_rendered: dict[str, Path] = {}
_session_root: list[Path] = []


def _cache_root() -> Path:
    if os.environ.get(CACHE_ENV):
        root = Path(os.environ[CACHE_ENV])
        root.mkdir(parents=True, exist_ok=True)
        return root
    if not _session_root:
        root = Path(tempfile.mkdtemp(prefix="relight-scenes-"))
        atexit.register(shutil.rmtree, root, ignore_errors=True)
        _session_root.append(root)
    return _session_root[0]


def _code_version() -> str:
    """Hash of the generator's source, so a changed generator never serves a stale scene."""
    digest = hashlib.sha256()
    for path in sorted((REPO_ROOT / "examples").glob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:16]


def scene_key(desc: SceneDescription, options: dict) -> str:
    """The cache key of a scene: description, options, variant and generator code."""
    payload = {"description": desc.to_dict(), "options": options, "code": _code_version()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:20]


def render_scene(
    preset_or_description: str | SceneDescription,
    out_dir: str | Path | None = None,
    *,
    spp: int | None = None,
    max_depth: int | None = None,
    noise_px: float | None = None,
    brackets: bool = True,
    with_object: bool = False,
    second_seed: bool = False,
    include_light_position: bool = False,
    variant: str | None = None,
) -> Path:
    """Render a scene (or reuse this session's render of it) and return its folder.

    Parameters
    ----------
    preset_or_description : a preset name of :mod:`examples.presets` or a description
    out_dir : if given, the scene is copied there and that folder is returned
    spp, max_depth, noise_px : override the description's samples per pixel, bounces,
        annotation pixel noise (px)
    brackets, with_object, second_seed, include_light_position : as in
        :func:`examples.mitsuba_scene.generate_scene` (the truth renders default to off here:
        they double or triple the render time)
    variant : Mitsuba variant (default ``llvm_ad_rgb`` when it works, else ``scalar_rgb``)

    Returns
    -------
    Path of the folder holding ``bundle/`` and ``truth.json``.
    """
    if isinstance(preset_or_description, str):
        desc = preset(preset_or_description)
    elif isinstance(preset_or_description, SceneDescription):
        desc = preset_or_description
    else:
        raise TypeError(
            f"expected a preset name or SceneDescription, got "
            f"{type(preset_or_description).__name__}"
        )
    changes = {
        k: v
        for k, v in (("spp", spp), ("max_depth", max_depth), ("noise_px", noise_px))
        if v is not None
    }
    if changes:
        desc = desc.replace(**changes)
    mitsuba_render.select_variant(variant)
    options = {
        "brackets": brackets,
        "with_object": with_object,
        "second_seed": second_seed,
        "include_light_position": include_light_position,
        "variant": mitsuba_render.variant_name(),
    }
    key = scene_key(desc, options)
    folder = _rendered.get(key)
    if folder is None:
        folder = _cache_root() / f"{desc.name}-{key}"
        if not (folder / "truth.json").is_file():
            # Render into a scratch folder, then rename: a half-written scene is never reused
            scratch = Path(tempfile.mkdtemp(prefix=f".{desc.name}-", dir=folder.parent))
            generate_scene(
                desc,
                scratch,
                variant=variant,
                brackets=brackets,
                with_object=with_object,
                second_seed=second_seed,
                include_light_position=include_light_position,
            )
            try:
                scratch.rename(folder)
            except OSError:  # another process finished the same scene first
                shutil.rmtree(scratch, ignore_errors=True)
        _rendered[key] = folder
    if out_dir is None:
        return folder
    out = Path(out_dir)
    shutil.copytree(folder, out, dirs_exist_ok=True)
    return out
