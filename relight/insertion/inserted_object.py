"""A virtual object to insert into a photograph: a closed mesh, an albedo and a placement.

Grosch, Müller, Kresse 2003, sections 3 and 4 (:mod:`relight.insertion.differential`). This
module holds what insertion knows of an object by itself: its mesh turned outward and keyed
by a digest (its BVH, built once in its own frame, is reused when it only moves), its world
geometry and bounds, and the placement of the bundle's ``place`` requests on a surface."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from relight.transport.raycast import ObjectInstance, RayCaster

LOOSE_BOX_FILL = 0.3
"""An object filling less of its bounding box gets its triangles tested against shafts."""


class InsertionError(ValueError):
    """Bad input to object insertion (a mesh, an albedo, a placement, a mismatched array)."""


@dataclass(frozen=True)
class InsertedObject:
    """A virtual object: a closed triangle mesh, a diffuse albedo and a placement.

    Attributes
    ----------
    vertices : float64 (V, 3), object frame, metres
    faces : int64 (F, 3); turned to face outward here if the mesh's signed volume is negative
    albedo : float64 (3,), in [0, 1)
    world_from_object : float64 (4, 4), affine
    name : str
    mesh_key : str, digest of the mesh (vertices and faces): BVHs are cached by it
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    world_from_object: np.ndarray
    name: str = "object"

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces)
        where = f"object {self.name!r}"
        if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
            raise InsertionError(f"{where}: vertices must be finite (V, 3), got {v.shape}")
        if (
            f.ndim != 2
            or f.shape[1] != 3
            or f.shape[0] == 0
            or not np.issubdtype(f.dtype, np.integer)
        ):
            raise InsertionError(f"{where}: faces must be integer (F >= 1, 3), got {f.shape}")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise InsertionError(f"{where}: face indices outside [0, {v.shape[0]})")
        a = np.asarray(self.albedo, dtype=np.float64).reshape(-1)
        if a.shape != (3,) or not np.isfinite(a).all() or (a < 0).any() or (a >= 1).any():
            raise InsertionError(f"{where}: albedo must be 3 values in [0, 1), got {self.albedo}")
        m = np.asarray(self.world_from_object, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all() or not np.allclose(m[3], [0, 0, 0, 1]):
            raise InsertionError(f"{where}: transform must be an affine 4x4 matrix, got {m}")
        if abs(np.linalg.det(m[:3, :3])) < 1e-12:
            raise InsertionError(f"{where}: transform is singular")
        f = f.astype(np.int64)
        # Turn the faces outward (positive signed volume, in world: det < 0 mirrors)
        tri = v[f]
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        if volume * np.sign(np.linalg.det(m[:3, :3])) < 0:
            f = f[:, ::-1].copy()
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "albedo", a)
        object.__setattr__(self, "world_from_object", m)
        object.__setattr__(self, "_world", v @ m[:3, :3].T + m[:3, 3])
        object.__setattr__(self, "_volume_m3", abs(volume * np.linalg.det(m[:3, :3])))
        digest = hashlib.blake2b(v.tobytes() + f.tobytes(), digest_size=16).hexdigest()
        object.__setattr__(self, "mesh_key", digest)

    def moved(self, world_from_object: np.ndarray) -> InsertedObject:
        """The same object at another placement (its BVH, keyed by ``mesh_key``, is reused)."""
        return InsertedObject(self.vertices, self.faces, self.albedo, world_from_object, self.name)

    @property
    def world_vertices(self) -> np.ndarray:
        """float64 (V, 3), world metres."""
        return self._world

    @property
    def world_triangles(self) -> np.ndarray:
        """float64 (F, 3, 3), world metres, outward-facing."""
        return self.world_vertices[self.faces]

    @property
    def volume_m3(self) -> float:
        """Enclosed volume in world, m^3 (divergence theorem: meaningful for a closed mesh)."""
        return self._volume_m3

    @property
    def world_box(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.world_vertices
        return v.min(axis=0), v.max(axis=0)


def build_instances(
    objects: list[InsertedObject], cache: dict | None = None
) -> list[ObjectInstance]:
    """One :class:`ObjectInstance` per object, its BVH built once per mesh in its own frame
    (``cache``: ``mesh_key`` -> RayCaster, reused when an object is only moved)."""
    out = []
    for obj in objects:
        key = obj.mesh_key
        caster = None if cache is None else cache.get(key)
        if caster is None:
            caster = RayCaster(obj.vertices, obj.faces)
            if cache is not None:
                cache[key] = caster
        out.append(ObjectInstance(caster, obj.world_from_object))
    return out


def loose_box(obj: InsertedObject) -> bool:
    """The object fills less than ``LOOSE_BOX_FILL`` of its world bounding box (volume of a
    closed mesh by the divergence theorem; an open mesh counts as loose)."""
    lo, hi = obj.world_box
    return obj.volume_m3 < LOOSE_BOX_FILL * float(np.prod(np.maximum(hi - lo, 1e-12)))


def bounding_spheres(objects: list[InsertedObject]) -> tuple[np.ndarray, np.ndarray]:
    """Centres (M, 3) and radii (M,) of spheres around the objects (box centre, farthest
    vertex), world metres."""
    centres, radii = [], []
    for obj in objects:
        v = obj.world_vertices
        c = 0.5 * (v.min(axis=0) + v.max(axis=0))
        centres.append(c)
        radii.append(float(np.linalg.norm(v - c, axis=1).max()))
    return np.array(centres), np.array(radii)


def place_on_surface(
    point_in_world: np.ndarray, normal_in_world: np.ndarray, offset_m: float, yaw_deg: float
) -> np.ndarray:
    """``world_from_object`` of the bundle's ``place``: the object's origin ``offset_m`` above
    the surface point along its unit normal, its +z along the normal, turned ``yaw_deg``
    about it (yaw 0: its +x along the world axis least aligned with the normal, made
    perpendicular)."""
    p = np.asarray(point_in_world, np.float64).reshape(3)
    z = np.asarray(normal_in_world, np.float64).reshape(3)
    length = np.linalg.norm(z)
    if not (np.isfinite(p).all() and np.isfinite(length) and length > 0):
        raise InsertionError(f"place: point {p} and normal {z} must be finite, normal non-zero")
    z = z / length
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = helper - (helper @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    a = math.radians(float(yaw_deg))
    x, y = math.cos(a) * x + math.sin(a) * y, -math.sin(a) * x + math.cos(a) * y
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = p + float(offset_m) * z
    return m
