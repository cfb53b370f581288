"""Pure-NumPy geometry of a synthetic room: the COLMAP camera, a ray caster over its quads, the
shadow annotations, and the icosphere to insert.

The shadow lines and planes of the paper (Grosch, Müller, Kresse 2003, sec. 4: the light lies
on the line through a shadow corner and the vertex that casts it, and in the plane through a
shadow edge and the edge that casts it) are computed here *geometrically* from the true light
position: a ray from the light through an occluder's vertex is followed to the first surface
beyond it, and that shadow point is projected with the COLMAP model to a pixel. A point is
kept only where a photo would show it: the light sees the vertex, the ray beyond it does not
re-enter the occluder (the vertex is on the occluder's silhouette), the receiving surface faces
the light and lies inside the cone where the profile is bright enough, and the camera sees the
shadow point inside the image.

Conventions: world frame z up (any right-handed frame works); ``cam_from_world`` maps a world
point to the camera frame x right, y down, z forward (COLMAP / OpenCV); pixels u right, v down,
the centre of the upper-left pixel at (0.5, 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from examples.scene_description import Box, Camera, Quad, SceneDescription
from examples.spot_profile import SpotGeometry


class GeometryError(ValueError):
    """A degenerate geometric request (point behind the camera, no rays, bad shapes)."""


# --------------------------------------------------------------------------------------------
# The COLMAP camera


@dataclass(frozen=True)
class PinholeModel:
    """COLMAP ``PINHOLE`` intrinsics and ``cam_from_world`` extrinsics of a :class:`Camera`."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R: np.ndarray
    """float64 (3, 3): rotation of cam_from_world (rows: camera x right, y down, z forward)."""
    t: np.ndarray
    """float64 (3,): translation of cam_from_world, metres."""

    @property
    def center_in_world(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def pinhole_model(camera: Camera) -> PinholeModel:
    """The COLMAP model of ``camera``: fx = fy = width / 2 / tan(fov_x / 2), principal point at
    the image centre, camera z along look-at, x = z x up (right), y = z x x (down)."""
    position = np.array(camera.position)
    forward = np.array(camera.look_at) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array(camera.up))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    f = camera.width / 2.0 / np.tan(np.radians(camera.fov_x_deg) / 2.0)
    return PinholeModel(
        camera.width, camera.height, f, f, camera.width / 2.0, camera.height / 2.0, R, -R @ position
    )


