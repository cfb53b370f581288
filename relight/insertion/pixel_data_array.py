"""The extended Pixel Data Array of one view, stored so a re-render starts without re-reading.

Grosch, Müller, Kresse 2003 (section 3.1, after Loscos et al. 1999): after the first lighting
simulation every pixel keeps what an object insertion needs to update it: the visible 3D point
and normal, its polygon, patch and reflectance, the unoccluded direct light (the form factor to
the light times its intensity), the light's visibility, and the direct and indirect light; and
the view keeps the pixel-shaft hierarchy built over the points (:mod:`relight.insertion.shafts`).
The
buffers are those of the forward renderer (:func:`relight.transport.render_view.render_view`, one
sample
per pixel): this module only selects, stores and reloads them.

On disk a Pixel Data Array is a folder of ``.npy`` files, one per array (loaded memory-mapped,
read-only: a re-render touches only the pages of the pixels it changes) plus ``pixel_data.json``
(shape, counts, light box, the hierarchy's block size and padding).

==================  ==================================================================
``valid``           bool (H, W): the pixel sees a surface of the scene
``point``           float64 (H, W, 3), world metres; ``normal`` float32 (H, W, 3) unit,
                    towards the camera
``polygon``         int32 (H, W), index into the mesh's polygons (-1: none)
``patch``           int32 (H, W), radiosity patch (-1: none); ``patch_u``, ``patch_v``
                    float32 barycentrics in it (Embree's convention)
``reflectance``     float32 (H, W, 3), diffuse albedo
``E_unoccluded``    float32 (H, W, 3), direct irradiance without shadows, photo units
``visibility``      float32 (H, W), fraction of shadow rays that reached the light
``E_direct``        float32 (H, W, 3) and ``E_direct_stderr``
``E_indirect``      float32 (H, W, 3) and ``E_indirect_stderr``
``radiance``        float32 (H, W, 3): the model's L = rho/pi (E_direct + E_indirect)
``scene_free``      bool (H, W): no scene triangle can block a shadow ray of the pixel to
                    the light's box (:func:`relight.insertion.shafts.scene_free_pixels`): the update
                    casts its rays at the objects only (False everywhere when the Pixel
                    Data Array was built without the scene, or read from an older one)
``light_intensity`` float32 (H, W, 3), photo radiance units x m^2: the light's intensity
                    toward the pixel's point from its centre (0 where it sees nothing;
                    only when built with the light's intensity function)
==================  ==================================================================

``scene_free`` holds for the scene, light box and ray offset it was computed with: the
header keeps a digest of the scene's triangles, and :meth:`PixelData.scene_free_for` gives it
only to an update with the same scene and offset and a light inside the box; likewise
``light_intensity`` holds for one light, and :meth:`PixelData.light_intensity_for` gives it
only to an update whose light is at the same position and gives the same intensity at a few
of the pixels asked for (a spot check: a Pixel Data Array read for another light or
goniometric falls back to computing it).
"""

from __future__ import annotations

import hashlib
import json
import logging
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.insertion.shadow_rays import (  # noqa: F401 (re-exported: the update of a Pixel Data Array)
    LIGHT_POINTS_PER_CELL,
    DirectChange,
    LightModel,
    ShadowRayError,
    adaptive_direct_change,
    check_points,
    direct_change,
    direct_one_sample,
    direct_visibility,
    intensity_toward,
    light_sample_index,
    make_light,
)
from relight.insertion.shafts import ShaftHierarchy, build_hierarchy, scene_free_pixels

logger = logging.getLogger(__name__)

FORMAT = "relight-pixel-data/1"

ARRAYS = {
    "valid": np.bool_,
    "point": np.float64,
    "normal": np.float32,
    "polygon": np.int32,
    "patch": np.int32,
    "patch_u": np.float32,
    "patch_v": np.float32,
    "reflectance": np.float32,
    "E_unoccluded": np.float32,
    "visibility": np.float32,
    "E_direct": np.float32,
    "E_direct_stderr": np.float32,
    "E_indirect": np.float32,
    "E_indirect_stderr": np.float32,
    "radiance": np.float32,
    "scene_free": np.bool_,
    "light_intensity": np.float32,
}
"""The per-pixel arrays and their dtypes."""

