"""A small Python description of a synthetic room: quads, boxes, camera, spot light, settings.

The scenes the accuracy tests of relight (Grosch, Müller, Kresse 2003) render with Mitsuba 3
are rooms of axis-aligned rectangles. Everything here is a frozen dataclass of plain numbers
(metres, degrees, linear RGB), checked on construction, so a description can be hashed
(:meth:`SceneDescription.to_dict`) and a test session renders each one once.

World frame: right-handed, z up; the room spans [0, sx] x [0, sy] x [0, sz]. Polygon names
follow the shared example room: ``floor`` (z = 0), ``ceiling``, ``left_wall`` (x = 0),
``right_wall`` (x = sx), ``front_wall`` (y = 0), ``back_wall`` (y = sy); a box named ``box``
has ``box_top``, ``box_front`` (y = min), ``box_back``, ``box_left`` (x = min), ``box_right``
(it stands on the floor and has no bottom).

=====================  =============================================================
class                  what it describes
=====================  =============================================================
:class:`Quad`          one named polygon: a rectangle, corners counter-clockwise seen
                       from its front (the side its normal points to), RGB albedo
:class:`Room`          the six walls of an axis-aligned room (normals point inward)
:class:`Box`           an axis-aligned box standing on the floor (normals outward)
:class:`Camera`        pinhole from position / look-at / up, horizontal fov, image size
:class:`SpotLight`     Mitsuba ``spot``: position, aim, RGB intensity, cutoff / beam,
                       optional projected texture (an asymmetric luminaire)
:class:`Sphere`        the object inserted by the bundle's ``render`` section
:class:`RenderSettings`, :class:`AnnotationSettings`, :class:`BracketSettings`
:class:`SceneDescription`  all of the above
=====================  =============================================================
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

Vec3 = tuple[float, float, float]
RGB = tuple[float, float, float]


class SceneDescriptionError(ValueError):
    """A scene description is inconsistent (degenerate quad, bad angle, unknown polygon...)."""


def _vec3(value, where: str) -> Vec3:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise SceneDescriptionError(f"{where}: expected 3 finite numbers, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _rgb01(value, where: str) -> RGB:
    rgb = _vec3(value, where)
    if min(rgb) < 0.0 or max(rgb) >= 1.0:
        raise SceneDescriptionError(f"{where}: albedo must be in [0, 1), got {rgb}")
    return rgb


@dataclass(frozen=True)
class Quad:
    """One polygon: a rectangle ``corners`` (4 x 3, metres), counter-clockwise seen from the
    front, so ``(c1 - c0) x (c3 - c0)`` is the front normal; ``rgb`` its diffuse albedo.

    ``solid`` names the box it belongs to (shadow annotations skip rays that re-enter the box
    whose corner cast them); the room's walls have ``solid=""``.
    """

    name: str
    corners: tuple[Vec3, Vec3, Vec3, Vec3]
    rgb: RGB
    solid: str = ""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise SceneDescriptionError(f"quad name {self.name!r}: use letters, digits and _")
        corners = tuple(
            _vec3(c, f"quad {self.name!r} corner {i}") for i, c in enumerate(self.corners)
        )
        if len(corners) != 4:
            raise SceneDescriptionError(f"quad {self.name!r}: needs 4 corners")
        object.__setattr__(self, "corners", corners)
        object.__setattr__(self, "rgb", _rgb01(self.rgb, f"quad {self.name!r} rgb"))
        c = np.array(corners)
        a, b = c[1] - c[0], c[3] - c[0]
        size = max(np.linalg.norm(a), np.linalg.norm(b))
        if min(np.linalg.norm(a), np.linalg.norm(b)) < 1e-9 * max(size, 1.0):
            raise SceneDescriptionError(f"quad {self.name!r}: degenerate (zero-length edge)")
        if np.linalg.norm(c[2] - (c[1] + c[3] - c[0])) > 1e-9 * size:
            raise SceneDescriptionError(f"quad {self.name!r}: corners are not a parallelogram")
        if abs(a @ b) > 1e-9 * size**2:
            raise SceneDescriptionError(f"quad {self.name!r}: edges are not perpendicular")

    @property
    def corners_array(self) -> np.ndarray:
        """float64 (4, 3), metres."""
        return np.array(self.corners, dtype=float)

    @property
    def normal(self) -> np.ndarray:
        """Unit front normal, float64 (3,)."""
        c = self.corners_array
        n = np.cross(c[1] - c[0], c[3] - c[0])
        return n / np.linalg.norm(n)


@dataclass(frozen=True)
class Room:
    """An axis-aligned room [0, sx] x [0, sy] x [0, sz] metres, one albedo per wall."""

    size: Vec3
    floor: RGB
    ceiling: RGB
    left_wall: RGB
    right_wall: RGB
    front_wall: RGB
    back_wall: RGB

    def __post_init__(self) -> None:
        size = _vec3(self.size, "room size")
        if min(size) <= 0:
            raise SceneDescriptionError(f"room size must be positive, got {size}")
        object.__setattr__(self, "size", size)

    def quads(self) -> list[Quad]:
        """The six walls, normals pointing into the room."""
        sx, sy, sz = self.size
        return [
            Quad("floor", ((0, 0, 0), (sx, 0, 0), (sx, sy, 0), (0, sy, 0)), self.floor),
            Quad("ceiling", ((0, 0, sz), (0, sy, sz), (sx, sy, sz), (sx, 0, sz)), self.ceiling),
            Quad("left_wall", ((0, 0, 0), (0, sy, 0), (0, sy, sz), (0, 0, sz)), self.left_wall),
            Quad(
                "right_wall", ((sx, 0, 0), (sx, 0, sz), (sx, sy, sz), (sx, sy, 0)), self.right_wall
            ),
            Quad("back_wall", ((0, sy, 0), (sx, sy, 0), (sx, sy, sz), (0, sy, sz)), self.back_wall),
            Quad("front_wall", ((0, 0, 0), (0, 0, sz), (sx, 0, sz), (sx, 0, 0)), self.front_wall),
        ]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box from ``lo`` to ``hi`` (metres), five faces (no bottom), one albedo."""

    name: str
    lo: Vec3
    hi: Vec3
    rgb: RGB

    def __post_init__(self) -> None:
        lo, hi = _vec3(self.lo, f"box {self.name!r} lo"), _vec3(self.hi, f"box {self.name!r} hi")
        if min(h - l for l, h in zip(lo, hi, strict=True)) <= 0:
            raise SceneDescriptionError(f"box {self.name!r}: hi must exceed lo, got {lo} {hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def quads(self) -> list[Quad]:
        """Top and four sides, normals pointing out of the box."""
        (x0, y0, z0), (x1, y1, z1) = self.lo, self.hi
        n, c, s = self.name, self.rgb, self.name
        return [
            Quad(f"{n}_top", ((x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)), c, s),
            Quad(f"{n}_front", ((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)), c, s),
            Quad(f"{n}_back", ((x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)), c, s),
            Quad(f"{n}_left", ((x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)), c, s),
            Quad(f"{n}_right", ((x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)), c, s),
        ]

    def top_corners(self) -> np.ndarray:
        """float64 (4, 3): the corners of the top face (the shadow-casting vertices)."""
        (x0, y0, _), (x1, y1, z1) = self.lo, self.hi
        return np.array([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], dtype=float)

    def edges(self) -> list[tuple[np.ndarray, np.ndarray, str]]:
        """(start, end, kind) of the 4 top edges and the 4 vertical edges (floor to top)."""
        top = self.top_corners()
        out = [(top[i], top[(i + 1) % 4], "top") for i in range(4)]
        for corner in top:
            out.append((np.array([corner[0], corner[1], self.lo[2]]), corner, "vertical"))
        return out


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: ``position`` looking at ``look_at`` with ``up`` roughly up; horizontal
    field of view ``fov_x_deg``; ``width`` x ``height`` pixels, square pixels, principal point
    at the image centre (COLMAP ``PINHOLE`` with fx = fy = width / 2 / tan(fov_x / 2))."""

    position: Vec3
    look_at: Vec3
    fov_x_deg: float
    width: int
    height: int
    up: Vec3 = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        for key in ("position", "look_at", "up"):
            object.__setattr__(self, key, _vec3(getattr(self, key), f"camera {key}"))
        if not 1.0 < self.fov_x_deg < 170.0:
            raise SceneDescriptionError(f"camera fov_x_deg {self.fov_x_deg} not in (1, 170)")
        if self.width < 2 or self.height < 2:
            raise SceneDescriptionError(f"camera size {self.width}x{self.height} too small")
        forward = np.subtract(self.look_at, self.position)
        if np.linalg.norm(np.cross(forward, self.up)) < 1e-6 * np.linalg.norm(forward):
            raise SceneDescriptionError("camera: look direction is parallel to 'up'")


@dataclass(frozen=True)
class SpotLight:
    """Mitsuba's ``spot`` emitter at ``position`` aimed at ``target``.

    ``rgb`` is Mitsuba's ``intensity`` (W/sr in Mitsuba's words; here photo-radiance units x m²:
    see :mod:`examples.spot_profile` for the exact relation to the bundle's convention).
    ``texture``, if given, is a linear RGB image (rows, cols, 3) in [0, 1] projected along the
    cone (Mitsuba's ``texture`` parameter): the intensity varies with direction.
    ``extent`` is the light's box size written to the bundle (``light.extent``), metres.
    """

    position: Vec3
    target: Vec3
    rgb: Vec3
    cutoff_deg: float
    beam_deg: float
    up: Vec3 = (0.0, 1.0, 0.0)
    texture: tuple | None = None
    extent: Vec3 = (0.02, 0.02, 0.02)

    def __post_init__(self) -> None:
        for key in ("position", "target", "rgb", "up", "extent"):
            object.__setattr__(self, key, _vec3(getattr(self, key), f"light {key}"))
        if min(self.rgb) < 0 or max(self.rgb) <= 0:
            raise SceneDescriptionError(f"light rgb must be >= 0 and not all 0, got {self.rgb}")
        if not 0.0 < self.beam_deg < self.cutoff_deg < 90.0:
            raise SceneDescriptionError(
                f"light: need 0 < beam_deg ({self.beam_deg}) < cutoff_deg ({self.cutoff_deg}) < 90"
            )
        axis = np.subtract(self.target, self.position)
        if np.linalg.norm(np.cross(axis, self.up)) < 1e-6 * np.linalg.norm(axis):
            raise SceneDescriptionError("light: aim direction is parallel to 'up'")
        if self.texture is not None:
            tex = np.asarray(self.texture, dtype=float)
            if tex.ndim != 3 or tex.shape[2] != 3 or min(tex.shape[:2]) < 2:
                raise SceneDescriptionError(
                    f"light texture must be (rows>=2, cols>=2, 3), got {tex.shape}"
                )
            if not np.isfinite(tex).all() or tex.min() < 0 or tex.max() > 1:
                raise SceneDescriptionError("light texture values must be finite, in [0, 1]")
            object.__setattr__(self, "texture", tuple(_row_tuple(row) for row in tex))

    @property
    def texture_array(self) -> np.ndarray | None:
        """float32 (rows, cols, 3) or None."""
        return None if self.texture is None else np.array(self.texture, dtype=np.float32)


def _row_tuple(row: np.ndarray) -> tuple:
    """(cols, 3) array -> tuple of RGB tuples (a hashable texture row)."""
    return tuple(tuple(float(v) for v in px) for px in row)


@dataclass(frozen=True)
class Sphere:
    """The object to insert: an icosphere of ``radius`` m at ``center``, diffuse ``rgb``."""

    center: Vec3
    radius: float
    rgb: RGB
    subdivisions: int = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3(self.center, "sphere center"))
        object.__setattr__(self, "rgb", _rgb01(self.rgb, "sphere rgb"))
        if not self.radius > 0:
            raise SceneDescriptionError(f"sphere radius must be positive, got {self.radius}")
        if not 0 <= self.subdivisions <= 5:
            raise SceneDescriptionError(f"sphere subdivisions {self.subdivisions} not in 0..5")


@dataclass(frozen=True)
class RenderSettings:
    """Mitsuba path tracing: samples per pixel, bounces (``max_depth``), seeds."""

    spp: int = 256
    max_depth: int = 24
    seed: int = 1
    second_seed: int = 2
    spp_per_pass: int = 64
    """The LLVM variant holds one wavefront per pass: spp is rendered in passes of this."""

    def __post_init__(self) -> None:
        if self.spp < 1 or self.max_depth < 2 or self.spp_per_pass < 1:
            raise SceneDescriptionError(f"bad render settings {self}")
        if self.seed == self.second_seed:
            raise SceneDescriptionError("seed and second_seed must differ")


@dataclass(frozen=True)
class AnnotationSettings:
    """Shadow-line / shadow-plane annotations: Gaussian pixel noise (px, per coordinate) and
    its seed; how many of each to keep; where along an edge the two plane points are."""

    noise_px: float = 0.5
    seed: int = 7
    max_lines: int = 4
    max_planes: int = 4
    plane_fractions: tuple[float, float] = (0.2, 0.7)
    min_falloff: float = 0.3
    """A shadow point counts as visible only where the light's profile is at least this."""
    margin_px: float = 3.0


@dataclass(frozen=True)
class BracketSettings:
    """LDR brackets of the HDR photo through a made-up camera response (see
    :func:`examples.mitsuba_scene.camera_response`): ``count`` exposures a factor ``step``
    apart, the middle one putting the photo's median at ``middle_grey``; noise seed."""

    count: int = 5
    step: float = 4.0
    middle_grey: float = 0.18
    seed: int = 11
    relative_noise: float = 0.01
    absolute_noise: float = 0.001


@dataclass(frozen=True)
class SceneDescription:
    """Everything needed to render a scene and write its bundle and truth."""

    name: str
    room: Room
    boxes: tuple[Box, ...]
    camera: Camera
    light: SpotLight
    known_reflectance: str
    sphere: Sphere | None = None
    extra_quads: tuple[Quad, ...] = ()
    render: RenderSettings = field(default_factory=RenderSettings)
    annotations: AnnotationSettings = field(default_factory=AnnotationSettings)
    brackets: BracketSettings | None = field(default_factory=BracketSettings)

    def __post_init__(self) -> None:
        names = [q.name for q in self.quads()]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise SceneDescriptionError(
                f"scene {self.name!r}: duplicate polygon names {duplicates}"
            )
        if self.known_reflectance not in names:
            raise SceneDescriptionError(
                f"known_reflectance {self.known_reflectance!r} is not a polygon ({names})"
            )

    def quads(self) -> list[Quad]:
        """Every polygon: room walls, then boxes, then extra quads."""
        out = self.room.quads()
        for box in self.boxes:
            out.extend(box.quads())
        out.extend(self.extra_quads)
        return out

    def to_dict(self) -> dict:
        """Plain JSON-able dict (nested lists), for hashing and for ``truth.json``."""
        return _plain(dataclasses.asdict(self))

    def replace(self, **changes) -> SceneDescription:
        """A copy with top-level fields or settings changed: ``spp``, ``max_depth``, ``seed``
        go to ``render``; ``noise_px`` to ``annotations``; others are top-level fields."""
        render = {k: changes.pop(k) for k in ("spp", "max_depth", "seed") if k in changes}
        notes = {k: changes.pop(k) for k in ("noise_px",) if k in changes}
        out = dataclasses.replace(self, **changes)
        if render:
            out = dataclasses.replace(out, render=dataclasses.replace(out.render, **render))
        if notes:
            out = dataclasses.replace(
                out, annotations=dataclasses.replace(out.annotations, **notes)
            )
        return out


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
