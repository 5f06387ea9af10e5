"""Ray-cast scanning of a labelled triangle scene (Open3D ``RaycastingScene``).

Casting rays against the meshes gives true first-hit visibility, so vehicles occlude one
another the way they do for a real scanner (a z-buffer over point samples leaks through
the gaps between samples near the sensor; see NOTES.md "Synthetic scans").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._mesh import Mesh

#: class codes of the ground-truth ``class`` column
CLASSES = {
    "floor": 0, "ceiling": 1, "wall": 2, "pillar": 3, "duct": 4, "clutter": 5,
    "vehicle": 6, "outlier": 7,
}
BACKGROUND, OUTLIER = -1, -2


@dataclass
class LabelledScene:
    """A mesh with per-triangle instance label, class code and reflectivity."""

    mesh: Mesh
    label: np.ndarray  # (T,) int32: vehicle id or BACKGROUND
    cls: np.ndarray  # (T,) uint8
    reflectivity: np.ndarray  # (T,) float32 in [0, 1]

    def raycaster(self):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(self.mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(self.mesh.triangles.astype(np.uint32)),
        )
        return scene


@dataclass
class Returns:
    """Scanner returns in scene coordinates, one row per point."""

    xyz: np.ndarray
    label: np.ndarray
    cls: np.ndarray
    intensity: np.ndarray
    gps_time: np.ndarray
    sensor: np.ndarray  # (N, 3) sensor position of each return


def cast(scene: LabelledScene, raycaster, origins: np.ndarray, directions: np.ndarray,
         times: np.ndarray, rng: np.random.Generator, *, max_range: float,
         range_noise: float, chunk: int = 2_000_000) -> Returns:
    """Cast rays (``origins`` (N,3), unit ``directions``) and keep the hits within range.

    Range noise is Gaussian along the ray (σ = ``range_noise`` m). Intensity follows the
    hit triangle's reflectivity, the incidence angle and range (a Lambertian return with
    1/(1 + (r/30 m)²) fall-off), quantised to uint16 as in LAS.
    """
    import open3d as o3d

    parts = []
    for s in range(0, len(origins), chunk):
        o, d = origins[s : s + chunk], directions[s : s + chunk]
        rays = o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32))
        hit = raycaster.cast_rays(rays)
        t = hit["t_hit"].numpy().astype(np.float64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        normal = hit["primitive_normals"].numpy().astype(np.float64)
        ok = np.isfinite(t) & (t <= max_range)
        t, prim, normal = t[ok], prim[ok], normal[ok]
        o, d, tm = o[ok], d[ok], times[s : s + chunk][ok]
        rng_t = t + rng.normal(0.0, range_noise, len(t)) if range_noise > 0 else t
        xyz = o + d * rng_t[:, None]
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, d))
        refl = scene.reflectivity[prim]
        power = refl * (0.25 + 0.75 * cos_inc) / (1.0 + (t / 30.0) ** 2)
        power *= rng.lognormal(0.0, 0.08, len(t))
        intensity = np.clip(power * 65535, 0, 65535).astype(np.uint16)
        parts.append(Returns(xyz, scene.label[prim], scene.cls[prim], intensity, tm, o))
    return Returns(*(np.concatenate([getattr(p, f) for p in parts]) if parts else
                     np.zeros((0,)) for f in Returns.__dataclass_fields__))


def sphere_directions(n: int, rng: np.random.Generator, min_elevation_deg: float = -70.0,
                      max_elevation_deg: float = 90.0) -> np.ndarray:
    """``n`` unit directions uniform on the sphere between two elevations."""
    lo, hi = np.sin(np.radians([min_elevation_deg, max_elevation_deg]))
    z = rng.uniform(lo, hi, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def cone_directions(n: int, axis: np.ndarray, half_angle: float,
                    rng: np.random.Generator) -> np.ndarray:
    """``n`` unit directions uniform within a cone of ``half_angle`` (rad) about ``axis``."""
    axis = axis / np.linalg.norm(axis)
    cos_max = np.cos(half_angle)
    z = rng.uniform(cos_max, 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(1 - z * z)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    return (r * np.cos(phi))[:, None] * u + (r * np.sin(phi))[:, None] * v + z[:, None] * axis
