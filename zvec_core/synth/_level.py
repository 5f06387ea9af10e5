"""Garage levels of the second generator: other layouts, scanners and clutter than
``_garage.py``, with the vehicles of :mod:`._fleet`.

What makes them hard, each a setting: a scanner 1.2–2.2 m high carried on a backpack or a
trolley (pose jitter: low scanners never see a tall vehicle's roof, which leaves rings and
C-shapes in the BEV), vehicles 0.15–0.4 m from one another and from walls and pillars or
with their noses touching the wall, vehicles longer than their bays, kerbs and wheel stops,
things in the band that are not vehicles (motorcycles, bicycles, trolleys, people,
pallets, stacked tyres, scooters), density down to a fifth of the default, range noise up
to 3 cm, and ghost returns behind glass. The result is a :class:`~._garage.GarageScan`, so
everything that scores the first generator's scenes scores these.
"""

from __future__ import annotations

import math
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..cloud import PointCloud
from . import _fleet as fleet
from ._garage import GarageScan, _seen_fraction
from ._mesh import box, concat, quad, rot_z
from ._scanner import BACKGROUND, CLASSES, OUTLIER, LabelledScene, cast, sphere_directions

#: class codes of this generator: the first generator's, then the new kinds
LEVEL_CLASSES = {**CLASSES, "kerb": 8, "wheel_stop": 9, "ghost": 10,
                 **{k: 11 + i for i, k in enumerate(fleet.NEGATIVES)}}
_REFLECT = {"floor": 0.30, "ceiling": 0.45, "wall": 0.55, "pillar": 0.5, "kerb": 0.6,
            "wheel_stop": 0.7, **{k: 0.4 for k in fleet.NEGATIVES}}


