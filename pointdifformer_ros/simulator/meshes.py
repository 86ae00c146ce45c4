"""Low-poly mesh primitives with per-face surface attributes, accumulated into one triangle soup.

Each face carries a reflectivity (0..1, drives intensity and detection), a pass-through
probability (glass and sparse foliage let some beams through without a return) and a class
label (ground, building, vegetation, …) used by tests and statistics, never by the sensor model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull

GROUND, BUILDING, VEGETATION, VEHICLE, POLE, FENCE, GLASS = range(7)
LABELS = ("ground", "building", "vegetation", "vehicle", "pole", "fence", "glass")


@dataclass
class Mesh:
    """Triangle soup: vertices (V, 3) float64, faces (F, 3) int64 and per-face attributes (F,)."""

    vertices: np.ndarray
    faces: np.ndarray
    reflectivity: np.ndarray
    passthrough: np.ndarray
    label: np.ndarray

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Mesh":
        return Mesh(self.vertices @ rotation.T + translation, self.faces, self.reflectivity, self.passthrough,
                    self.label)


@dataclass
class MeshBuilder:
    """Collects parts, then :meth:`build` concatenates them once (no quadratic re-copying)."""

    _parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

    def add(self, vertices: np.ndarray, faces: np.ndarray, reflectivity: float | np.ndarray, label: int,
            passthrough: float | np.ndarray = 0.0) -> None:
        n = len(faces)
        self._parts.append((np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64),
                            np.broadcast_to(np.asarray(reflectivity, dtype=np.float32), (n,)),
                            np.broadcast_to(np.asarray(passthrough, dtype=np.float32), (n,)),
                            np.full(n, label, dtype=np.uint8)))

    def add_mesh(self, mesh: Mesh) -> None:
        self._parts.append((mesh.vertices, mesh.faces, mesh.reflectivity, mesh.passthrough, mesh.label))

    def build(self) -> Mesh:
        if not self._parts:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.float32),
                        np.zeros(0, np.float32), np.zeros(0, np.uint8))
        offsets = np.cumsum([0] + [len(p[0]) for p in self._parts[:-1]])
        return Mesh(np.concatenate([p[0] for p in self._parts]),
                    np.concatenate([p[1] + o for p, o in zip(self._parts, offsets)]),
                    np.concatenate([p[2] for p in self._parts]).astype(np.float32),
                    np.concatenate([p[3] for p in self._parts]).astype(np.float32),
                    np.concatenate([p[4] for p in self._parts]))


_BOX_CORNERS = np.array([[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)])
_BOX_FACES = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                       [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box(center_xy: np.ndarray, yaw: float, length: float, width: float, z0: float, z1: float,
        forward_offset: float = 0.0, lateral_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A yawed box spanning z0..z1; offsets shift it in its own frame before placement."""
    local = _BOX_CORNERS * [length, width, z1 - z0] + [forward_offset, lateral_offset, z0]
    rot = yaw_matrix(yaw)
    return local @ rot.T + [center_xy[0], center_xy[1], 0.0], _BOX_FACES


def cylinder(center_xy: np.ndarray, radius: float, z0: float, z1: float, sides: int = 8,
             tilt: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """An open-bottom prism approximating a vertical cylinder (poles, trunks); ``tilt`` shifts the top."""
    ang = np.arange(sides) * 2 * np.pi / sides
    ring = np.column_stack([radius * np.cos(ang), radius * np.sin(ang)])
    top_shift = np.zeros(2) if tilt is None else np.asarray(tilt)
    bottom = np.column_stack([ring + center_xy, np.full(sides, z0)])
    top = np.column_stack([ring + center_xy + top_shift, np.full(sides, z1)])
    verts = np.concatenate([bottom, top, [[*(center_xy + top_shift), z1]]])
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.column_stack([i, j, i + sides]), np.column_stack([j, j + sides, i + sides])])
    cap = np.column_stack([i + sides, j + sides, np.full(sides, 2 * sides)])
    return verts, np.concatenate([side, cap])


def leaf_cloud(rng: np.random.Generator, center: np.ndarray, radii: np.ndarray, count: int,
               leaf_size: float) -> tuple[np.ndarray, np.ndarray]:
    """``count`` randomly oriented small triangles filling an ellipsoid: foliage that beams partly
    penetrate, so returns scatter through the crown's volume like real vegetation."""
    u = rng.standard_normal((count, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.random(count) ** (1.0 / 3.0)
    centers = center + u * r[:, None] * radii
    a = rng.standard_normal((count, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(a, rng.standard_normal((count, 3)))
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-9)
    scale = leaf_size * rng.uniform(0.6, 1.4, (count, 1))
    verts = np.stack([centers + scale * a, centers - 0.5 * scale * a + 0.87 * scale * b,
                      centers - 0.5 * scale * a - 0.87 * scale * b], axis=1).reshape(-1, 3)
    return verts, np.arange(3 * count).reshape(-1, 3)


def _hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    # Orient outwards (embree does not cull, but normals feed the incidence angle sign-free anyway).
    centroid = points.mean(axis=0)
    normals = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    flip = np.einsum("ij,ij->i", normals, points[faces[:, 0]] - centroid) < 0
    faces[flip] = faces[flip][:, ::-1]
    return points, faces


# Side profiles of a few body styles: x as a fraction of the length, z in metres above the ground.
_PROFILES = {
    "sedan": [(-0.50, 0.30), (0.50, 0.30), (0.51, 0.75), (0.27, 0.95), (0.12, 1.45), (-0.22, 1.45),
              (-0.38, 1.05), (-0.50, 0.98)],
    "hatch": [(-0.50, 0.30), (0.50, 0.30), (0.51, 0.78), (0.28, 0.98), (0.12, 1.50), (-0.43, 1.50),
              (-0.50, 1.25)],
    "van": [(-0.50, 0.30), (0.50, 0.30), (0.51, 0.95), (0.40, 1.25), (0.30, 1.90), (-0.50, 1.90)],
}
_SIZE = {"sedan": (4.6, 1.80), "hatch": (4.1, 1.75), "van": (5.0, 1.95)}  # length, width [m]


def car(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """A random car in its own frame (x forward, origin on the ground under its centre) -> (verts, faces, length)."""
    style = str(rng.choice(list(_PROFILES)))
    length = _SIZE[style][0] * rng.uniform(0.92, 1.08)
    width = _SIZE[style][1] * rng.uniform(0.95, 1.05)
    prof = np.asarray(_PROFILES[style]) * [length, rng.uniform(0.95, 1.05)]
    half = np.where(prof[:, 1] > 1.0, 0.42 * width, 0.5 * width)  # the cabin is narrower than the body
    pts = np.concatenate([np.column_stack([prof[:, 0], half, prof[:, 1]]),
                          np.column_stack([prof[:, 0], -half, prof[:, 1]])])
    body_v, body_f = _hull(pts)
    verts, faces = [body_v], [body_f]
    offset = len(body_v)
    for fx in (-0.33, 0.31):  # wheels as flat boxes in the wheel arches
        for side in (-1, 1):
            v, f = box(np.array([fx * length, side * (0.5 * width - 0.12)]), 0.0, 0.62, 0.22, 0.0, 0.62)
            verts.append(v)
            faces.append(f + offset)
            offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), length
