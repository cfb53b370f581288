"""The scene bundle manifest ``scene.json`` (format ``relight-bundle/1``) as pydantic models.

This is the contract of ``shared/spec/scene-bundle.md``: every key it lists, with the same
meaning and the same "if absent" rules. Unknown keys are an error (``extra="forbid"``), so a
typo never silently becomes a default. ``docs/scene-bundle.schema.json`` is generated from
these models (``relight schema``) and checked into the repository.
"""

from __future__ import annotations

from pathlib import PurePosixPath, PureWindowsPath
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

FORMAT = "relight-bundle/1"


def _relative_path(value: str) -> str:
    """A path inside the bundle: relative, no ``..``, no drive, no backslashes."""
    if not value or value.strip() != value:
        raise ValueError("must be a non-empty path without surrounding spaces")
    if "\\" in value or PureWindowsPath(value).drive:
        raise ValueError(f"{value!r}: use forward slashes and no drive letter")
    path = PurePosixPath(value)
    if path.is_absolute():
        raise ValueError(f"{value!r} is absolute; paths are relative to the bundle root")
    if ".." in path.parts:
        raise ValueError(f"{value!r} escapes the bundle (contains '..')")
    return value


RelPath = Annotated[str, AfterValidator(_relative_path)]
MAX_COORDINATE = 1e6
"""Largest magnitude of a coordinate (metres or pixels) or transform entry: a room is metres
across and a photograph thousands of pixels, so anything beyond is a mistake (1e308 would
overflow the ray casting instead of failing here)."""
Coord = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Pixel = Annotated[list[Coord], Field(min_length=2, max_length=2)]
RGB01 = Annotated[list[Annotated[float, Field(ge=0.0, le=1.0)]], Field(min_length=3, max_length=3)]


class _Model(BaseModel):
    """Unknown keys are errors, and so are NaN and infinities (JSON ``NaN`` / ``Infinity``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PixelPoint(_Model):
    """The surface point that the ray of ``pixel`` in ``view`` meets first."""

    view: str
    pixel: Pixel


Point = Vec3 | PixelPoint
"""A 3D point: world coordinates [x, y, z] in metres, or a pixel of a view."""


class Exposure(_Model):
    """One LDR bracket of a view."""

    file: RelPath
    exposure_time: Annotated[float, Field(gt=0.0)] | None = None
    """Seconds; may be omitted when the file's EXIF has it."""


class View(_Model):
    """One photographed viewpoint."""

    name: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$")]
    hdr: RelPath | None = None
    """A linear HDR photograph (.exr, .hdr, float .tif); merged from ``exposures`` if absent."""
    exposures: list[Exposure] = []

    @model_validator(mode="after")
    def _hdr_or_exposures(self) -> View:
        if self.hdr is None and not self.exposures:
            raise ValueError(f"view {self.name!r} needs 'hdr' or 'exposures'")
        return self


class KnownReflectance(_Model):
    """The one reflectance the user knows: a named polygon, or image points of a view."""

    polygon: str | None = None
    pixels: Annotated[list[Pixel], Field(min_length=3)] | None = None
    view: str | None = None
    rgb: RGB01

    @model_validator(mode="after")
    def _polygon_or_pixels(self) -> KnownReflectance:
        if (self.polygon is None) == (self.pixels is None):
            raise ValueError("give exactly one of 'polygon' or 'pixels'")
        if self.pixels is not None and self.view is None:
            raise ValueError("'pixels' needs 'view' (the view those image points are in)")
        if max(self.rgb) >= 1.0:
            raise ValueError("a reflectance of 1 (a perfect reflector) cannot be inverted")
        if max(self.rgb) <= 0.0:
            raise ValueError("a reflectance of 0 shows no light and cannot anchor the inversion")
        return self


class ShadowLine(_Model):
    view: str
    shadow_pixel: Pixel
    vertex: Point


class ShadowPlane(_Model):
    view: str
    shadow_pixels: Annotated[list[Pixel], Field(min_length=2, max_length=2)]
    edge: Annotated[list[Point], Field(min_length=2, max_length=2)]


class Light(_Model):
    position: Vec3 | None = None
    """The light's centre in world coordinates, metres, if known."""
    shadow_lines: list[ShadowLine] = []
    shadow_planes: list[ShadowPlane] = []
    extent: (
        Annotated[
            list[Annotated[float, Field(ge=0.0, le=MAX_COORDINATE)]],
            Field(min_length=3, max_length=3),
        ]
        | None
    ) = None
    """Size of the light's axis-aligned box, metres, centred on its position; a point if absent."""

    @model_validator(mode="after")
    def _enough_constraints(self) -> Light:
        if self.position is None:
            n_lines, n_planes = len(self.shadow_lines), len(self.shadow_planes)
            if not (n_lines >= 2 or (n_lines >= 1 and n_planes >= 1) or n_planes >= 3):
                raise ValueError(
                    "no 'position' and too few shadow constraints to fit one "
                    f"({n_lines} lines, {n_planes} planes): at least two lines, "
                    "or one line and one plane, or three planes are needed"
                )
        return self


