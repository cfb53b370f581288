"""The extended Pixel Data Array of one view, kept so a re-render starts without re-reading.

Grosch, Müller, Kresse 2003 (section 3.1, after Loscos et al. 1999): after the first lighting
simulation every pixel keeps what an object insertion needs to update it: the visible 3D point
and normal, its polygon, patch and reflectance, the unoccluded direct light (the form factor to
the light times its intensity), the light's visibility, and the direct and indirect light; and
the view keeps the pixel-shaft hierarchy built over the points
(:mod:`relight.insertion.shaft_hierarchy`). The buffers are those of the forward renderer
(:func:`relight.transport.render_view.render_view`, one sample per pixel): this module only
selects and checks them. On disk a Pixel Data Array is the ``pixel_data`` artifact
(:mod:`relight.core.artifacts.pixel_data`: a folder of ``.npy`` files, loaded memory-mapped).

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
                    the light's box (:func:`relight.insertion.scene_free.scene_free_pixels`):
                    the update casts its rays at the objects only (False everywhere when the
                    Pixel Data Array was built without the scene, or read from an older one)
``light_intensity`` float32 (H, W, 3), photo radiance units x m^2: the light's intensity
                    toward the pixel's point from its centre (0 where it sees nothing;
                    only when built with ``keep_intensity``)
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
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from relight.core.light import Light
from relight.insertion.scene_free import scene_free_pixels
from relight.insertion.shaft_hierarchy import ShaftHierarchy, build_hierarchy

if TYPE_CHECKING:
    from relight.transport.raycast import RayCaster
    from relight.transport.render_view import ViewRender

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

SPOT_CHECKS = 8
"""Pixels at which :meth:`PixelData.light_intensity_for` compares the kept intensity with
the light's."""

SPOT_RTOL = 1e-5
"""Relative tolerance of that check (the kept values are float32: ~6e-8)."""

_DIGESTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Scene digests per ray caster (:func:`scene_digest`), computed once."""


def scene_digest(scene: RayCaster) -> str:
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

    arrays: dict[str, np.ndarray]
    hierarchy: ShaftHierarchy
    shadow_rays: int
    ray_offset_m: float
    light_position: np.ndarray
    light_extent: np.ndarray
    indirect_method: str = ""
    scene_digest: str = ""
    """:func:`scene_digest` of the scene ``scene_free`` was computed against ("" none)."""

    def scene_free_for(
        self, scene: RayCaster, ray_offset_m: float, light_points: np.ndarray
    ) -> np.ndarray | None:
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

    def light_intensity_for(self, light: Light, flat_index: np.ndarray) -> np.ndarray | None:
        """float32 (N, 3) ``light_intensity`` at the pixels ``flat_index`` (N,) (flat, valid)
        if it is that of ``light`` (its centre at this array's light position, and its
        intensity function giving the kept values to :data:`SPOT_RTOL` at
        :data:`SPOT_CHECKS` of the pixels, evenly spread over ``flat_index``), else None."""
        kept = self.arrays.get("light_intensity")
        idx = np.asarray(flat_index, np.int64).reshape(-1)
        position = np.asarray(light.position_in_world, np.float64)
        if kept is None or not np.array_equal(position, self.light_position):
            return None
        flat = np.asarray(kept).reshape(-1, 3)
        values = np.take(flat, idx, axis=0)
        if idx.size == 0:
            return values
        check = np.unique(np.linspace(0, idx.size - 1, min(SPOT_CHECKS, idx.size)).astype(int))
        points = np.take(np.asarray(self.point).reshape(-1, 3), idx[check], axis=0)
        want = light.intensity_toward(points)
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
    render: ViewRender,
    light: Light,
    *,
    shadow_rays: int,
    ray_offset_m: float,
    block_size: int = 8,
    scene: RayCaster | None = None,
    keep_intensity: bool = True,
) -> PixelData:
    """Select a one-sample-per-pixel render's buffers and build the shaft hierarchy over them.

    Parameters
    ----------
    render : the forward render of the view with ``supersample == 1``, rendered without
        inserted objects
    light : the light it was rendered with (its position, extent and intensity; no sampler
        needed)
    shadow_rays : int, the shadow rays per pixel the render used
    ray_offset_m : float, metres, the render's secondary-ray offset (pads the shafts)
    block_size : int, leaf block edge of the hierarchy, pixels
    scene : optional RayCaster over the real geometry (the render's): ``scene_free`` is
        computed against its triangles (without it, all False)
    keep_intensity : keep ``light_intensity``, the light's intensity toward every pixel
        (12 bytes a pixel), so an update with this light need not compute it

    Returns
    -------
    PixelData

    Raises
    ------
    PixelDataError
        A supersampled render, or one with inserted objects.
    """
    arrays = _render_arrays(render)
    hierarchy = build_hierarchy(
        arrays["point"],
        arrays["valid"],
        light.position_in_world,
        light.extent_m,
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
    if keep_intensity:
        arrays["light_intensity"] = _intensity_toward_pixels(light, arrays)
    return PixelData(
        arrays=arrays,
        hierarchy=hierarchy,
        shadow_rays=int(shadow_rays),
        ray_offset_m=float(ray_offset_m),
        light_position=np.asarray(light.position_in_world, np.float64),
        light_extent=np.asarray(light.extent_m, np.float64),
        indirect_method=str(render.indirect_method),
        scene_digest=digest,
    )


def _render_arrays(render: ViewRender) -> dict[str, np.ndarray]:
    """The render's per-pixel buffers as the arrays of :data:`ARRAYS` (H, W, ...), C-ordered
    in their dtypes, with ``scene_free`` all False."""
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
    return {
        k: np.ascontiguousarray(np.asarray(v).reshape(H, W, *np.shape(v)[2:]), ARRAYS[k])
        for k, v in arrays.items()
    }


def _intensity_toward_pixels(light: Light, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """float32 (H, W, 3): the light's intensity toward each valid pixel's ``point`` from its
    centre (:meth:`relight.core.light.Light.intensity_toward`), 0 where it sees nothing."""
    H, W = arrays["valid"].shape
    kept = np.zeros((H * W, 3), np.float32)
    seen = np.flatnonzero(arrays["valid"].reshape(-1))
    kept[seen] = light.intensity_toward(arrays["point"].reshape(-1, 3)[seen]).astype(np.float32)
    return kept.reshape(H, W, 3)
