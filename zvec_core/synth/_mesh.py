"""Small triangle-mesh helpers for the synthetic scenes (numpy only, outward normals)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """Triangle soup: ``vertices`` (V, 3) float64, ``triangles`` (T, 3) int32."""

    vertices: np.ndarray
    triangles: np.ndarray

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Mesh":
        return Mesh(self.vertices @ np.asarray(rotation).T + translation, self.triangles)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)


def concat(meshes: list[Mesh]) -> Mesh:
    """One mesh of all ``meshes`` (triangle order kept)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]) if meshes else np.zeros((0, 3)),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]).astype(np.int32)
        if meshes
        else np.zeros((0, 3), np.int32),
    )


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation about a unit ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


_BOX_TRIS = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
    dtype=np.int32,
)


def box(center, size, yaw: float = 0.0) -> Mesh:
    """Axis-aligned (then yawed about z) box with outward-facing triangles."""
    hx, hy, hz = np.asarray(size, dtype=np.float64) / 2
    v = np.array([[-hx, -hy, -hz], [hx, -hy, -hz], [hx, hy, -hz], [-hx, hy, -hz],
                  [-hx, -hy, hz], [hx, -hy, hz], [hx, hy, hz], [-hx, hy, hz]])
    return Mesh(v @ rot_z(yaw).T + np.asarray(center, dtype=np.float64), _BOX_TRIS.copy())


def quad(corners) -> Mesh:
    """Two triangles over four corners given counter-clockwise seen from the normal side."""
    return Mesh(np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int32))


def cylinder(p0, p1, radius: float, segments: int = 24, *, radius1: float | None = None) -> Mesh:
    """Closed cylinder (or cone frustum when ``radius1`` differs) from ``p0`` to ``p1``."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    w = axis / length
    helper = np.array([1.0, 0, 0]) if abs(w[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    t = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.cos(t)[:, None] * u + np.sin(t)[:, None] * v
    r1 = radius if radius1 is None else radius1
    bottom = p0 + radius * ring
    top = p1 + max(r1, 1e-6) * ring
    vertices = np.concatenate([bottom, top, [p0, p1]])
    i = np.arange(segments)
    j = (i + 1) % segments
    c0, c1 = 2 * segments, 2 * segments + 1
    side = np.concatenate([np.stack([i, j, segments + j], 1), np.stack([i, segments + j, segments + i], 1)])
    cap0 = np.stack([np.full(segments, c0), j, i], 1)
    cap1 = np.stack([np.full(segments, c1), segments + i, segments + j], 1)
    return Mesh(vertices, np.concatenate([side, cap0, cap1]).astype(np.int32))


def triangle_normals(mesh: Mesh) -> np.ndarray:
    v = mesh.vertices[mesh.triangles]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def triangle_areas(mesh: Mesh) -> np.ndarray:
    v = mesh.vertices[mesh.triangles]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def sample_surface(mesh: Mesh, density: float, rng: np.random.Generator,
                   triangle_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random samples, ``density`` per m²; returns (points, triangle ids)."""
    areas = triangle_areas(mesh)
    if triangle_mask is not None:
        areas = np.where(triangle_mask, areas, 0.0)
    total = areas.sum()
    n = int(rng.poisson(total * density)) if total > 0 else 0
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    tri = rng.choice(len(areas), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = (1 - s), s * (1 - r2), s * r2
    v = mesh.vertices[mesh.triangles[tri]]
    return a[:, None] * v[:, 0] + b[:, None] * v[:, 1] + c[:, None] * v[:, 2], tri