class Place(_Model):
    """Put the object's origin ``offset_m`` above surface point ``on`` along its normal."""

    on: Point
    offset_m: Coord = 0.0
    yaw_deg: Annotated[float, Field(ge=-3600.0, le=3600.0)] = 0.0


Matrix4 = Annotated[
    list[Annotated[list[Coord], Field(min_length=4, max_length=4)]],
    Field(min_length=4, max_length=4),
]


class RenderObject(_Model):
    name: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$")]
    mesh: RelPath
    albedo: RGB01
    transform: Matrix4 | None = None
    """4x4 object-to-world (world_from_object), row-major; identity if absent."""
    place: Place | None = None

    @model_validator(mode="after")
    def _transform_or_place(self) -> RenderObject:
        if self.transform is not None and self.place is not None:
            raise ValueError(f"object {self.name!r}: give 'transform' or 'place', not both")
        if self.transform is not None and self.transform[3] != [0.0, 0.0, 0.0, 1.0]:
            raise ValueError(f"object {self.name!r}: the last row of 'transform' must be 0 0 0 1")
        return self


class Render(_Model):
    view: str
    objects: Annotated[list[RenderObject], Field(min_length=1)]
    shadow_rays: Annotated[int, Field(ge=1, le=4096)] = 16
    supersample: Annotated[int, Field(ge=1, le=8)] = 3


class Aruco(_Model):
    dictionary: str
    marker_size_m: Annotated[float, Field(gt=0.0, le=MAX_COORDINATE)]


class ScaleDistance(_Model):
    distance_m: Annotated[float, Field(gt=0.0, le=MAX_COORDINATE)]
    between: Annotated[list[Point], Field(min_length=2, max_length=2)]


class ScaleAruco(_Model):
    aruco: Aruco


class Manifest(_Model):
    """``scene.json``."""

    format: Literal["relight-bundle/1"]
    units: Literal["meters"]
    views: Annotated[list[View], Field(min_length=1)]
    photos_for_reconstruction: RelPath | None = None
    cameras: RelPath | None = None
    geometry: RelPath | None = None
    known_reflectance: KnownReflectance
    light: Light
    render: Render | None = None
    scale: ScaleDistance | ScaleAruco | None = None

    def cross_reference_problems(self) -> list[tuple[str, str]]:
        """(key, message) for every name that refers to something the bundle lacks."""
        names = [v.name for v in self.views]
        problems: list[tuple[str, str]] = []
        for i, name in enumerate(names):
            if names.index(name) != i:
                problems.append((f"views[{i}].name", f"duplicate view name {name!r}"))
        known = set(names)

        def check(view: str, where: str) -> None:
            if view not in known:
                problems.append((where, f"unknown view {view!r} (views: {sorted(known)})"))

        for i, line in enumerate(self.light.shadow_lines):
            check(line.view, f"light.shadow_lines[{i}].view")
        for i, plane in enumerate(self.light.shadow_planes):
            check(plane.view, f"light.shadow_planes[{i}].view")
        if self.known_reflectance.view is not None:
            check(self.known_reflectance.view, "known_reflectance.view")
        if self.render is not None:
            check(self.render.view, "render.view")
            objects = [o.name for o in self.render.objects]
            for i, name in enumerate(objects):
                if objects.index(name) != i:
                    problems.append((f"render.objects[{i}].name", f"duplicate object {name!r}"))
        if self.cameras is None and self.scale is None:
            problems.append(
                ("scale", "required when 'cameras' is absent (metric scale of a reconstruction)")
            )
        return problems

    def referenced_files(self) -> list[tuple[str, str]]:
        """Every (key, relative path) the manifest names."""
        refs: list[tuple[str, str]] = []
        for i, view in enumerate(self.views):
            if view.hdr is not None:
                refs.append((f"views[{i}].hdr", view.hdr))
            for j, exposure in enumerate(view.exposures):
                refs.append((f"views[{i}].exposures[{j}].file", exposure.file))
        if self.geometry is not None:
            refs.append(("geometry", self.geometry))
        if self.render is not None:
            for i, obj in enumerate(self.render.objects):
                refs.append((f"render.objects[{i}].mesh", obj.mesh))
        return refs

    def referenced_dirs(self) -> list[tuple[str, str]]:
        refs = []
        if self.cameras is not None:
            refs.append(("cameras", self.cameras))
        if self.photos_for_reconstruction is not None:
            refs.append(("photos_for_reconstruction", self.photos_for_reconstruction))
        return refs
