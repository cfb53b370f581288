"""Load and write triangle meshes whose faces are grouped into named polygons.

A *polygon* is a surface of one constant diffuse reflectance, the unit the radiosity
solution and the reflectance recovery of Grosch, Müller, Kresse 2003 work on. The scene
bundle (``shared/spec/scene-bundle.md``) names them three ways, all read here with trimesh:

==========  =================================================================
``.obj``    each group (``g name``) is one polygon; groups of the same name merge
``.ply``    the face property ``polygon`` (int index); names from the header line
            ``comment polygon_names: a,b,c`` (or ``obj_info``), written by
            :func:`write_polygon_ply`, each name percent-encoded; without names
            polygon ``i`` is called ``polygon_i``; without the property, the whole
            mesh is one polygon named after the file
``.glb``,   each glTF mesh name is one polygon (primitives merged, node transforms
``.gltf``   applied, trimesh's ``_1`` suffixes of repeated names folded back)
==========  =================================================================

Coordinates are taken as metres in the world frame. Faces are triangulated (PLY n-gons as
fans), every polygon gets its own vertices (unreferenced ones dropped), zero-area faces are
dropped and counted in a :class:`LoadReport`. Refused, with a :class:`MeshFormatError`
naming the file: unknown extension, no faces, non-finite vertices, more faces than
``max_faces``, and references out of the file's folder (OBJ ``mtllib``, glTF ``uri``) -- a
bundle may not make the loader read files outside it. Materials and textures are never read.
"""

from __future__ import annotations

import json
import logging
import re
import struct
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

logger = logging.getLogger(__name__)

DEFAULT_MAX_FACES = 2_000_000
"""Default limit on the number of triangles a mesh file may hold."""

DEGENERATE_AREA_REL = 1e-12
"""A face with area <= this x (bounding-box diagonal)^2 counts as zero-area."""

MAX_PLY_HEADER_BYTES = 16 * 2**20
"""A PLY header longer than this is refused (it is read to find the polygon names)."""

PLY_NAMES_KEY = "polygon_names:"

SUFFIXES = {".obj": "obj", ".ply": "ply", ".glb": "gltf", ".gltf": "gltf"}


class MeshFormatError(ValueError):
    """A mesh file (or mesh) that can't be used; the message names the file and problem."""


