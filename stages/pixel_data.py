"""The extended Pixel Data Array of one view, stored so a re-render starts without re-reading.

Grosch, Müller, Kresse 2003 (section 3.1, after Loscos et al. 1999): after the first lighting
simulation every pixel keeps what an object insertion needs to update it: the visible 3D point
and normal, its polygon, patch and reflectance, the unoccluded direct light (the form factor to
the light times its intensity), the light's visibility, and the direct and indirect light; and
the view keeps the pixel-shaft hierarchy built over the points (:mod:`stages.shafts`). The
buffers are those of the forward renderer (:func:`stages.render_view.render_view`, one sample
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
==================  ==================================================================
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.direct_light import MIN_DISTANCE_M, LightSampler
from stages.raycast import ObjectInstance, RayCaster
from stages.shafts import ShaftHierarchy, build_hierarchy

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
}
"""The per-pixel arrays and their dtypes."""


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
) -> PixelData:
    """Select a one-sample-per-pixel render's buffers and build the shaft hierarchy over them.

    Parameters
    ----------
    render : :class:`stages.render_view.ViewRender` with ``supersample == 1``, rendered
        without inserted objects
    light_position : float (3,), metres; light_extent : float (3,) box size or None
    shadow_rays : int, the shadow rays per pixel the render used
    ray_offset_m : float, metres, the render's secondary-ray offset (pads the shafts)
    block_size : int, leaf block edge of the hierarchy, pixels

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
    return PixelData(
        arrays=arrays,
        hierarchy=hierarchy,
        shadow_rays=int(shadow_rays),
        ray_offset_m=float(ray_offset_m),
        light_position=np.asarray(light_position, np.float64),
        light_extent=extent,
        indirect_method=str(getattr(render, "indirect_method", "")),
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
    )


# ----------------------------------------------------------------------------------------
# Updating the pixels' direct light: visibility recomputed by jittered shadow rays (3.1)

RAYS_PER_CHUNK = 1 << 19
"""Shadow rays set up (and cast) per batch."""

LIGHT_POINTS_PER_CELL = 8
"""Precomputed random points per finest cell of the light's box (paper, section 3.1)."""


@dataclass(frozen=True)
class LightModel:
    """The light as insertion uses it: intensity and the jittered grid of its box.

    Attributes
    ----------
    intensity_fn : ``I(dir_in_world (N, 3) unit, from the light) -> (N, 3)`` RGB, photo
        radiance units x m^2 (e.g. a :class:`stages.goniometric.Goniometric`'s
        ``intensity_world`` in its frame)
    sampler : LightSampler over the light's box
    """

    intensity_fn: Callable[[np.ndarray], np.ndarray]
    sampler: LightSampler

    @property
    def min_distance_m(self) -> float:
        """The clamp on r of :func:`stages.direct_light.direct_irradiance`."""
        return max(MIN_DISTANCE_M, 0.5 * float(self.sampler.extent.max()))

    def samples_for(self, n: int, at_least: int = 1) -> int:
        """The sample count used for n asked: 1 for a point light, else n clipped to
        [at_least, the grid's cells] (:func:`stages.direct_light.direct_irradiance` needs 2
        to estimate its error)."""
        if self.sampler.is_point:
            return 1
        return max(int(at_least), min(int(n), self.sampler.max_samples))


def make_light(
    intensity_fn: Callable[[np.ndarray], np.ndarray],
    position: np.ndarray,
    extent: np.ndarray | None,
    max_rays: int,
    rng: np.random.Generator,
) -> LightModel:
    """A :class:`LightModel` whose grid is split finely enough for ``max_rays`` samples."""
    levels = max(1, int(math.ceil(math.log2(max(int(max_rays), 2)))))
    return LightModel(
        intensity_fn, LightSampler(position, extent, levels, LIGHT_POINTS_PER_CELL, rng)
    )


@dataclass(frozen=True)
class DirectChange:
    """The change of direct irradiance at N points when the objects are inserted.

    Attributes
    ----------
    dE : float64 (N, 3), E_with - E_without (<= 0), photo radiance units
    stderr : float64 (N, 3), its standard error over the light samples
    n_samples : int64 (N,), light samples used per point
    changed : bool (N,), some sample was blocked by an object and not by the scene
    object_rays, scene_rays : int, rays cast at the objects and at the scene
    """

    dE: np.ndarray
    stderr: np.ndarray
    n_samples: np.ndarray
    changed: np.ndarray
    object_rays: int
    scene_rays: int

    @property
    def rays(self) -> int:
        return self.object_rays + self.scene_rays


