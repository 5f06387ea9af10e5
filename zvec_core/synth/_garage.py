"""Synthetic underground-garage scans with ground truth.

The scene is built in the *level frame* (floor z = 0, aisles along x, rows of bays
stacked along y) and then turned by one rotation: a ramp tilts the whole level (floor,
ceiling, ducts, cars — NOTES.md "Synthetic scans"), a scan tilt turns it about a random
horizontal axis. Layout across y is modules of [row, aisle, row] separated by pillar
medians; one row may have 60° angled bays. A mobile scanner walks each aisle at 1.8 m
and casts rays uniformly over the sphere (minus a blind cone below the operator); first
hits with range noise, intensity and gps_time are the scan, plus injected outliers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..cloud import PointCloud
from ..errors import ConfigError
from . import _vehicles as veh
from ._mesh import (
    Mesh, box, concat, cylinder, quad, rot_axis, rot_x, rot_z, sample_surface, triangle_normals,
)
from ._scanner import BACKGROUND, CLASSES, OUTLIER, LabelledScene, cast, sphere_directions


class GarageConfig(BaseModel):
    """Everything that defines a synthetic garage scan (deterministic per seed)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(0, description="random seed; same seed, same scan")
    size: tuple[float, float] = Field((36.0, 30.0), description="level extent x × y, m")
    cars: int = Field(30, ge=0, description="vehicles to park (capped by the bays)")
    points: int = Field(3_000_000, ge=1000, description="scanner returns before outliers")
    noise: float = Field(0.01, ge=0, description="range noise σ along the ray, m")
    outliers: float = Field(0.002, ge=0, le=0.5, description="injected outliers / returns")
    offset: tuple[float, float, float] = Field(
        (537000.0, 4813000.0, 110.0), description="UTM-like world origin, m"
    )
    ramp_slope: float = Field(0.0, ge=-0.2, le=0.2, description="level slope along y, rise/run")
    tilt_deg: float = Field(0.0, ge=0, le=10, description="scan tilt about a random horizontal axis, °")
    ceiling: bool = Field(True, description="False: no ceiling (open deck)")
    ceiling_height: float = Field(2.7, ge=2.4, le=4.0, description="floor to ceiling, m")
    clutter: int = Field(12, ge=0, description="bins, cones and boxes")
    ducts: int = Field(3, ge=0, description="ducts/pipes along the aisles")
    angled_row: bool = Field(True, description="one row of 60° angled bays when ≥ 2 rows")
    tight_gap: float = Field(0.4, ge=0.2, description="gap of the tightest neighbours, m")
    body_types: tuple[str, ...] = Field(veh.BODY_TYPES, description="types to draw from")
    bay_width: float = Field(2.5, gt=2.1, description="perpendicular bay pitch, m")
    bay_depth: float = Field(4.7, gt=3.5, description="row depth, m")
    aisle_width: float = Field(5.0, gt=3.0, description="aisle width, m")
    sensor_height: float = Field(1.8, gt=0.3, description="scanner height above floor, m")
    pose_spacing: float = Field(0.3, gt=0.01, description="distance between scan poses, m")
    max_range: float = Field(40.0, gt=1, description="scanner maximum range, m")
    surface_density: float = Field(1000.0, gt=0, description="truth surface samples per m²")

    @field_validator("body_types")
    @classmethod
    def _known_types(cls, v):
        bad = [t for t in v if t not in veh.BODY_TYPES]
        if bad or not v:
            raise ValueError(f"unknown body types {bad}; choose from {veh.BODY_TYPES}")
        return v

    @model_validator(mode="after")
    def _fits(self):
        w, length = self.size
        if w < 8 or length < self.bay_depth + self.aisle_width:
            raise ValueError(
                f"size {w}×{length} m is too small: need ≥ 8 m × "
                f"{self.bay_depth + self.aisle_width} m (one row and an aisle)"
            )
        return self