@dataclass(frozen=True)
class PolygonMesh:
    """A triangle mesh with every face assigned to a named polygon.

    Attributes
    ----------
    vertices : float64 array (V, 3), world metres
    faces : int64 array (F, 3), indices into ``vertices``
    face_polygon : int64 array (F,), index into ``polygon_names``
    polygon_names : tuple of str, unique
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_polygon: np.ndarray
    polygon_names: tuple[str, ...]

    def __post_init__(self) -> None:
        v, f, p = self.vertices, self.faces, self.face_polygon
        if v.ndim != 2 or v.shape[1] != 3 or v.dtype != np.float64:
            raise MeshFormatError(f"vertices must be float64 (V, 3), got {v.dtype} {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.dtype != np.int64:
            raise MeshFormatError(f"faces must be int64 (F, 3), got {f.dtype} {f.shape}")
        if p.shape != (f.shape[0],) or p.dtype != np.int64:
            raise MeshFormatError(f"face_polygon must be int64 ({f.shape[0]},), got {p.shape}")
        if len(set(self.polygon_names)) != len(self.polygon_names):
            raise MeshFormatError(f"polygon names are not unique: {self.polygon_names}")
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            raise MeshFormatError(f"face indices outside [0, {v.shape[0]})")
        if p.size and (p.min() < 0 or p.max() >= len(self.polygon_names)):
            raise MeshFormatError(f"face_polygon outside [0, {len(self.polygon_names)})")

    def polygon_index(self, name: str) -> int:
        """Index of the polygon called ``name``; :class:`KeyError` listing the names if none."""
        try:
            return self.polygon_names.index(name)
        except ValueError:
            raise KeyError(
                f"no polygon {name!r}; polygons are {list(self.polygon_names)}"
            ) from None


@dataclass(frozen=True)
class LoadReport:
    """What :func:`load_polygon_mesh_with_report` did to a file.

    Attributes
    ----------
    path : the file read
    format : ``obj``, ``ply`` or ``gltf``
    faces : triangles kept
    polygons : polygons kept
    degenerate_faces_dropped : zero-area triangles dropped
    empty_polygons : names of polygons left without faces (dropped)
    notes : anything else worth telling the user
    """

    path: Path
    format: str
    faces: int
    polygons: int
    degenerate_faces_dropped: int
    empty_polygons: tuple[str, ...]
    notes: tuple[str, ...]


def load_polygon_mesh(path: Path, max_faces: int = DEFAULT_MAX_FACES) -> PolygonMesh:
    """Load an OBJ / PLY / glTF mesh with named polygons (see the module docstring).

    Raises
    ------
    MeshFormatError
        Unknown extension, unreadable file, no faces, non-finite vertices, too many faces,
        or a reference out of the file's folder.
    """
    return load_polygon_mesh_with_report(path, max_faces)[0]


def load_polygon_mesh_with_report(
    path: Path, max_faces: int = DEFAULT_MAX_FACES
) -> tuple[PolygonMesh, LoadReport]:
    """:func:`load_polygon_mesh`, also returning what was dropped and why."""
    path = Path(path)
    fmt = SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise MeshFormatError(
            f"{path}: unknown mesh extension {path.suffix!r}; expected one of {sorted(SUFFIXES)}"
        )
    if not path.is_file():
        raise MeshFormatError(f"{path}: no such file")
    notes: list[str] = []
    try:
        if fmt == "obj":
            parts = _read_obj(path)
        elif fmt == "ply":
            parts = _read_ply(path, notes)
        else:
            parts = _read_gltf(path)
    except MeshFormatError:
        raise
    except Exception as exc:  # trimesh raises many types on malformed files
        raise MeshFormatError(f"{path}: could not be read as {fmt}: {exc}") from exc
    mesh, dropped, empty = _assemble(path, parts, max_faces)
    report = LoadReport(
        path=path,
        format=fmt,
        faces=len(mesh.faces),
        polygons=len(mesh.polygon_names),
        degenerate_faces_dropped=dropped,
        empty_polygons=empty,
        notes=tuple(notes),
    )
    if dropped or empty:
        logger.warning(
            "%s: dropped %d zero-area faces; polygons left empty: %s", path, dropped, empty
        )
    return mesh, report


def _inside(folder: Path, reference: str) -> bool:
    """Whether a relative or absolute file reference resolves inside ``folder``."""
    target = (folder / urllib.parse.unquote(reference)).resolve()
    return target.is_relative_to(folder.resolve())


# One polygon's triangles before assembly: (name, vertices (n, 3), faces (m, 3))
_Part = tuple[str, np.ndarray, np.ndarray]


def _read_obj(path: Path) -> list[_Part]:
    """Each OBJ group as one part, in file order (materials are never read)."""
    # Refuse material libraries out of the bundle folder (checked though never read)
    text = path.read_text(errors="replace")
    for line in re.findall(r"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", text, flags=re.MULTILINE):
        for ref in line.split():
            if not _inside(path.parent, ref):
                raise MeshFormatError(
                    f"{path}: mtllib {ref!r} refers outside the file's folder {path.parent}"
                )
    scene = trimesh.load_scene(
        path,
        file_type="obj",
        split_groups=True,
        group_material=False,
        skip_materials=True,
        process=False,
        maintain_order=True,
    )
    # trimesh 5 builds the geometries from the last group to the first: restore file order
    return list(reversed(_scene_parts(scene, fold_suffix=None)))


def _read_gltf(path: Path) -> list[_Part]:
    """Each glTF mesh name as one part, after checking every ``uri`` stays in the folder."""
    header = _gltf_json(path)
    for key in ("buffers", "images"):
        for item in header.get(key, []):
            uri = item.get("uri")
            if uri is None or uri.startswith("data:"):
                continue
            if urllib.parse.urlparse(uri).scheme or not _inside(path.parent, uri):
                raise MeshFormatError(
                    f"{path}: {key} uri {uri[:80]!r} refers outside the file's folder"
                )
    mesh_names = [m.get("name") for m in header.get("meshes", [])]
    scene = trimesh.load_scene(path, merge_primitives=True, skip_materials=True, process=False)
    parts = _scene_parts(scene, fold_suffix={n for n in mesh_names if n})
    order = {n: i for i, n in enumerate(dict.fromkeys(n for n in mesh_names if n))}
    return sorted(parts, key=lambda p: order.get(p[0], len(order)))


def _gltf_json(path: Path) -> dict:
    """The JSON header of a ``.gltf`` file or of a ``.glb`` container's first chunk."""
    data = path.read_bytes()
    if path.suffix.lower() == ".gltf":
        return json.loads(data)
    if len(data) < 20 or data[:4] != b"glTF":
        raise MeshFormatError(f"{path}: not a binary glTF file (no 'glTF' magic)")
    chunk_length, chunk_type = struct.unpack_from("<II", data, 12)
    if chunk_type != 0x4E4F534A:  # 'JSON'
        raise MeshFormatError(f"{path}: the first GLB chunk is not JSON")
    return json.loads(data[20 : 20 + chunk_length])


