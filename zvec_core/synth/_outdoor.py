"""A small outdoor tile, the kind of scan a user hands ZVeC by mistake: no ceiling, a
sloped and rolling terrain, buildings and trees, seen from above (an aerial survey).

It exists so that the pipeline is tried on a scan that is not a garage: it must either run
to a clean end with whatever it finds or refuse the scan with one line, never crash.
"""

from __future__ import annotations

import numpy as np

from ..cloud import PointCloud
from ._mesh import box, concat, cylinder, sample_surface, triangle_normals


def make_outdoor(seed: int = 0, *, size: float = 60.0, density: float = 25.0,
                 slope: float = 0.04, buildings: int = 3, trees: int = 12,
                 offset=(537000.0, 4813000.0, 210.0)) -> PointCloud:
    """An aerial-like scan of a ``size`` × ``size`` m tile.

    Parameters
    ----------
    seed : int
        The same seed gives the same tile.
    size : float
        Side of the tile, m.
    density : float
        Samples per m² of surface facing up (walls get a fifth of it, as from an oblique
        aerial scanner).
    slope : float
        Mean slope of the terrain along x (rise / run); a few decimetres of rolling relief
        are added on top.
    buildings, trees : int
        How many of each to place.
    offset : (3,) floats
        World position of the tile's lower corner (UTM-like).

    Returns
    -------
    PointCloud
        World origin at ``offset``; attributes ``intensity`` (uint16) and
        ``classification`` (uint8: 2 ground, 5 high vegetation, 6 building; ASPRS codes).
    """
    rng = np.random.default_rng(seed)

    def terrain(x, y):
        return (slope * x + 0.3 * np.sin(x / 7.0 + 1.3) * np.cos(y / 9.0)
                + 0.15 * np.sin(y / 4.0))

    n_ground = int(rng.poisson(size * size * density))
    gx, gy = rng.uniform(0, size, n_ground), rng.uniform(0, size, n_ground)
    parts = [np.stack([gx, gy, terrain(gx, gy)], axis=1)]
    classes = [np.full(n_ground, 2, np.uint8)]

    meshes = []
    for _ in range(buildings):
        w, d, h = rng.uniform(8, 14), rng.uniform(8, 14), rng.uniform(4, 9)
        cx, cy = rng.uniform(w, size - w), rng.uniform(d, size - d)
        base = terrain(cx, cy)
        meshes.append(box((cx, cy, base + h / 2), (w, d, h), yaw=rng.uniform(0, np.pi)))
    if meshes:
        building = concat(meshes)
        up = triangle_normals(building)[:, 2] > 0.5
        roof, _ = sample_surface(building, density, rng, triangle_mask=up)
        walls, _ = sample_surface(building, density / 5, rng, triangle_mask=np.abs(
            triangle_normals(building)[:, 2]) < 0.5)
        parts += [roof, walls]
        classes += [np.full(len(roof) + len(walls), 6, np.uint8)]
    for _ in range(trees):
        cx, cy = rng.uniform(2, size - 2), rng.uniform(2, size - 2)
        base, h, r = terrain(cx, cy), rng.uniform(5, 12), rng.uniform(1.5, 3.5)
        trunk = cylinder((cx, cy, base), (cx, cy, base + 0.6 * h), 0.2, segments=8)
        t_pts, _ = sample_surface(trunk, density / 5, rng)
        n_crown = int(rng.poisson(np.pi * r * r * density * 1.5))
        v = rng.normal(size=(n_crown, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        crown = np.array([cx, cy, base + 0.6 * h + r]) + v * r * rng.uniform(0.7, 1.0, (n_crown, 1))
        parts += [t_pts, crown]
        classes += [np.full(len(t_pts) + len(crown), 5, np.uint8)]
    xyz = np.concatenate(parts)
    xyz += rng.normal(scale=0.02, size=xyz.shape)
    xyz[:, 2] -= xyz[:, 2].min()
    cls = np.concatenate(classes)
    intensity = np.where(cls == 2, 600, np.where(cls == 6, 1400, 900)) + rng.integers(0, 200, len(cls))
    return PointCloud(xyz, origin=np.asarray(offset, dtype=np.float64),
                      attributes={"intensity": intensity.astype(np.uint16), "classification": cls})