def project(model: PinholeModel, point_in_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to pixels.

    Parameters
    ----------
    point_in_world : float array (N, 3) or (3,), metres

    Returns
    -------
    pixels : float64 (N, 2) or (2,), (u, v), upper-left pixel centre at (0.5, 0.5)
    depth : float64 (N,) or (), metres along the optical axis (negative = behind the camera)
    """
    p = np.asarray(point_in_world, dtype=float)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    point_in_cam = p @ model.R.T + model.t
    z = point_in_cam[:, 2]
    if np.any(np.abs(z) < 1e-12):
        raise GeometryError("a point lies in the camera's focal plane (depth 0): no projection")
    uv = np.stack(
        [
            model.fx * point_in_cam[:, 0] / z + model.cx,
            model.fy * point_in_cam[:, 1] / z + model.cy,
        ],
        axis=1,
    )
    return (uv[0], z[0]) if single else (uv, z)


def pixel_rays(model: PinholeModel, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world directions of the rays through ``pixels`` (float (N, 2)); origin = centre.

    Returns
    -------
    origin : float64 (3,), metres
    direction : float64 (N, 3), unit vectors in world
    """
    uv = np.atleast_2d(np.asarray(pixels, dtype=float))
    dir_in_cam = np.stack(
        [(uv[:, 0] - model.cx) / model.fx, (uv[:, 1] - model.cy) / model.fy, np.ones(len(uv))],
        axis=1,
    )
    d = dir_in_cam @ model.R
    return model.center_in_world, d / np.linalg.norm(d, axis=1, keepdims=True)


def qvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """COLMAP's qvec (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9):
        raise GeometryError("qvec_from_rotation: not a 3x3 rotation matrix")
    trace = np.trace(R)
    candidates = [trace, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        w = np.sqrt(1.0 + trace) / 2.0
        q = [
            w,
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
        ]
    else:
        i, j, m = (k - 1), k % 3, (k + 1) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m]) * 2.0
        v = np.zeros(3)
        v[i] = s / 4.0
        v[j] = (R[j, i] + R[i, j]) / s
        v[m] = (R[m, i] + R[i, m]) / s
        q = [(R[m, j] - R[j, m]) / s, *v]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotation_from_qvec(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`qvec_from_rotation` (w, x, y, z) -> 3x3."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------------------------
# A ray caster over rectangles (the reference the Mitsuba render is checked against)


class QuadCaster:
    """First hits of rays with a set of rectangles, all in float64 NumPy."""

    def __init__(self, quads: list[Quad]) -> None:
        if not quads:
            raise GeometryError("QuadCaster: no quads")
        c = np.stack([q.corners_array for q in quads])
        self.names = [q.name for q in quads]
        self.solids = [q.solid for q in quads]
        self.origin = c[:, 0]
        self.a = c[:, 1] - c[:, 0]
        self.b = c[:, 3] - c[:, 0]
        self.normal = np.stack([q.normal for q in quads])

    def first_hit(
        self,
        origin: np.ndarray,
        direction: np.ndarray,
        t_min: float = 1e-9,
        t_max: float = np.inf,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit with t in (t_min, t_max) of rays ``origin + t direction``.

        Parameters
        ----------
        origin : float (N, 3) or (3,), metres
        direction : float (N, 3), not necessarily unit (t is in units of its length)

        Returns
        -------
        t : float64 (N,), inf where nothing is hit
        index : int64 (N,), the quad hit, -1 where nothing is hit
        """
        d = np.atleast_2d(np.asarray(direction, dtype=float))
        o = np.broadcast_to(np.asarray(origin, dtype=float), d.shape)
        denom = d @ self.normal.T  # (N, Q)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("qk,qk->q", self.normal, self.origin)[None, :] - o @ self.normal.T
            t = t / denom
            rel = o[:, None, :] + t[..., None] * d[:, None, :] - self.origin[None]
            s = np.einsum("nqk,qk->nq", rel, self.a) / np.einsum("qk,qk->q", self.a, self.a)
            r = np.einsum("nqk,qk->nq", rel, self.b) / np.einsum("qk,qk->q", self.b, self.b)
        eps = 1e-9
        ok = (np.abs(denom) > 1e-15) & (t > t_min) & (t < t_max)
        ok &= (s >= -eps) & (s <= 1 + eps) & (r >= -eps) & (r <= 1 + eps)
        t = np.where(ok, t, np.inf)
        index = np.argmin(t, axis=1)
        t_best = t[np.arange(len(t)), index]
        return t_best, np.where(np.isfinite(t_best), index, -1)


# --------------------------------------------------------------------------------------------
# Shadow annotations


@dataclass(frozen=True)
class ShadowPoint:
    """Where the light's ray through ``source`` (an occluder point) lands."""

    source: np.ndarray
    point_in_world: np.ndarray
    polygon: str
    pixel: np.ndarray
    """float64 (2,), noise-free."""


def shadow_point(
    source: np.ndarray,
    box: Box,
    desc: SceneDescription,
    caster: QuadCaster,
    model: PinholeModel,
    spot: SpotGeometry,
) -> ShadowPoint | None:
    """The visible shadow of point ``source`` on the surface of ``box``, or None (see module)."""
    notes = desc.annotations
    light = spot.position
    d = source - light
    # Just beyond the source the ray must be outside its box (the source is on the silhouette)
    beyond = source + 1e-5 * d / np.linalg.norm(d)
    if np.all(beyond > np.array(box.lo) + 1e-9) and np.all(beyond < np.array(box.hi) - 1e-9):
        return None
    # The light must see the source point
    t_block, _ = caster.first_hit(light, d, 1e-9, 1.0 - 1e-7)
    if np.isfinite(t_block[0]):
        return None
    # Follow the ray beyond it; it must not re-enter its own box (silhouette point)
    t_hit, index = caster.first_hit(light, d, 1.0 + 1e-7)
    q = int(index[0])
    if q < 0 or caster.solids[q] == box.name:
        return None
    shadow = light + t_hit[0] * d
    # The receiver faces the light and the profile there is bright enough to show a shadow
    if caster.normal[q] @ (light - shadow) <= 0:
        return None
    if spot.relative_brightness(shadow - light) < notes.min_falloff:
        return None
    # The camera sees the shadow point, inside the image
    center = model.center_in_world
    t_cam, _ = caster.first_hit(center, shadow - center, 1e-9, 1.0 - 1e-7)
    if np.isfinite(t_cam[0]) or caster.normal[q] @ (center - shadow) <= 0:
        return None
    pixel, depth = project(model, shadow)
    m = notes.margin_px
    if depth <= 0 or not (m <= pixel[0] <= model.width - m and m <= pixel[1] <= model.height - m):
        return None
    return ShadowPoint(np.asarray(source, float), shadow, caster.names[q], pixel)


def shadow_annotations(desc: SceneDescription, rng: np.random.Generator) -> dict:
    """Shadow lines (box top corners) and planes (box top and vertical edges) of ``desc``.

    Returns
    -------
    dict with ``shadow_lines`` and ``shadow_planes`` in the bundle's format (noisy pixels,
    ``view0``), and ``clean``: the same with noise-free pixels, the 3D shadow points and the
    receiving polygons (for ``truth.json``). Noise: N(0, noise_px²) per pixel coordinate,
    drawn from ``rng`` in a fixed order.
    """
    notes = desc.annotations
    caster = QuadCaster(desc.quads())
    model = pinhole_model(desc.camera)
    spot = SpotGeometry.from_light(desc.light)
    lines, planes, clean_lines, clean_planes = [], [], [], []

    def noisy(pixel: np.ndarray) -> list[float]:
        return [float(v) for v in pixel + rng.normal(0.0, notes.noise_px, 2)]

    # Shadow corners cast by the boxes' top corners
    for box in desc.boxes:
        for vertex in box.top_corners():
            if len(lines) >= notes.max_lines:
                break
            hit = shadow_point(vertex, box, desc, caster, model, spot)
            if hit is None:
                continue
            lines.append(
                {"view": "view0", "shadow_pixel": noisy(hit.pixel), "vertex": vertex.tolist()}
            )
            clean_lines.append(
                {
                    "shadow_pixel": hit.pixel.tolist(),
                    "vertex": vertex.tolist(),
                    "shadow_point": hit.point_in_world.tolist(),
                    "polygon": hit.polygon,
                }
            )
    # Shadow edges cast by the boxes' silhouette edges
    for box in desc.boxes:
        for start, end, kind in box.edges():
            if len(planes) >= notes.max_planes:
                break
            hits = [
                shadow_point(start + f * (end - start), box, desc, caster, model, spot)
                for f in notes.plane_fractions
            ]
            if any(h is None for h in hits):
                continue
            if np.linalg.norm(hits[0].pixel - hits[1].pixel) < 5.0:
                continue  # too short to define an image line
            planes.append(
                {
                    "view": "view0",
                    "shadow_pixels": [noisy(h.pixel) for h in hits],
                    "edge": [start.tolist(), end.tolist()],
                }
            )
            clean_planes.append(
                {
                    "shadow_pixels": [h.pixel.tolist() for h in hits],
                    "edge": [start.tolist(), end.tolist()],
                    "kind": kind,
                    "shadow_points": [h.point_in_world.tolist() for h in hits],
                    "polygons": [h.polygon for h in hits],
                }
            )
    return {
        "shadow_lines": lines,
        "shadow_planes": planes,
        "clean": {"shadow_lines": clean_lines, "shadow_planes": clean_planes},
    }


# --------------------------------------------------------------------------------------------
# The object to insert


def icosphere(radius: float, subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere centred at the origin.

    Returns
    -------
    vertices : float64 (V, 3), metres, all at distance ``radius`` from the origin
    faces : int64 (F, 3), counter-clockwise seen from outside (normals point outward);
        V = 10 * 4**s + 2, F = 20 * 4**s for ``subdivisions`` s
    """
    phi = (1.0 + 5.0**0.5) / 2.0
    v = [
        (-1, phi, 0),
        (1, phi, 0),
        (-1, -phi, 0),
        (1, -phi, 0),
        (0, -1, phi),
        (0, 1, phi),
        (0, -1, -phi),
        (0, 1, -phi),
        (phi, 0, -1),
        (phi, 0, 1),
        (-phi, 0, -1),
        (-phi, 0, 1),
    ]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = [
        (0, 11, 5),
        (0, 5, 1),
        (0, 1, 7),
        (0, 7, 10),
        (0, 10, 11),
        (1, 5, 9),
        (5, 11, 4),
        (11, 10, 2),
        (10, 7, 6),
        (7, 1, 8),
        (3, 9, 4),
        (3, 4, 2),
        (3, 2, 6),
        (3, 6, 8),
        (3, 8, 9),
        (4, 9, 5),
        (2, 4, 11),
        (6, 2, 10),
        (8, 6, 7),
        (9, 8, 1),
    ]
    for _ in range(subdivisions):
        faces = _subdivide(faces, verts, {})
    return np.array(verts) * radius, np.array(faces, dtype=np.int64)


def _subdivide(faces: list, verts: list, cache: dict) -> list:
    """Split each triangle into four, new vertices on the unit sphere (appended to verts)."""

    def midpoint(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in cache:
            m = verts[i] + verts[j]
            verts.append(m / np.linalg.norm(m))
            cache[key] = len(verts) - 1
        return cache[key]

    out = []
    for a, b, c in faces:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        out += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return out