def _scene_parts(scene: trimesh.Scene, fold_suffix: set[str] | None) -> list[_Part]:
    """Every geometry instance of a scene in world coordinates, named by its geometry.

    ``fold_suffix``: the names trimesh may have made unique with ``_1``, ``_2``...; such a
    suffix is removed where the name without it is one of these.
    """
    parts: list[_Part] = []
    for node in scene.graph.nodes_geometry:
        world_from_geometry, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        name = str(geom_name)
        if fold_suffix is not None and name not in fold_suffix:
            base = re.sub(r"_\d+$", "", name)
            name = base if base in fold_suffix else name
        vertices = trimesh.transform_points(
            np.asarray(geom.vertices, np.float64), world_from_geometry
        )
        faces = np.asarray(geom.faces, dtype=np.int64)
        if np.linalg.det(np.asarray(world_from_geometry)[:3, :3]) < 0:
            faces = faces[:, ::-1]  # a mirroring transform flips the winding back
        parts.append((name, vertices, faces))
    return parts


def _ply_header(path: Path) -> list[str]:
    """The header lines of a PLY file (up to ``end_header``)."""
    lines: list[str] = []
    size = 0
    with path.open("rb") as fh:
        for raw in fh:
            size += len(raw)
            if size > MAX_PLY_HEADER_BYTES:
                raise MeshFormatError(f"{path}: PLY header longer than {MAX_PLY_HEADER_BYTES} B")
            line = raw.decode("ascii", errors="replace").strip()
            lines.append(line)
            if line == "end_header":
                return lines
    raise MeshFormatError(f"{path}: PLY header has no end_header line")