@dataclass
class Vehicle:
    id: int
    spec: veh.VehicleSpec
    center: np.ndarray  # level frame (x, y) of the footprint centre
    yaw: float  # heading of the nose in the level frame, rad
    row: int
    style: str


@dataclass
class GarageScan:
    """A synthetic scan and its ground truth (local coordinates = scene coordinates)."""

    cloud: PointCloud
    label: np.ndarray  # (N,) int32 vehicle id | -1 background | -2 outlier
    cls: np.ndarray  # (N,) uint8, see CLASSES
    vehicles: list[dict]
    surfaces: dict[int, np.ndarray]  # vehicle id → (M, 3) complete outer surface, local
    planes: dict[str, dict]
    config: GarageConfig
    timings: dict[str, float] = field(default_factory=dict)


_MEDIAN = 0.6
_REAR_GAP = 0.4
_ANGLE = math.radians(60.0)
_ANGLED_PITCH = 3.1
_ANGLED_TYPES = ("sedan", "hatchback", "suv")


def _layout_rows(cfg: GarageConfig):
    """Rows (y_back, direction, style) and aisle centres along y in the level frame."""
    width, length = cfg.size
    d, a = cfg.bay_depth, cfg.aisle_width
    module = 2 * d + a
    k = max(int((length + _MEDIAN) // (module + _MEDIAN)), 0)
    rows, aisles = [], []
    if k == 0:
        extra = length - d - a
        rows.append((0.0, 1))
        aisles.append(d + (a + extra) / 2)
        return rows, aisles
    extra = (length - k * module - (k - 1) * _MEDIAN) / k
    y = 0.0
    for i in range(k):
        aw = a + extra
        rows.append((y, 1))
        aisles.append(y + d + aw / 2)
        rows.append((y + 2 * d + aw, -1))
        y += 2 * d + aw + _MEDIAN
    return rows, aisles


def _bays(cfg: GarageConfig, rng: np.random.Generator):
    """All bays: (row index, x centre, style)."""
    width, _ = cfg.size
    rows, aisles = _layout_rows(cfg)
    styles = ["perpendicular"] * len(rows)
    if cfg.angled_row and len(rows) >= 2:
        styles[int(rng.integers(len(rows)))] = "angled"
    bays = []
    for r, style in enumerate(styles):
        pitch = _ANGLED_PITCH if style == "angled" else cfg.bay_width
        n = int((width - 1.0) // pitch)
        x0 = (width - n * pitch) / 2
        bays += [(r, x0 + (i + 0.5) * pitch, style) for i in range(n)]
    return rows, aisles, styles, bays


def _park(cfg: GarageConfig, rng: np.random.Generator):
    rows, aisles, styles, bays = _bays(cfg, rng)
    k = min(cfg.cars, len(bays))
    chosen = np.sort(rng.choice(len(bays), size=k, replace=False)) if k else np.zeros(0, int)
    occupied = set(int(i) for i in chosen)
    vehicles: list[Vehicle] = []
    angled_types = tuple(t for t in cfg.body_types if t in _ANGLED_TYPES) or cfg.body_types
    heading_sign = {r: float(rng.choice([-1.0, 1.0])) for r in range(len(rows))}
    for vid, b in enumerate(chosen):
        r, xc, style = bays[b]
        y_back, direction = rows[r]
        if style == "angled":
            spec = veh.random_spec(rng, types=angled_types)
            depth = spec.length * math.sin(_ANGLE) + spec.width * math.cos(_ANGLE)
            yc = y_back + direction * (0.3 + depth / 2)
            # nose into the bay (towards the back line), leaning the row's way
            yaw = math.atan2(-direction * math.sin(_ANGLE), heading_sign[r] * math.cos(_ANGLE))
        else:
            spec = veh.random_spec(rng, types=cfg.body_types)
            yc = y_back + direction * (_REAR_GAP + spec.length / 2)
            nose_in = rng.random() < 0.6
            yaw = -direction * math.pi / 2 if nose_in else direction * math.pi / 2
            xc = xc + rng.uniform(-0.12, 0.12)
        vehicles.append(Vehicle(vid, spec, np.array([xc, yc]), yaw, r, style))
    _tighten(cfg, vehicles, bays, chosen, rng)
    empty = [bays[i] for i in range(len(bays)) if i not in occupied]
    return rows, aisles, styles, vehicles, empty


def _tighten(cfg, vehicles, bays, chosen, rng):
    """Make some neighbours (and at least one pair) exactly ``tight_gap`` apart in x."""
    pairs = []
    for i in range(len(vehicles) - 1):
        a, b = vehicles[i], vehicles[i + 1]
        if a.row == b.row and a.style == b.style == "perpendicular" and chosen[i + 1] == chosen[i] + 1:
            pairs.append(i)
    if not pairs:
        return
    tight = [i for i in pairs if rng.random() < 0.3] or [pairs[int(rng.integers(len(pairs)))]]
    for i in pairs:  # never closer than tight_gap
        a, b = vehicles[i], vehicles[i + 1]
        gap = (b.center[0] - a.center[0]) - (a.spec.width + b.spec.width) / 2
        if i in tight or gap < cfg.tight_gap:
            b.center[0] += cfg.tight_gap - gap
    # the shifts above may have pushed a car into its right neighbour: re-check left to right
    for i in pairs:
        a, b = vehicles[i], vehicles[i + 1]
        gap = (b.center[0] - a.center[0]) - (a.spec.width + b.spec.width) / 2
        if gap < cfg.tight_gap - 1e-9:
            b.center[0] += cfg.tight_gap - gap


_REFLECT = {"floor": 0.22, "ceiling": 0.30, "wall": 0.35, "pillar": 0.45, "duct": 0.65,
            "clutter": 0.55}


def _static_scene(cfg: GarageConfig, rows, aisles, styles, empty, rng):
    """Floor, ceiling, walls, pillars, ducts, beams and clutter as (mesh, class) pieces."""
    width, length = cfg.size
    h = cfg.ceiling_height
    pieces: list[tuple[Mesh, str]] = []
    pieces.append((quad([[0, 0, 0], [width, 0, 0], [width, length, 0], [0, length, 0]]), "floor"))
    if cfg.ceiling:
        pieces.append((quad([[0, 0, h], [0, length, h], [width, length, h], [width, 0, h]]), "ceiling"))
    wall_top = h if cfg.ceiling else h + 0.6
    for a, b in (([0, 0], [width, 0]), ([width, 0], [width, length]),
                 ([width, length], [0, length]), ([0, length], [0, 0])):
        pieces.append((quad([[*a, 0], [*b, 0], [*b, wall_top], [*a, wall_top]]), "wall"))
    # pillars in the medians, pilasters on the two long walls, every three bays
    step = 3 * cfg.bay_width
    xs = np.arange(step, width - 0.5, step)
    for r, (y_back, direction) in enumerate(rows):
        if direction == -1 and r + 1 < len(rows):  # a median follows this row
            yc = y_back + _MEDIAN / 2
            for x in xs:
                pieces.append((box([x, yc, wall_top / 2], [0.5, 0.5, wall_top]), "pillar"))
    for y_wall, sign, r in ((0.0, 1, 0), (length, -1, len(rows) - 1)):
        if styles[r] == "perpendicular" and abs(rows[r][0] - y_wall) < 1e-6:
            for x in xs:
                pieces.append((box([x, y_wall + sign * 0.15, wall_top / 2], [0.5, 0.3, wall_top]), "pillar"))
    if cfg.ceiling:
        # cross beams (bottom at h - 0.25) and ducts hung along x below the ceiling
        for x in np.arange(step / 2, width, 2 * step):
            pieces.append((box([x, length / 2, h - 0.125], [0.3, length, 0.25]), "duct"))
        ys = rng.uniform(1.0, length - 1.0, cfg.ducts)
        for y in ys:
            radius = float(rng.uniform(0.08, 0.18))
            zc = h - 0.06 - radius
            pieces.append((cylinder([0.0, y, zc], [width, y, zc], radius, 16), "duct"))
    # clutter in empty bays and at the aisle ends
    slots = [(x, rows[r][0] + rows[r][1] * cfg.bay_depth / 2) for r, x, _ in empty]
    slots += [(x, y) for y in aisles for x in (0.6, width - 0.6)]
    order = rng.permutation(len(slots))
    for k in range(min(cfg.clutter, len(slots))):
        x, y = slots[order[k]]
        x += rng.uniform(-0.5, 0.5)
        y += rng.uniform(-0.8, 0.8) if k < len(empty) else 0.0
        kind = rng.choice(["bin", "cone", "box"])
        if kind == "bin":
            hgt = rng.uniform(0.9, 1.1)
            pieces.append((cylinder([x, y, 0], [x, y, hgt], 0.3, 16), "clutter"))
        elif kind == "cone":
            hgt = rng.uniform(0.5, 0.75)
            pieces.append((cylinder([x, y, 0], [x, y, hgt], 0.18, 16, radius1=0.02), "clutter"))
        else:
            s = rng.uniform(0.4, 1.2, 3)
            s[2] = min(s[2], 1.2)
            pieces.append((box([x, y, s[2] / 2], s, rng.uniform(0, np.pi)), "clutter"))
    return pieces


def _level_rotation(cfg: GarageConfig, rng: np.random.Generator) -> np.ndarray:
    rot = rot_x(math.atan(cfg.ramp_slope))
    if cfg.tilt_deg:
        phi = rng.uniform(0, 2 * np.pi)
        rot = rot_axis([math.cos(phi), math.sin(phi), 0.0], math.radians(cfg.tilt_deg)) @ rot
    return rot


def vehicle_pose(v_center: np.ndarray, yaw: float, rotation: np.ndarray):
    """Vehicle frame → scene: ``p ↦ rotation @ (Rz(yaw) p + [cx, cy, 0])``."""
    r = rotation @ rot_z(yaw)
    t = rotation @ np.array([v_center[0], v_center[1], 0.0])
    return r, t


def outer_surface(spec: veh.VehicleSpec, density: float, rng: np.random.Generator) -> np.ndarray:
    """Samples of a vehicle's complete outer surface in its own frame.

    Everything a sensor at or above the ground could see: body and wheels, without the
    underbody (faces pointing straight down, n_z < -0.9), body skin hidden inside the wheels and wheel parts
    inside the body.
    """
    import open3d as o3d

    body = veh.body_mesh(spec)
    down = triangle_normals(body)[:, 2] < -0.9
    pts, _ = sample_surface(body, density, rng, ~down)
    pts = pts[~veh.inside_wheels(spec, pts, margin=0.005)]
    wheels = concat(veh.wheel_meshes(spec))
    wn = triangle_normals(wheels)[:, 2] < -0.9
    wpts, _ = sample_surface(wheels, density, rng, ~wn)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(body.vertices.astype(np.float32)),
                        o3d.core.Tensor(body.triangles.astype(np.uint32)))
    occ = scene.compute_occupancy(o3d.core.Tensor(wpts.astype(np.float32))).numpy()
    return np.concatenate([pts, wpts[occ == 0]])


def make_garage(config: GarageConfig | None = None, **overrides) -> GarageScan:
    """Synthesise a garage scan with ground truth.

    Parameters
    ----------
    config : GarageConfig, optional
        Defaults give a 36 m × 30 m level with 30 vehicles and ~3 M returns.
    **overrides
        Fields of :class:`GarageConfig` to change.

    Returns
    -------
    GarageScan
        ``cloud`` (origin = ``config.offset``, attributes intensity and gps_time, rows in
        acquisition order), per-point ``label``/``cls``, vehicle records, complete
        surfaces and the true ground/ceiling planes (local coordinates).
    """
    cfg = config or GarageConfig()
    if overrides:
        try:
            cfg = GarageConfig(**{**cfg.model_dump(), **overrides})
        except ValueError as exc:
            raise ConfigError(f"bad garage settings: {exc}") from None
    timings = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    rows, aisles, styles, vehicles, empty = _park(cfg, rng)
    rotation = _level_rotation(cfg, rng)
    pieces = _static_scene(cfg, rows, aisles, styles, empty, rng)

    meshes, labels, classes, refl = [], [], [], []
    for mesh, cname in pieces:
        meshes.append(mesh.transformed(rotation, np.zeros(3)))
        labels.append(np.full(mesh.n_triangles, BACKGROUND, np.int32))
        classes.append(np.full(mesh.n_triangles, CLASSES[cname], np.uint8))
        refl.append(np.full(mesh.n_triangles, _REFLECT[cname], np.float32))
    poses = {}
    for v in vehicles:
        mesh, part = veh.vehicle_mesh(v.spec)
        r, t = vehicle_pose(v.center, v.yaw, rotation)
        poses[v.id] = (r, t)
        paint = rng.uniform(0.25, 0.85)
        centroids = mesh.vertices[mesh.triangles].mean(axis=1)
        reflectivity = np.where(part == 1, 0.06,
                                np.where(veh.glass_mask(v.spec, centroids), 0.08, paint))
        meshes.append(mesh.transformed(r, t))
        labels.append(np.full(mesh.n_triangles, v.id, np.int32))
        classes.append(np.full(mesh.n_triangles, CLASSES["vehicle"], np.uint8))
        refl.append(reflectivity.astype(np.float32))
    scene = LabelledScene(concat(meshes), np.concatenate(labels), np.concatenate(classes),
                          np.concatenate(refl))
    timings["build"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    origins, times = _trajectory(cfg, aisles, rotation, rng)
    per_pose = int(math.ceil(cfg.points / len(origins)))
    ray_o = np.repeat(origins, per_pose, axis=0)
    ray_t = np.repeat(times, per_pose) + np.tile(np.arange(per_pose) / per_pose * 0.1, len(origins))
    dirs = sphere_directions(len(ray_o), rng) @ rotation.T
    ret = cast(scene, scene.raycaster(), ray_o, dirs, ray_t, rng,
               max_range=cfg.max_range, range_noise=cfg.noise)
    timings["scan"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    xyz, label, cls, intensity, gps = _add_outliers(cfg, ret, rotation, rng)
    order = np.argsort(gps, kind="stable")
    xyz, label, cls, intensity, gps = xyz[order], label[order], cls[order], intensity[order], gps[order]
    cloud = PointCloud(
        xyz, origin=np.asarray(cfg.offset, dtype=np.float64),
        attributes={"intensity": intensity, "gps_time": gps},
        meta={"format": "synthetic"},
    )
    timings["outliers"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    surfaces = {}
    for v in vehicles:
        r, t = poses[v.id]
        surfaces[v.id] = outer_surface(v.spec, cfg.surface_density, rng) @ r.T + t
    seen = _seen_fraction(xyz, label, surfaces)
    records = [_vehicle_record(v, poses[v.id], rotation, int(np.count_nonzero(label == v.id)),
                               seen.get(v.id, 0.0)) for v in vehicles]
    timings["truth"] = time.perf_counter() - t0
    up = rotation @ np.array([0.0, 0.0, 1.0])
    planes = {"ground": {"normal": up.tolist(), "d": 0.0}}
    if cfg.ceiling:
        planes["ceiling"] = {"normal": up.tolist(), "d": float(cfg.ceiling_height)}
    return GarageScan(cloud, label, cls, records, surfaces, planes, cfg, timings)


def _trajectory(cfg: GarageConfig, aisles, rotation, rng):
    """Scan poses (scene coordinates) walking each aisle, and their times (s)."""
    width, _ = cfg.size
    xs = np.arange(1.0, width - 1.0, cfg.pose_spacing)
    origins, times, t = [], [], 0.0
    speed = 1.2  # walking pace, m/s
    for k, yc in enumerate(aisles):
        x = xs if k % 2 == 0 else xs[::-1]
        phase = rng.uniform(0, 2 * np.pi)
        y = yc + 0.25 * np.sin(2 * np.pi * x / 9.0 + phase)
        z = np.full_like(x, cfg.sensor_height)
        origins.append(np.stack([x, y, z], 1))
        times.append(t + np.arange(len(x)) * cfg.pose_spacing / speed)
        t = times[-1][-1] + 20.0
    origins = np.concatenate(origins) @ rotation.T
    return origins, np.concatenate(times) + 1.0e5  # GPS week seconds-like offset


def _add_outliers(cfg, ret, rotation, rng):
    n = len(ret.xyz)
    n_out = int(round(cfg.outliers * n))
    n_uniform = n_out // 2
    n_ghost = n_out - n_uniform
    width, length = cfg.size
    top = cfg.ceiling_height if cfg.ceiling else cfg.ceiling_height + 0.6
    uni = rng.uniform([0, 0, 0], [width, length, top], (n_uniform, 3)) @ rotation.T
    pick = rng.integers(0, n, n_ghost) if n else np.zeros(0, int)
    frac = rng.uniform(0.15, 0.9, n_ghost)
    ghost = ret.sensor[pick] + (ret.xyz[pick] - ret.sensor[pick]) * frac[:, None]
    out = np.concatenate([uni, ghost])
    t_out = np.concatenate([rng.uniform(ret.gps_time.min(), ret.gps_time.max(), n_uniform),
                            ret.gps_time[pick]]) if n else np.zeros(n_out)
    i_out = rng.integers(0, 4000, n_out).astype(np.uint16)
    return (np.concatenate([ret.xyz, out]),
            np.concatenate([ret.label, np.full(n_out, OUTLIER, np.int32)]),
            np.concatenate([ret.cls, np.full(n_out, CLASSES["outlier"], np.uint8)]),
            np.concatenate([ret.intensity, i_out]),
            np.concatenate([ret.gps_time, t_out]))


def _seen_fraction(xyz, label, surfaces, radius: float = 0.05) -> dict[int, float]:
    """Per vehicle: share of its true surface within ``radius`` of one of its scan points."""
    from scipy.spatial import cKDTree

    mask = label >= 0
    if not surfaces or not mask.any():
        return {vid: 0.0 for vid in surfaces}
    tree = cKDTree(xyz[mask])
    own = label[mask]
    ids = np.concatenate([np.full(len(s), vid) for vid, s in surfaces.items()])
    pts = np.concatenate(list(surfaces.values()))
    dist, idx = tree.query(pts, distance_upper_bound=radius, workers=-1)
    hit = np.isfinite(dist)
    hit[hit] = own[idx[hit]] == ids[hit]
    return {vid: float(hit[ids == vid].mean()) if np.any(ids == vid) else 0.0 for vid in surfaces}


def _vehicle_record(v: Vehicle, pose, rotation, n_points: int, seen: float) -> dict:
    r, t = pose
    s = v.spec
    center = r @ np.array([0.0, 0.0, s.height / 2]) + t
    hx, hy = s.length / 2, s.width / 2
    corners = np.array([[hx, hy, 0], [-hx, hy, 0], [-hx, -hy, 0], [hx, -hy, 0],
                        [hx, hy, s.height], [-hx, hy, s.height], [-hx, -hy, s.height],
                        [hx, -hy, s.height]]) @ r.T + t
    heading = r @ np.array([1.0, 0.0, 0.0])
    return {
        "id": v.id,
        "body_type": s.body_type,
        "length": s.length,
        "width": s.width,
        "height": s.height,
        "wheel_radius": s.wheel_radius,
        "center": center.tolist(),
        "yaw_deg": math.degrees(math.atan2(heading[1], heading[0])),
        "heading": heading.tolist(),
        "rotation": r.tolist(),
        "translation": t.tolist(),
        "box_corners": corners.tolist(),
        "row": v.row,
        "bay_style": v.style,
        "n_points": n_points,
        "seen_fraction": seen,
    }