OPTIONAL = ("scene_free",)
"""Arrays an older Pixel Data Array may lack (read as all False: nothing skipped)."""

ABSENT_OK = ("light_intensity",)
"""Arrays a Pixel Data Array may lack altogether (not kept: the update computes them)."""

SPOT_CHECKS = 8
"""Pixels at which :meth:`PixelData.light_intensity_for` compares the kept intensity with
the light's."""

SPOT_RTOL = 1e-5
"""Relative tolerance of that check (the kept values are float32: ~6e-8)."""

_DIGESTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Scene digests per ray caster (:func:`scene_digest`), computed once."""


def scene_digest(scene) -> str:
    """A digest of a ray caster's triangles (float64 world vertices), kept per caster."""
    digest = _DIGESTS.get(scene)
    if digest is None:
        tri = np.ascontiguousarray(np.asarray(scene.vertices, np.float64)[scene.faces])
        digest = hashlib.blake2b(tri.tobytes(), digest_size=16).hexdigest()
        _DIGESTS[scene] = digest
    return digest


class PixelDataError(ValueError):
    """A Pixel Data Array that cannot be built or read (says which array or file)."""


@dataclass(frozen=True)
class PixelData:
    """Per-pixel data of one view and its shaft hierarchy (see the module docstring).

    Attributes
    ----------
    arrays : dict name -> array, the per-pixel arrays of :data:`ARRAYS`, each (H, W, ...)
    hierarchy : ShaftHierarchy over ``point`` where ``valid``
    shadow_rays : int, shadow rays per pixel of the first simulation
    ray_offset_m : float, metres: secondary rays leave surfaces by this much
    light_position : float64 (3,); light_extent : float64 (3,) (zeros: a point light)
    indirect_method : str, how ``E_indirect`` was computed
    """

    arrays: dict
    hierarchy: ShaftHierarchy
    shadow_rays: int
    ray_offset_m: float
    light_position: np.ndarray
    light_extent: np.ndarray
    indirect_method: str = ""
    scene_digest: str = ""
    """:func:`scene_digest` of the scene ``scene_free`` was computed against ("" none)."""

    def scene_free_for(self, scene, ray_offset_m: float, light_points: np.ndarray):
        """bool (H * W,) ``scene_free`` if it holds for an update with this scene (its
        digest), ray offset (metres) and light points (P, 3) world metres (inside the
        hierarchy's light box), else None (the update casts every scene ray)."""
        free = self.arrays.get("scene_free")
        h = self.hierarchy
        pts = np.asarray(light_points, np.float64).reshape(-1, 3)
        if (
            free is None
            or not self.scene_digest
            or float(ray_offset_m) != self.ray_offset_m
            or not ((pts >= h.light_min).all() and (pts <= h.light_max).all())
            or scene_digest(scene) != self.scene_digest
        ):
            return None
        return np.asarray(free).reshape(-1)

    def light_intensity_for(self, light: LightModel, flat_index: np.ndarray):
        """float32 (N, 3) ``light_intensity`` at the pixels ``flat_index`` (N,) (flat, valid)
        if it is that of ``light`` (its centre at this array's light position, and its
        intensity function giving the kept values to :data:`SPOT_RTOL` at
        :data:`SPOT_CHECKS` of the pixels, evenly spread over ``flat_index``), else None."""
        kept = self.arrays.get("light_intensity")
        idx = np.asarray(flat_index, np.int64).reshape(-1)
        position = np.asarray(light.sampler.position, np.float64)
        if kept is None or not np.array_equal(position, self.light_position):
            return None
        flat = np.asarray(kept).reshape(-1, 3)
        values = np.take(flat, idx, axis=0)
        if idx.size == 0:
            return values
        check = np.unique(np.linspace(0, idx.size - 1, min(SPOT_CHECKS, idx.size)).astype(int))
        points = np.take(np.asarray(self.point).reshape(-1, 3), idx[check], axis=0)
        want = intensity_toward(light.intensity_fn, position, points)
        got = np.take(values, check, axis=0).astype(np.float64)
        scale = SPOT_RTOL * max(float(np.abs(want).max()), 1e-300)
        if want.shape != got.shape or not (np.abs(got - want) <= scale).all():
            return None
        return values

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def shape(self) -> tuple[int, int]:
        return self.hierarchy.shape

    @property
    def memory_bytes(self) -> int:
        """Bytes of every per-pixel array and of the hierarchy's node boxes."""
        return int(sum(a.nbytes for a in self.arrays.values()) + self.hierarchy.memory_bytes)

    @property
    def bytes_per_pixel(self) -> float:
        return self.memory_bytes / float(self.shape[0] * self.shape[1])