def _fan_triangles(raw_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate PLY face lists; returns faces (T, 3) and the source face of each."""
    if raw_faces.dtype != object and raw_faces.ndim == 2:
        k = raw_faces.shape[1]
        if k < 3:
            raise MeshFormatError(f"PLY faces have {k} vertices")
        fan = [raw_faces[:, [0, i, i + 1]] for i in range(1, k - 1)]
        faces = np.stack(fan, axis=1).reshape(-1, 3)
        return faces.astype(np.int64), np.repeat(np.arange(len(raw_faces)), k - 2)
    faces, source = [], []
    for j, f in enumerate(raw_faces):
        f = np.asarray(f, dtype=np.int64)
        if len(f) < 3:
            raise MeshFormatError(f"PLY face {j} has {len(f)} vertices")
        faces.extend([f[0], f[i], f[i + 1]] for i in range(1, len(f) - 1))
        source.extend([j] * (len(f) - 2))
    return np.asarray(faces, dtype=np.int64).reshape(-1, 3), np.asarray(source, dtype=np.int64)


def _read_ply(path: Path, notes: list[str]) -> list[_Part]:
    """One part per ``polygon`` value (textures never read)."""
    header = _ply_header(path)
    names: list[str] | None = None
    for line in header:
        words = line.split(None, 1)
        if len(words) == 2 and words[0] in ("comment", "obj_info"):
            rest = words[1].strip()
            if rest.startswith(PLY_NAMES_KEY):
                encoded = rest[len(PLY_NAMES_KEY) :].strip()
                names = [urllib.parse.unquote(n) for n in encoded.split(",")] if encoded else []
    mesh = trimesh.load(path, file_type="ply", process=False, skip_materials=True)
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshFormatError(f"{path}: no faces (a point cloud or empty PLY)")
    raw = mesh.metadata.get("_ply_raw", {}).get("face", {}).get("data", {})
    # ASCII PLY faces come as a dict of columns, binary ones as a structured array
    fields = raw.dtype.names or () if isinstance(raw, np.ndarray) else tuple(raw)
    key = next((k for k in ("vertex_indices", "vertex_index") if k in fields), None)
    if key is None:
        raise MeshFormatError(f"{path}: no faces (a point cloud or empty PLY)")
    lists = np.asarray(raw[key])
    if lists.dtype.names:  # binary fixed-length lists: (count, indices) records
        lists = lists[lists.dtype.names[-1]]
    faces, source = _fan_triangles(lists)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if "polygon" not in fields:
        notes.append("no face property 'polygon': the whole mesh is one polygon")
        return [(path.stem, vertices, faces)]
    polygon = np.asarray(raw["polygon"]).astype(np.int64)[source]
    if polygon.size and polygon.min() < 0:
        raise MeshFormatError(f"{path}: negative face property 'polygon' ({polygon.min()})")
    count = int(polygon.max()) + 1 if polygon.size else 0
    if names is None:
        names = [f"polygon_{i}" for i in range(count)]
        notes.append(f"no '{PLY_NAMES_KEY}' header line: polygons named polygon_0..")
    elif len(names) < count:
        raise MeshFormatError(
            f"{path}: face property 'polygon' reaches {count - 1} "
            f"but the header names only {len(names)} polygons"
        )
    return [(names[i], vertices, faces[polygon == i]) for i in range(len(names))]


def _assemble(
    path: Path, parts: list[_Part], max_faces: int
) -> tuple[PolygonMesh, int, tuple[str, ...]]:
    """Merge parts (same name = same polygon), check them, drop zero-area faces."""
    total = sum(len(f) for _, _, f in parts)
    if total == 0:
        raise MeshFormatError(f"{path}: the mesh has no faces")
    if total > max_faces:
        raise MeshFormatError(f"{path}: {total} faces exceed the limit of {max_faces}")
    for name, v, f in parts:
        used = v[np.unique(f)] if len(f) else v[:0]
        if not np.isfinite(used).all():
            raise MeshFormatError(f"{path}: polygon {name!r} has non-finite vertex coordinates")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise MeshFormatError(f"{path}: polygon {name!r} has face indices out of range")
    names = list(dict.fromkeys(name for name, _, _ in parts))
    corners = np.vstack([v[f].reshape(-1, 3) for _, v, f in parts if len(f)])
    diagonal = float(np.linalg.norm(corners.max(axis=0) - corners.min(axis=0)))
    area_eps = DEGENERATE_AREA_REL * diagonal**2

    # Give every polygon its own compact vertices; drop its zero-area faces
    vertices, faces, face_polygon, kept_names = [], [], [], []
    dropped = 0
    base = 0
    for name in names:
        tris = np.vstack(
            [v[f] for n, v, f in parts if n == name and len(f)] or [np.zeros((0, 3, 3))]
        )
        area = 0.5 * np.linalg.norm(
            np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1
        )
        good = area > area_eps
        dropped += int((~good).sum())
        if not good.any():
            continue
        unique, inverse = np.unique(tris[good].reshape(-1, 3), axis=0, return_inverse=True)
        vertices.append(unique)
        faces.append(inverse.reshape(-1, 3).astype(np.int64) + base)
        face_polygon.append(np.full(int(good.sum()), len(kept_names), dtype=np.int64))
        kept_names.append(name)
        base += len(unique)
    empty = tuple(n for n in names if n not in kept_names)
    if not kept_names:
        raise MeshFormatError(f"{path}: all {total} faces have zero area")
    mesh = PolygonMesh(
        vertices=np.vstack(vertices),
        faces=np.vstack(faces),
        face_polygon=np.concatenate(face_polygon),
        polygon_names=tuple(kept_names),
    )
    return mesh, dropped, empty


def write_polygon_ply(mesh: PolygonMesh, path: Path) -> None:
    """Write a binary little-endian PLY: double x/y/z, int face lists, int face ``polygon``.

    The polygon names go to the header line ``comment polygon_names: a,b,c``, each name
    percent-encoded (so commas, spaces and non-ASCII survive); :func:`load_polygon_mesh`
    reads them back.
    """
    path = Path(path)
    names = ",".join(urllib.parse.quote(n, safe="") for n in mesh.polygon_names)
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment written by relight stages.mesh_io",
            f"comment {PLY_NAMES_KEY} {names}",
            f"element vertex {len(mesh.vertices)}",
            "property double x",
            "property double y",
            "property double z",
            f"element face {len(mesh.faces)}",
            "property list uchar int vertex_indices",
            "property int polygon",
            "end_header",
            "",
        ]
    )
    face_rows = np.empty(
        len(mesh.faces), dtype=[("n", "u1"), ("index", "<i4", (3,)), ("polygon", "<i4")]
    )
    face_rows["n"] = 3
    face_rows["index"] = mesh.faces
    face_rows["polygon"] = mesh.face_polygon
    with path.open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
        fh.write(face_rows.tobytes())