def check_points(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or n.shape != x.shape:
        raise PixelDataError(f"points and normals must both be (N, 3), got {x.shape}, {n.shape}")
    length = np.linalg.norm(n, axis=1)
    bad = ~np.isfinite(x).all(axis=1) | ~np.isfinite(length) | (length < 1e-12)
    if bad.any():
        raise PixelDataError(
            f"{int(bad.sum())} points or normals are not finite or zero (first: {np.argmax(bad)})"
        )
    return x, n / length[:, None]


def direct_change(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    n_samples: int,
    light: LightModel,
    objects: list[ObjectInstance],
    scene: RayCaster,
    ray_offset_m: float,
) -> DirectChange:
    """The direct light the objects take from surface points (shadow rays, fused passes).

    Every sample k of the light's jittered grid is cast at the objects first (each in its own
    frame); only the rays an object blocks are cast at the scene. The light lost is
    ``dE = -I(w_c) sum_k w_k cos_k / r_k^2`` over the samples blocked by an object and not by
    the scene, with the goniometric taken toward the light's centre once per point (as the
    paper's unoccluded form factor; it changes little over a light box of a few centimetres)
    and the distance clamped like :func:`stages.direct_light.direct_irradiance`.

    Parameters
    ----------
    points, normals : float (N, 3): points on the scene (metres) and their unit normals
    keys : int (N,): which precomputed light points each point gets (distinct per pixel)
    n_samples : int: light samples per point (1 for a point light)
    light : LightModel
    objects : the inserted objects, each with its BVH in its own frame
    scene : RayCaster over the real geometry
    ray_offset_m : float, metres: rays leave the surface and stop short of the light by this

    Returns
    -------
    DirectChange
    """
    x, nrm = check_points(points, normals)
    keys = np.asarray(keys, dtype=np.int64)
    N = x.shape[0]
    if keys.shape != (N,):
        raise PixelDataError(f"keys must have shape ({N},), got {keys.shape}")
    n = light.samples_for(n_samples)
    w = light.sampler.weights(n)
    r_min = light.min_distance_m
    G = np.zeros(N)  # sum_k w_k g_k, g_k = cos_k / r_k^2 of the samples that changed
    G_var = np.zeros(N)  # n/(n-1) sum_k w_k^2 (g_k - G)^2
    obj_rays = scene_rays = 0
    step = max(1, RAYS_PER_CHUNK // n)
    for s in range(0, N, step):
        sl = slice(s, min(N, s + step))
        xs, ns = x[sl], nrm[sl]
        m = xs.shape[0]
        lpts = light.sampler.samples(n, keys[sl]).reshape(-1, 3)
        o = xs + ray_offset_m * ns
        seg = lpts - np.repeat(o, n, axis=0)  # from the offset origin to each sample
        seg_len = np.sqrt(np.einsum("ij,ij->i", seg, seg))

        # Cast at each object in its own frame, each ray stopping short of the light
        blocked = np.zeros(m * n, bool)
        tfar = seg_len - ray_offset_m  # metres along the world ray
        for obj in objects:
            todo = None if not blocked.any() else np.flatnonzero(~blocked)
            if todo is not None and todo.size == 0:
                break
            A, t = obj.object_from_world[:3, :3], obj.object_from_world[:3, 3]
            seg_t = seg if todo is None else seg[todo]
            o_k = o @ A.T + t
            o_k = np.repeat(o_k, n, axis=0) if todo is None else o_k[todo // n]
            if np.allclose(A @ A.T, np.eye(3)):  # rigid: lengths (and tfar) are kept
                d_k = seg_t if np.allclose(A, np.eye(3)) else seg_t @ A.T
                tfar_k = tfar if todo is None else tfar[todo]
            else:
                d_k = seg_t @ A.T
                scale = np.sqrt(np.einsum("ij,ij->i", d_k, d_k)) / np.maximum(
                    seg_len if todo is None else seg_len[todo], 1e-300
                )
                tfar_k = (tfar if todo is None else tfar[todo]) * scale
            b = obj.caster.occluded(o_k, d_k, 0.0, tfar_k)
            if todo is None:
                blocked = b
            else:
                blocked[todo] = b
            obj_rays += int(b.size)
        hit = np.flatnonzero(blocked)
        if hit.size == 0:
            continue

        # Those rays only: above the horizon, and not blocked by the scene already
        pi = hit // n
        to_light = lpts[hit] - xs[pi]
        r2 = np.einsum("ij,ij->i", to_light, to_light)
        cos = np.einsum("ij,ij->i", to_light, ns[pi]) / np.sqrt(np.maximum(r2, 1e-300))
        up = np.flatnonzero(cos > 0)
        if up.size:
            free = ~scene.occluded(o[pi[up]], seg[hit[up]], 0.0, tfar[hit[up]])
            scene_rays += int(up.size)
            up = up[free]
        if up.size == 0:
            continue
        # Per point with a change: G = sum_k w_k g_k and its spread over the samples
        rows, local = np.unique(pi[up], return_inverse=True)
        g = np.zeros((rows.size, n))
        g[local, hit[up] % n] = cos[up] / np.maximum(r2[up], r_min**2)
        G_rows = g @ w
        G[s + rows] = G_rows
        if n > 1:
            G_var[s + rows] = n / (n - 1) * ((g - G_rows[:, None]) ** 2 @ w**2)

    # The light's intensity toward each changed point, from the light's centre
    changed = G > 0
    dE = np.zeros((N, 3))
    stderr = np.zeros((N, 3))
    idx = np.flatnonzero(changed)
    if idx.size:
        to_c = light.sampler.position - x[idx]
        u = to_c / np.linalg.norm(to_c, axis=1, keepdims=True)
        intensity = np.asarray(light.intensity_fn(-u), dtype=np.float64)
        if intensity.shape != (idx.size, 3) or not np.isfinite(intensity).all():
            raise PixelDataError("the light's intensity function gave NaN or a wrong shape")
        dE[idx] = -intensity * G[idx, None]
        stderr[idx] = intensity * np.sqrt(G_var[idx])[:, None]
    return DirectChange(
        dE=dE,
        stderr=stderr,
        n_samples=np.full(N, n, np.int64),
        changed=changed,
        object_rays=obj_rays,
        scene_rays=scene_rays,
    )


def adaptive_direct_change(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    E_reference: np.ndarray,
    light: LightModel,
    objects: list[ObjectInstance],
    scene: RayCaster,
    ray_offset_m: float,
    *,
    min_rays: int,
    max_rays: int,
    rel_stderr: float,
) -> DirectChange:
    """:func:`direct_change` with the paper's oracle choosing the rays per point.

    Every point starts with ``min_rays`` samples; while the standard error of its ``dE``
    exceeds ``rel_stderr`` x its irradiance ``E_reference`` (a point whose samples all agree,
    wholly lit or wholly shadowed, has none) it is redone with 4x more, up to ``max_rays``.

    Parameters
    ----------
    E_reference : float (N, 3), the points' irradiance without the objects (direct +
        indirect), photo radiance units: the scale of the error allowed
    min_rays, max_rays : int, 1 <= min_rays <= max_rays
    rel_stderr : float > 0

    Returns
    -------
    DirectChange; ``object_rays`` and ``scene_rays`` count every pass.
    """
    if not (1 <= int(min_rays) <= int(max_rays)) or not rel_stderr > 0:
        raise PixelDataError(
            f"oracle needs 1 <= min_rays <= max_rays and rel_stderr > 0, got {min_rays}, "
            f"{max_rays}, {rel_stderr}"
        )
    x, nrm = check_points(points, normals)
    N = x.shape[0]
    keys = np.asarray(keys, dtype=np.int64)
    target = rel_stderr * np.asarray(E_reference, dtype=np.float64).reshape(N, 3).max(axis=1)
    out = DirectChange(
        np.zeros((N, 3)), np.zeros((N, 3)), np.zeros(N, np.int64), np.zeros(N, bool), 0, 0
    )
    rays = [0, 0]
    todo = np.arange(N)
    n = int(min_rays)
    while todo.size:
        d = direct_change(x[todo], nrm[todo], keys[todo], n, light, objects, scene, ray_offset_m)
        out.dE[todo], out.stderr[todo] = d.dE, d.stderr
        out.n_samples[todo], out.changed[todo] = d.n_samples, d.changed
        rays[0] += d.object_rays
        rays[1] += d.scene_rays
        if n >= max_rays or light.sampler.is_point:
            break
        # The oracle: more rays only where the estimate is still too uncertain
        todo = todo[d.stderr.max(axis=1) > target[todo]]
        n = min(4 * n, int(max_rays))
    return DirectChange(out.dE, out.stderr, out.n_samples, out.changed, rays[0], rays[1])


def direct_one_sample(points, normals, keys, light, caster, ray_offset_m):
    """Direct irradiance (N, 3) from one jittered light sample per point (a gather ray's
    secondary light: unbiased, its noise averaged by the gather)."""
    x, n = check_points(points, normals)
    lpt = light.sampler.samples(1, np.asarray(keys, np.int64)).reshape(-1, 3)
    to_light = lpt - x
    r = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))
    cos = np.einsum("ij,ij->i", to_light, n) / np.maximum(r, 1e-300)
    E = np.zeros((x.shape[0], 3))
    up = np.flatnonzero((cos > 0) & (r > 0))
    if up.size == 0:
        return E
    o = x[up] + ray_offset_m * n[up]
    seg = lpt[up] - o
    free = ~caster.occluded(o, seg, 0.0, np.linalg.norm(seg, axis=1) - ray_offset_m)
    up = up[free]
    intensity = np.asarray(light.intensity_fn(-to_light[up] / r[up, None]), np.float64)
    E[up] = intensity * (cos[up] / np.maximum(r[up], light.min_distance_m) ** 2)[:, None]
    return E


def direct_visibility(
    points: np.ndarray,
    normals: np.ndarray,
    keys: np.ndarray,
    n_samples: int,
    light: LightModel,
    caster,
    ray_offset_m: float,
    intensity: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The paper's direct light: the unoccluded irradiance from the light's centre, weighted
    with the visibility of its jittered grid (section 3.1). One intensity look-up per point
    (the goniometric is taken constant over the light's box, as its form factor is).

    Parameters
    ----------
    points, normals : float (N, 3); keys : int (N,), which precomputed light points
    n_samples : int, shadow rays per point; light : LightModel
    caster : anything with ``occluded`` (the scene and the objects); ray_offset_m : metres
    intensity : optional float (N, 3): the light's intensity toward the points, when the
        caller has it (e.g. once per pixel for its sub-pixels)

    Returns
    -------
    E float64 (N, 3), its standard error (N, 3) over the samples, rays cast.
    """
    x, nrm = check_points(points, normals)
    N = x.shape[0]
    keys = np.asarray(keys, dtype=np.int64)
    n = light.samples_for(n_samples)
    w = light.sampler.weights(n)
    to_c = light.sampler.position - x
    r_c = np.sqrt(np.einsum("ij,ij->i", to_c, to_c))
    cos_c = np.einsum("ij,ij->i", to_c, nrm) / np.maximum(r_c, 1e-300)
    E = np.zeros((N, 3))
    se = np.zeros((N, 3))
    up = np.flatnonzero(cos_c > 0)
    if up.size == 0:
        return E, se, 0
    if intensity is None:
        I_up = np.asarray(light.intensity_fn(-to_c[up] / r_c[up, None]), np.float64)
    else:
        I_up = np.asarray(intensity, np.float64).reshape(N, 3)[up]
    E_unocc = I_up * (cos_c[up] / np.maximum(r_c[up], light.min_distance_m) ** 2)[:, None]
    # Visibility of the jittered samples (each above the point's horizon)
    lpts = light.sampler.samples(n, keys[up]).reshape(up.size, n, 3)
    o = x[up] + ray_offset_m * nrm[up]
    seg = (lpts - o[:, None, :]).reshape(-1, 3)
    length = np.sqrt(np.einsum("ij,ij->i", seg, seg))
    above = np.einsum("ij,ij->i", seg, np.repeat(nrm[up], n, axis=0)) > 0
    V = np.zeros(up.size * n)
    todo = np.flatnonzero(above)
    o_r = np.repeat(o, n, axis=0)
    V[todo] = ~caster.occluded(o_r[todo], seg[todo], 0.0, length[todo] - ray_offset_m)
    V = V.reshape(up.size, n)
    vis = V @ w
    E[up] = E_unocc * vis[:, None]
    if n > 1:
        spread = np.sqrt(n / (n - 1) * ((V - vis[:, None]) ** 2 @ w**2))
        se[up] = E_unocc * spread[:, None]
    return E, se, int(todo.size)