class LevelConfig(BaseModel):
    """One level of the second generator (all lengths in metres)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = 0
    layout: str = Field("two_rows", description="two_rows (against both walls) or four_rows (and a double row in the middle)")
    bays: int = Field(8, ge=1, le=40, description="bays per row")
    fill: float = Field(0.8, ge=0, le=1, description="share of bays holding a vehicle")
    negatives: int = Field(4, ge=0, description="non-vehicles standing in empty bays or by the walls")
    families: tuple[str, ...] = tuple(fleet.FAMILIES)
    size_scale: tuple[float, float] = Field((0.0, 1.0), description="part of each family's size range drawn from")
    extras_rate: float = Field(0.35, ge=0, le=1)
    side_gap: tuple[float, float] = Field((0.15, 0.4), description="gap between neighbours and to pillars")
    wall_gap: tuple[float, float] = Field((0.0, 0.4), description="nose (or tail) to wall; 0 touches")
    bay_depth: float = Field(5.0, gt=0, description="nominal bay depth: longer vehicles stick out")
    aisle: float = Field(6.0, gt=2)
    pillar_every: int = Field(3, ge=0, description="a pillar between every n bays (0: none)")
    kerbs: bool = True
    wheel_stops: float = Field(0.3, ge=0, le=1, description="share of bays with a wheel stop")
    ceiling_height: float = Field(2.8, gt=2.0)
    scanner_height: tuple[float, float] = Field((1.6, 2.2), description="range the scanner height is drawn from")
    pose_jitter_deg: float = Field(3.0, ge=0, description="roll/pitch jitter of the carried scanner")
    pose_spacing: float = Field(1.0, gt=0)
    points: int = Field(1_500_000, ge=1000, description="rays cast (density)")
    noise: float = Field(0.01, ge=0, description="range noise σ")
    ghost_rate: float = Field(0.15, ge=0, le=1, description="share of glass returns that come from behind the glass")
    max_range: float = 40.0
    surface_density: float = 600.0
    offset: tuple[float, float, float] = (512000.0, 5403000.0, 80.0)


def make_level(config: LevelConfig | None = None, **overrides) -> GarageScan:
    """Synthesise one level; returns a :class:`GarageScan` (records carry ``family``,
    ``extras`` and ``roof_seen``; ``cls`` uses :data:`LEVEL_CLASSES`)."""
    cfg = config or LevelConfig()
    if overrides:
        cfg = LevelConfig(**{**cfg.model_dump(), **overrides})
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    rows = _rows(cfg)
    width = 2.0 + cfg.bays * 3.2
    depth = rows[-1]["wall_y"] if rows else 12.0
    pieces: list[tuple] = []  # (mesh, class, label, reflectivity array or None)
    floor = quad([(0, 0, 0), (width, 0, 0), (width, depth, 0), (0, depth, 0)])
    ceiling = quad([(0, 0, cfg.ceiling_height), (0, depth, cfg.ceiling_height),
                    (width, depth, cfg.ceiling_height), (width, 0, cfg.ceiling_height)])
    walls = [box((width / 2, -0.1, 1.6), (width, 0.2, 3.2)), box((width / 2, depth + 0.1, 1.6), (width, 0.2, 3.2)),
             box((-0.1, depth / 2, 1.6), (0.2, depth, 3.2)), box((width + 0.1, depth / 2, 1.6), (0.2, depth, 3.2))]
    pieces += [(floor, "floor"), (ceiling, "ceiling"), (concat(walls), "wall")]
    vehicles, specs, poses, negs = [], {}, {}, []
    kinds = [str(k) for k in rng.permutation(fleet.NEGATIVES)]  # every kind before a repeat
    vid = 0
    for row in rows:
        x = 1.0
        for b in range(cfg.bays):
            kind = "vehicle" if rng.random() < cfg.fill else "empty"
            spec = fleet.random_fleet_spec(rng, str(rng.choice(cfg.families)), scale=cfg.size_scale,
                                           extras_rate=cfg.extras_rate)
            gap = rng.uniform(*cfg.side_gap)
            pitch = spec.width + gap
            if cfg.pillar_every and b % cfg.pillar_every == cfg.pillar_every - 1:
                px = x + pitch + 0.2
                py = row["wall_y"] + row["sign"] * -(cfg.bay_depth - 0.3)
                pieces.append((box((px, py, cfg.ceiling_height / 2), (0.4, 0.4, cfg.ceiling_height)), "pillar"))
                pitch += 0.4 + rng.uniform(*cfg.side_gap)
            cx = x + (spec.width + gap) / 2
            to_wall = rng.uniform(*cfg.wall_gap)
            if kind == "vehicle":
                nose_in = rng.random() < 0.7
                yaw = (math.pi / 2 if row["sign"] > 0 else -math.pi / 2) + (0 if nose_in else math.pi)
                cy = row["wall_y"] - row["sign"] * (to_wall + spec.length / 2)
                vehicles.append({"id": vid, "center": (cx, cy), "yaw": yaw, "row": row["name"]})
                specs[vid] = spec
                vid += 1
            elif len(negs) < cfg.negatives:
                nk = kinds[len(negs) % len(kinds)]
                cy = row["wall_y"] - row["sign"] * rng.uniform(0.8, 3.5)
                negs.append((nk, (cx + rng.uniform(-0.3, 0.3), cy), rng.uniform(0, 2 * math.pi)))
            if cfg.wheel_stops and rng.random() < cfg.wheel_stops:
                sy = row["wall_y"] - row["sign"] * 0.9
                pieces.append((box((cx, sy, 0.05), (1.6, 0.15, 0.10)), "wheel_stop"))
            x += pitch
        if cfg.kerbs and row["against_wall"]:
            pieces.append((box((width / 2, row["wall_y"] - row["sign"] * 0.15, 0.06), (width, 0.3, 0.12)), "kerb"))
        if not row["against_wall"]:  # the middle double row has a low wall between its halves
            pieces.append((box((width / 2, row["wall_y"], 0.5), (width - 2, 0.15, 1.0)), "wall"))

    while len(negs) < cfg.negatives:  # the rest stand by the end walls, beside the aisles
        nk = kinds[len(negs) % len(kinds)]
        nx = rng.uniform(0.5, 0.9) if rng.random() < 0.5 else width - rng.uniform(0.5, 0.9)
        negs.append((nk, (nx, rng.uniform(0.8, depth - 0.8)), rng.uniform(0, 2 * math.pi)))

    meshes, labels, classes, refl = [], [], [], []
    for mesh, cname in pieces:
        meshes.append(mesh)
        labels.append(np.full(mesh.n_triangles, BACKGROUND, np.int32))
        classes.append(np.full(mesh.n_triangles, LEVEL_CLASSES[cname], np.uint8))
        refl.append(np.full(mesh.n_triangles, _REFLECT[cname], np.float32))
    for nk, (nx, ny), yaw in negs:
        mesh = fleet.negative_mesh(nk, rng).transformed(rot_z(yaw), np.array([nx, ny, 0.0]))
        meshes.append(mesh)
        labels.append(np.full(mesh.n_triangles, BACKGROUND, np.int32))
        classes.append(np.full(mesh.n_triangles, LEVEL_CLASSES[nk], np.uint8))
        refl.append(np.full(mesh.n_triangles, _REFLECT[nk], np.float32))
    glass_tri = []
    for v in vehicles:
        spec = specs[v["id"]]
        r, t = rot_z(v["yaw"]), np.array([*v["center"], 0.0])
        poses[v["id"]] = (r, t)
        paint = rng.uniform(0.2, 0.85)
        for mesh, part in fleet.parts(spec, rng):
            cen = mesh.vertices[mesh.triangles].mean(axis=1)
            glass = fleet.is_glass(spec, cen) if part == "body" else np.zeros(mesh.n_triangles, bool)
            dark = part in ("tyre", "spare_wheel", "tow_bar")
            meshes.append(mesh.transformed(r, t))
            labels.append(np.full(mesh.n_triangles, v["id"], np.int32))
            classes.append(np.full(mesh.n_triangles, CLASSES["vehicle"], np.uint8))
            refl.append(np.where(glass, 0.08, 0.06 if dark else paint).astype(np.float32))
            glass_tri.append(glass)
    n_static = sum(m.n_triangles for m in meshes[: len(meshes) - len(glass_tri)])
    scene = LabelledScene(concat(meshes), np.concatenate(labels), np.concatenate(classes),
                          np.concatenate(refl))
    is_glass = np.concatenate([np.zeros(n_static, bool)] + glass_tri)
    timings = {"build": time.perf_counter() - t0}

    t0 = time.perf_counter()
    origins, times, tilts = _trajectory(cfg, rows, width, rng)
    per_pose = int(math.ceil(cfg.points / len(origins)))
    ray_o = np.repeat(origins, per_pose, axis=0)
    ray_t = np.repeat(times, per_pose) + np.tile(np.arange(per_pose) / per_pose * 0.1, len(origins))
    dirs = sphere_directions(len(ray_o), rng)
    dirs = np.einsum("nij,nj->ni", np.repeat(tilts, per_pose, axis=0), dirs)
    raycaster = scene.raycaster()
    ret = cast(scene, raycaster, ray_o, dirs, ray_t, rng, max_range=cfg.max_range,
               range_noise=cfg.noise)
    # ghosts: a share of the returns off glass come from behind it (the cabin, the far side)
    import open3d as o3d

    hit = raycaster.cast_rays(o3d.core.Tensor(np.concatenate(
        [ret.sensor, (ret.xyz - ret.sensor) / np.maximum(np.linalg.norm(ret.xyz - ret.sensor, axis=1,
                                                                       keepdims=True), 1e-9)], 1).astype(np.float32)))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    on_glass = (prim >= 0) & (prim < len(is_glass))
    on_glass[on_glass] = is_glass[prim[on_glass]]
    ghost = on_glass & (rng.random(len(prim)) < cfg.ghost_rate)
    ray = ret.xyz[ghost] - ret.sensor[ghost]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    ret.xyz[ghost] += ray * rng.uniform(0.05, 1.2, (int(ghost.sum()), 1))
    ret.label[ghost] = OUTLIER
    ret.cls[ghost] = LEVEL_CLASSES["ghost"]
    timings["scan"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    order = np.argsort(ret.gps_time, kind="stable")
    xyz, label, cls = ret.xyz[order], ret.label[order], ret.cls[order]
    cloud = PointCloud(xyz, origin=np.asarray(cfg.offset, dtype=np.float64),
                       attributes={"intensity": ret.intensity[order], "gps_time": ret.gps_time[order]},
                       meta={"format": "synthetic"})
    surfaces = {}
    for v in vehicles:
        r, t = poses[v["id"]]
        surfaces[v["id"]] = fleet.outer_surface(specs[v["id"]], cfg.surface_density, rng) @ r.T + t
    seen = _seen_fraction(xyz, label, surfaces)
    roof = _seen_fraction(xyz, label, {k: s[s[:, 2] > 0.9 * specs[k].height] for k, s in surfaces.items()})
    records = [_record(v, specs[v["id"]], poses[v["id"]], int(np.count_nonzero(label == v["id"])),
                       seen.get(v["id"], 0.0), roof.get(v["id"], 0.0)) for v in vehicles]
    timings["truth"] = time.perf_counter() - t0
    planes = {"ground": {"normal": [0.0, 0.0, 1.0], "d": 0.0},
              "ceiling": {"normal": [0.0, 0.0, 1.0], "d": float(cfg.ceiling_height)}}
    return GarageScan(cloud, label, cls, records, surfaces, planes, cfg, timings)


def _rows(cfg: LevelConfig) -> list[dict]:
    """Rows of bays: ``wall_y`` is the line the vehicles' ends face, ``sign`` +1 when that
    line is on the +y side of the row."""
    d, a = cfg.bay_depth, cfg.aisle
    rows = [{"name": "south", "wall_y": 0.0, "sign": -1, "against_wall": True}]
    y = d + a
    if cfg.layout == "four_rows":
        rows += [{"name": "mid-south", "wall_y": y + d, "sign": 1, "against_wall": False},
                 {"name": "mid-north", "wall_y": y + d, "sign": -1, "against_wall": False}]
        y += 2 * d + a
    rows.append({"name": "north", "wall_y": y + d, "sign": 1, "against_wall": True})
    return rows


def _trajectory(cfg: LevelConfig, rows, width: float, rng: np.random.Generator):
    """Poses along each aisle (with lateral sway and the carrier's roll/pitch), times, and
    the rotation of each pose's ray set."""
    aisles = []
    for lo, hi in zip(rows[:-1], rows[1:]):
        if lo["sign"] < 0 and hi["sign"] > 0:  # an aisle between two rows facing away
            aisles.append((lo["wall_y"] + cfg.bay_depth + hi["wall_y"] - cfg.bay_depth) / 2)
    xs = np.arange(1.0, width - 1.0, cfg.pose_spacing)
    h = rng.uniform(*cfg.scanner_height)
    origins, times, tilts, t = [], [], [], 0.0
    for k, yc in enumerate(aisles):
        x = xs if k % 2 == 0 else xs[::-1]
        y = yc + 0.35 * np.sin(2 * np.pi * x / 7.0 + rng.uniform(0, 2 * np.pi))
        z = h + rng.normal(0, 0.02, len(x))
        origins.append(np.stack([x, y, z], 1))
        times.append(t + np.arange(len(x)) * cfg.pose_spacing / 1.1)
        t = times[-1][-1] + 15.0
        j = np.radians(cfg.pose_jitter_deg)
        for roll, pitch in zip(rng.normal(0, j, len(x)), rng.normal(0, j, len(x))):
            cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
            rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
            ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
            tilts.append(ry @ rx)
    return np.concatenate(origins), np.concatenate(times) + 2.0e5, np.array(tilts)


def _record(v: dict, spec: fleet.FleetSpec, pose, n_points: int, seen: float, roof: float) -> dict:
    r, t = pose
    hx, hy = spec.length / 2, spec.width / 2
    corners = np.array([[hx, hy, 0], [-hx, hy, 0], [-hx, -hy, 0], [hx, -hy, 0],
                        [hx, hy, spec.height], [-hx, hy, spec.height], [-hx, -hy, spec.height],
                        [hx, -hy, spec.height]]) @ r.T + t
    heading = r @ np.array([1.0, 0.0, 0.0])
    return {"id": v["id"], "body_type": spec.family, "family": spec.family,
            "extras": list(spec.extras), "length": spec.length, "width": spec.width,
            "height": spec.height, "wheel_radius": spec.wheel_radius,
            "center": (r @ np.array([0.0, 0.0, spec.height / 2]) + t).tolist(),
            "yaw_deg": math.degrees(math.atan2(heading[1], heading[0])), "heading": heading.tolist(),
            "rotation": r.tolist(), "translation": t.tolist(), "box_corners": corners.tolist(),
            "row": v["row"], "bay_style": "perpendicular", "n_points": n_points,
            "seen_fraction": seen, "roof_seen": roof}