def pixel_data_from_render(
    render,
    light_position: np.ndarray,
    light_extent: np.ndarray | None,
    *,
    shadow_rays: int,
    ray_offset_m: float,
    block_size: int = 8,
    scene=None,
    intensity_fn=None,
) -> PixelData:
    """Select a one-sample-per-pixel render's buffers and build the shaft hierarchy over them.

    Parameters
    ----------
    render : :class:`relight.transport.render_view.ViewRender` with ``supersample == 1``, rendered
        without inserted objects
    light_position : float (3,), metres; light_extent : float (3,) box size or None
    shadow_rays : int, the shadow rays per pixel the render used
    ray_offset_m : float, metres, the render's secondary-ray offset (pads the shafts)
    block_size : int, leaf block edge of the hierarchy, pixels
    scene : optional RayCaster over the real geometry (the render's): ``scene_free`` is
        computed against its triangles (without it, all False)
    intensity_fn : optional, the light's ``I(dir_in_world) -> (N, 3)``
        (:class:`relight.insertion.shadow_rays.LightModel`): ``light_intensity`` is kept (12 bytes a
        pixel), else not

    Returns
    -------
    PixelData

    Raises
    ------
    PixelDataError
        A supersampled render, or one with inserted objects.
    """
    if int(render.supersample) != 1:
        raise PixelDataError(
            f"the Pixel Data Array keeps one sample per pixel; got a render with supersample="
            f"{render.supersample}"
        )
    if (np.asarray(render.geom_id) > 0).any():
        raise PixelDataError("the render shows inserted objects: render the scene alone")
    H, W = render.radiance.shape[:2]
    arrays = {
        "valid": render.hit,
        "point": render.point,
        "normal": render.normal,
        "polygon": render.polygon,
        "patch": render.patch,
        "patch_u": render.patch_u,
        "patch_v": render.patch_v,
        "reflectance": render.reflectance,
        "E_unoccluded": render.E_unoccluded,
        "visibility": render.visibility,
        "E_direct": render.E_direct,
        "E_direct_stderr": render.E_direct_stderr,
        "E_indirect": render.E_indirect,
        "E_indirect_stderr": render.E_indirect_stderr,
        "radiance": render.radiance,
        "scene_free": np.zeros((H, W), bool),
    }
    arrays = {
        k: np.ascontiguousarray(np.asarray(v).reshape(H, W, *np.shape(v)[2:]), ARRAYS[k])
        for k, v in arrays.items()
    }
    extent = np.zeros(3) if light_extent is None else np.asarray(light_extent, np.float64)
    hierarchy = build_hierarchy(
        arrays["point"],
        arrays["valid"],
        light_position,
        extent,
        block_size=block_size,
        pad_m=2.0 * float(ray_offset_m),
    )
    digest = ""
    if scene is not None:
        triangles = np.asarray(scene.vertices, np.float64)[scene.faces]
        arrays["scene_free"] = scene_free_pixels(
            hierarchy, triangles, arrays["normal"], float(ray_offset_m)
        )
        digest = scene_digest(scene)
    if intensity_fn is not None:
        centre = np.asarray(light_position, np.float64).reshape(3)
        kept = np.zeros((H * W, 3), np.float32)
        seen = np.flatnonzero(arrays["valid"].reshape(-1))
        kept[seen] = intensity_toward(
            intensity_fn, centre, arrays["point"].reshape(-1, 3)[seen]
        ).astype(np.float32)
        arrays["light_intensity"] = kept.reshape(H, W, 3)
    return PixelData(
        arrays=arrays,
        hierarchy=hierarchy,
        shadow_rays=int(shadow_rays),
        ray_offset_m=float(ray_offset_m),
        light_position=np.asarray(light_position, np.float64),
        light_extent=extent,
        indirect_method=str(getattr(render, "indirect_method", "")),
        scene_digest=digest,
    )


