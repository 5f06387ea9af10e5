"""Single-vehicle partial scans with their complete surfaces (for completion work).

One vehicle stands on a floor (so its underbody is never seen), optionally between two
parked neighbours that occlude it, and a scanner looks at it along one of several paths:

``aisle``  walking the aisle past its nose (or tail), neighbours 0.4–0.9 m away on both
           sides: the typical garage view (front, hood, part of the roof; sides hidden)
``side``   walking along one long side: one side, part of the roof, the near corners
``front``  a few poses in front of one end: that end only, a little roof
``roof``   from above (a ramp or mezzanine): roof, hood and trunk, sides barely
``orbit``  half an orbit around it: near-complete, for ablations

Points are in a Z-up frame with the vehicle at a random position and heading, so that a
normaliser has something to undo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from . import _vehicles as veh
from ._garage import outer_surface
from ._mesh import concat, quad, rot_z
from ._scanner import LabelledScene, cast, cone_directions

VIEWS = ("aisle", "side", "front", "roof", "orbit")


@dataclass
class PartialVehicle:
    """A partial scan of one vehicle and its ground truth (same frame, metres)."""

    points: np.ndarray  # (N, 3) observed points of the vehicle
    surface: np.ndarray  # (M, 3) complete outer surface
    body_type: str
    length: float
    width: float
    height: float
    center: np.ndarray  # footprint centre on the ground, (3,)
    yaw: float  # heading of the nose, rad
    view: str
    seen_fraction: float
    sensors: np.ndarray  # (P, 3) scan poses used


def make_partial_vehicle(seed: int = 0, *, body_type: str | None = None, view: str = "random",
                         points: int = 20000, noise: float = 0.005,
                         surface_density: float = 1500.0) -> PartialVehicle:
    """Scan one synthetic vehicle partially.

    Parameters
    ----------
    seed : int
        Same seed, same vehicle, pose and scan.
    body_type : str, optional
        One of :data:`~zvec_core.synth.BODY_TYPES`; random if None.
    view : str
        One of :data:`VIEWS` or ``"random"``.
    points : int
        Approximate number of observed points wanted.
    noise : float
        Range noise σ in metres.
    surface_density : float
        Samples per m² of the complete surface.
    """
    if view != "random" and view not in VIEWS:
        raise ConfigError(f"unknown view {view!r}; choose from {', '.join(VIEWS)} or random")
    if body_type is not None and body_type not in veh.BODY_TYPES:
        raise ConfigError(f"unknown body type {body_type!r}; choose from {veh.BODY_TYPES}")
    if points < 100:
        raise ConfigError(f"points must be ≥ 100, got {points}")
    rng = np.random.default_rng(seed)
    if view == "random":
        view = str(rng.choice(VIEWS))
    spec = veh.random_spec(rng, body_type)
    yaw = float(rng.uniform(-np.pi, np.pi))
    centre = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 0.0])
    rot = rot_z(yaw)

    mesh, _ = veh.vehicle_mesh(spec)
    meshes = [mesh.transformed(rot, centre)]
    labels = [np.zeros(mesh.n_triangles, np.int32)]
    if view in ("aisle", "front"):
        for side in (-1.0, 1.0):
            nb = veh.random_spec(rng)
            gap = rng.uniform(0.4, 0.9)
            offset = np.array([rng.uniform(-0.3, 0.3), side * ((spec.width + nb.width) / 2 + gap), 0])
            nyaw = 0.0 if rng.random() < 0.5 else np.pi
            nmesh, _ = veh.vehicle_mesh(nb)
            meshes.append(nmesh.transformed(rot @ rot_z(nyaw), centre + rot @ offset))
            labels.append(np.full(nmesh.n_triangles, 1, np.int32))
    s = 30.0
    floor = quad([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]]).transformed(np.eye(3), centre)
    meshes.append(floor)
    labels.append(np.full(2, -1, np.int32))
    label = np.concatenate(labels)
    scene = LabelledScene(concat(meshes), label, np.zeros(len(label), np.uint8),
                          np.full(len(label), 0.5, np.float32))

    sensors = _poses(view, spec, rng) @ rot.T + centre
    target = centre + rot @ np.array([0, 0, spec.height / 2])
    radius = 0.5 * math.sqrt(spec.length**2 + spec.width**2 + spec.height**2)
    raycaster = scene.raycaster()
    got = []
    n_got, rays = 0, max(points * 2, 2000)
    for _ in range(6):
        per = int(math.ceil(rays / len(sensors)))
        origins, dirs = [], []
        for p in sensors:
            axis = target - p
            dist = np.linalg.norm(axis)
            half = math.asin(min(radius / dist, 0.999))
            origins.append(np.repeat(p[None], per, 0))
            dirs.append(cone_directions(per, axis, half, rng))
        origins, dirs = np.concatenate(origins), np.concatenate(dirs)
        ret = cast(scene, raycaster, origins, dirs, np.zeros(len(origins)), rng,
                   max_range=100.0, range_noise=noise)
        mine = ret.xyz[ret.label == 0]
        got.append(mine)
        n_got += len(mine)
        if n_got >= points:
            break
        rays = max(int((points - n_got) * len(origins) / max(len(mine), 1) * 1.1), 1000)
    observed = np.concatenate(got)[:points] if n_got else np.zeros((0, 3))
    surface = outer_surface(spec, surface_density, rng) @ rot.T + centre
    seen = _seen(observed, surface)
    return PartialVehicle(observed, surface, spec.body_type, spec.length, spec.width,
                          spec.height, centre, yaw, view, seen, sensors)


def _poses(view: str, spec: veh.VehicleSpec, rng: np.random.Generator) -> np.ndarray:
    """Scan poses in the vehicle frame (x forward, z up)."""
    hl, hw = spec.length / 2, spec.width / 2
    h = rng.uniform(1.6, 2.1)
    if view == "aisle":
        end = rng.choice([-1.0, 1.0])
        d = hl + rng.uniform(2.0, 3.2)
        y = np.linspace(-6, 6, 25)
        return np.stack([np.full_like(y, end * d), y, np.full_like(y, h)], 1)
    if view == "side":
        side = rng.choice([-1.0, 1.0])
        d = hw + rng.uniform(1.5, 3.0)
        x = np.linspace(-hl - 3, hl + 3, 25)
        return np.stack([x, np.full_like(x, side * d), np.full_like(x, h)], 1)
    if view == "front":
        end = rng.choice([-1.0, 1.0])
        d = hl + rng.uniform(1.5, 3.0)
        y = np.linspace(-1.0, 1.0, 5)
        return np.stack([np.full_like(y, end * d), y, np.full_like(y, h)], 1)
    if view == "roof":
        z = spec.height + rng.uniform(2.0, 3.5)
        a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        return np.stack([0.8 * hl * np.cos(a), 0.8 * hw * np.sin(a), np.full_like(a, z)], 1)
    start = rng.uniform(0, 2 * np.pi)
    a = np.linspace(start, start + np.pi, 24)
    r = hl + 2.5
    return np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, h)], 1)


def _seen(observed: np.ndarray, surface: np.ndarray, radius: float = 0.05) -> float:
    from scipy.spatial import cKDTree

    if len(observed) == 0:
        return 0.0
    dist, _ = cKDTree(observed).query(surface, distance_upper_bound=radius, workers=-1)
    return float(np.isfinite(dist).mean())