def save_pixel_data(data: PixelData, directory: Path) -> None:
    """Write ``data`` as one ``.npy`` per array, the hierarchy's levels, and a JSON header."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for name, arr in data.arrays.items():
        np.save(directory / f"{name}.npy", np.ascontiguousarray(arr))
    h = data.hierarchy
    for k, (lo, hi) in enumerate(zip(h.level_min, h.level_max, strict=True)):
        np.save(directory / f"shaft_level{k}_min.npy", lo)
        np.save(directory / f"shaft_level{k}_max.npy", hi)
    meta = {
        "format": FORMAT,
        "height": h.shape[0],
        "width": h.shape[1],
        "shadow_rays": data.shadow_rays,
        "ray_offset_m": data.ray_offset_m,
        "light_position": data.light_position.tolist(),
        "light_extent": data.light_extent.tolist(),
        "indirect_method": data.indirect_method,
        "scene_digest": data.scene_digest,
        "hierarchy": {
            "block_size": h.block_size,
            "levels": h.levels,
            "pad_m": h.pad_m,
            "light_min": h.light_min.tolist(),
            "light_max": h.light_max.tolist(),
        },
        "memory_bytes": data.memory_bytes,
        "bytes_per_pixel": data.bytes_per_pixel,
    }
    (directory / "pixel_data.json").write_text(json.dumps(meta, indent=1))


def _load(path: Path, mmap: bool) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise PixelDataError(f"{path}: cannot read Pixel Data array: {exc}") from exc


def load_pixel_data(directory: Path, mmap: bool = True) -> PixelData:
    """Read what :func:`save_pixel_data` wrote; arrays memory-mapped read-only if ``mmap``.

    Raises
    ------
    PixelDataError
        Missing or unreadable files, a wrong format tag, arrays of the wrong shape.
    """
    directory = Path(directory)
    meta_path = directory / "pixel_data.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PixelDataError(f"{meta_path}: cannot read Pixel Data header: {exc}") from exc
    if meta.get("format") != FORMAT:
        raise PixelDataError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    H, W = int(meta["height"]), int(meta["width"])
    arrays = {}
    for name in ARRAYS:
        if name in ABSENT_OK and not (directory / f"{name}.npy").exists():
            continue
        if name in OPTIONAL and not (directory / f"{name}.npy").exists():
            arrays[name] = np.zeros((H, W), ARRAYS[name])
            continue
        arr = _load(directory / f"{name}.npy", mmap)
        if arr.shape[:2] != (H, W):
            raise PixelDataError(
                f"{directory / (name + '.npy')}: shape {arr.shape}, expected ({H}, {W}, ...)"
            )
        arrays[name] = arr
    hm = meta["hierarchy"]
    levels = int(hm["levels"])
    lo = tuple(_load(directory / f"shaft_level{k}_min.npy", mmap) for k in range(levels))
    hi = tuple(_load(directory / f"shaft_level{k}_max.npy", mmap) for k in range(levels))
    hierarchy = ShaftHierarchy(
        shape=(H, W),
        block_size=int(hm["block_size"]),
        light_min=np.asarray(hm["light_min"], np.float64),
        light_max=np.asarray(hm["light_max"], np.float64),
        level_min=lo,
        level_max=hi,
        points=arrays["point"],
        valid=arrays["valid"],
        pad_m=float(hm["pad_m"]),
    )
    return PixelData(
        arrays=arrays,
        hierarchy=hierarchy,
        shadow_rays=int(meta["shadow_rays"]),
        ray_offset_m=float(meta["ray_offset_m"]),
        light_position=np.asarray(meta["light_position"], np.float64),
        light_extent=np.asarray(meta["light_extent"], np.float64),
        indirect_method=str(meta.get("indirect_method", "")),
        scene_digest=str(meta.get("scene_digest", "")),
    )
