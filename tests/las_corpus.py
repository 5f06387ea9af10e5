"""A corpus of small LAS/LAZ files of the kind real software and real surveys write.

Made with laspy in fixtures (nothing from ../shared): LAS 1.1–1.4, point formats 0–10,
GeoTIFF and WKT CRS records, EVLRs, array extra-bytes dimensions, an aerial-like outdoor
tile, a single plane, a scan with no vehicle, and files of a few dozen to a few thousand
points. Each entry says what an honest ``zvec run`` does with it: ``"ok"`` (exit 0, a
complete run directory, any number of vehicles), ``"refuse"`` (exit 2, one line) or
``"either"``.
"""

from __future__ import annotations

import struct
from pathlib import Path

import laspy
from laspy.vlrs.vlrlist import VLRList
import numpy as np

EPSG = 32633  # WGS 84 / UTM zone 33N
OFFSET = np.array([537000.0, 4813000.0, 110.0])

# LAS 1.4 R15 §2.5 (GeoKeyDirectoryTag record 34735): header (1, 1, 0, n) then n keys
# (id, tag location, count, value); 1024 GTModelType = 1 projected, 1025 raster type,
# 3072 ProjectedCSType = EPSG, 3076 linear units = 9001 metre, 1026 citation in the ASCII
# record, 4099 vertical units = 9001, 3077 linear-unit size as a double.
_KEYS = [(1024, 0, 1, 1), (1025, 0, 1, 1), (1026, 34737, 22, 0), (3072, 0, 1, EPSG),
         (3076, 0, 1, 9001), (3077, 34736, 1, 0), (4099, 0, 1, 9001)]
GEOKEYS = struct.pack("<4H", 1, 1, 0, len(_KEYS)) + b"".join(struct.pack("<4H", *k) for k in _KEYS)
GEODOUBLES = struct.pack("<d", 1.0)
GEOASCII = b"WGS 84 / UTM zone 33N|\0"


def wkt() -> bytes:
    import pyproj

    return pyproj.CRS.from_epsg(EPSG).to_wkt().encode() + b"\0"


def crs_vlrs(kind: str) -> list[laspy.VLR]:
    """The CRS records a surveyor's file carries: GeoTIFF keys, WKT, or both."""
    out = []
    if kind in ("geotiff", "both"):
        out += [laspy.VLR("LASF_Projection", 34735, "GeoTiff GeoKeyDirectoryTag", GEOKEYS),
                laspy.VLR("LASF_Projection", 34736, "GeoTiff GeoDoubleParamsTag", GEODOUBLES),
                laspy.VLR("LASF_Projection", 34737, "GeoTiff GeoAsciiParamsTag", GEOASCII)]
    if kind in ("wkt", "both"):
        out.append(laspy.VLR("LASF_Projection", 2112, "OGC WKT", wkt()))
    return out


def room(n: int, seed: int = 0, cars: int = 2) -> np.ndarray:
    """A 12 m × 10 m bit of garage floor with box-shaped cars and a wall (world coords)."""
    rng = np.random.default_rng(seed)
    k_floor = n * 6 // 10
    floor = np.c_[rng.uniform(0, 12, k_floor), rng.uniform(0, 10, k_floor), rng.normal(0, 0.01, k_floor)]
    parts = [floor]
    k_car = (n - k_floor) // (cars + 1)
    for i in range(cars):
        cx = 2.5 + 3.2 * i
        p = rng.uniform([-0.9, -2.3, 0.25], [0.9, 2.3, 1.5], (k_car, 3))
        face = rng.integers(0, 3, k_car)  # push each sample onto the top or a side
        p[face == 0, 2] = 1.5
        p[face == 1, 0] = np.sign(p[face == 1, 0]) * 0.9
        p[face == 2, 1] = np.sign(p[face == 2, 1]) * 2.3
        parts.append(p + [cx, 5.0, 0.0])
    k_wall = n - k_floor - cars * k_car
    parts.append(np.c_[rng.uniform(0, 12, k_wall), np.full(k_wall, 10.0), rng.uniform(0, 2.6, k_wall)])
    return np.concatenate(parts) + OFFSET


def write_las(path: Path, world: np.ndarray, *, version: str = "1.4", point_format: int = 6,
              vlrs=(), evlrs=(), extra=(), wkt_bit: bool = False, attrs=None) -> Path:
    header = laspy.LasHeader(version=version, point_format=point_format)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(world.min(axis=0))
    if extra:
        header.add_extra_dims([laspy.ExtraBytesParams(name=n, type=t) for n, t, _ in extra])
    for v in vlrs:
        header.vlrs.append(v)
    if wkt_bit:
        header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = world[:, 0], world[:, 1], world[:, 2]
    rng = np.random.default_rng(len(world))
    las.intensity = rng.integers(0, 4000, len(world)).astype(np.uint16)
    if "gps_time" in las.point_format.dimension_names:
        las.gps_time = np.linspace(1e8, 1e8 + 60, len(world))
    if "red" in las.point_format.dimension_names:
        for c in ("red", "green", "blue"):
            las[c] = rng.integers(0, 65535, len(world)).astype(np.uint16)
    for name, _, values in extra:
        las[name] = values
    for name, values in (attrs or {}).items():
        las[name] = values
    if evlrs:
        las.evlrs = VLRList(evlrs)
    las.write(str(path))
    return path


def make_corpus(folder: Path) -> list[tuple[Path, str]]:
    """Write the corpus into ``folder``; returns (path, "ok" | "refuse") pairs."""
    from zvec_core.io import write_cloud
    from zvec_core.synth import make_partial_vehicle
    from zvec_core.synth._outdoor import make_outdoor

    folder.mkdir(parents=True, exist_ok=True)
    files = []
    pts = room(3000)
    for version, fmt in (("1.1", 0), ("1.2", 1), ("1.2", 3), ("1.3", 4), ("1.3", 5),
                         ("1.4", 6), ("1.4", 7), ("1.4", 8), ("1.4", 9), ("1.4", 10)):
        name = f"v{version.replace('.', '')}_pf{fmt}.las"
        kind = "geotiff" if fmt < 6 else "wkt"
        files.append((write_las(folder / name, pts, version=version, point_format=fmt,
                                vlrs=crs_vlrs(kind), wkt_bit=kind == "wkt"), "ok"))
    # a LAZ with every CRS record, a text VLR, and EVLRs (a big one and the WKT again)
    files.append((write_las(
        folder / "crs_evlr.laz", pts, vlrs=crs_vlrs("both") + [
            laspy.VLR("ZVEC_TEST", 7, "survey notes", b"level 2, scanned 2026-12-01")],
        evlrs=[laspy.VLR("ZVEC_TEST", 1000, "big payload", bytes(range(256)) * 400),
               laspy.VLR("LASF_Projection", 2112, "OGC WKT", wkt())],
        wkt_bit=True), "ok"))
    n = len(pts)
    rng = np.random.default_rng(5)
    colours = rng.integers(0, 255, (n, 3)).astype(np.uint8)
    normals = rng.normal(size=(n, 2)).astype(np.float32)
    files.append((write_las(folder / "array_extra.las", pts, vlrs=crs_vlrs("wkt"), wkt_bit=True,
                            extra=[("Colors", "3u1", colours), ("tilt", "2f4", normals),
                                   ("range", "f8", rng.uniform(1, 30, n))]), "ok"))
    files.append((write_las(folder / "array_extra.laz", pts, version="1.2", point_format=3,
                            extra=[("Colors", "3u1", colours)]), "ok"))
    # a single plane; a scan with no vehicle (floor and walls); few points
    plane = np.c_[rng.uniform(0, 20, 4000), rng.uniform(0, 20, 4000), rng.normal(0, 0.01, 4000)] + OFFSET
    files.append((write_las(folder / "plane.las", plane), "ok"))
    files.append((write_las(folder / "no_vehicle.las", room(4000, seed=2, cars=0)), "ok"))
    files.append((write_las(folder / "sparse_1065.las", room(1065, seed=3)), "ok"))
    files.append((write_las(folder / "tiny_300.las", room(300, seed=4)), "ok"))
    files.append((write_las(folder / "tiny_50.las", room(50, seed=4)), "refuse"))
    # one car scanned all round and nothing under it: no floor to stand on
    car = make_partial_vehicle(2, view="orbit", points=3000).points + OFFSET
    files.append((write_las(folder / "no_floor.las", car), "refuse"))
    # an aerial-like outdoor tile (no ceiling, sloped terrain, buildings, trees): it may run
    # (the terrain passes for a floor) or be refused, as long as it is one or the other
    outdoor = make_outdoor(0, size=40.0, density=12.0)
    files.append((write_cloud(folder / "outdoor.laz", outdoor), "either"))
    files.append((garage_with_crs(folder / "garage_crs.laz"), "ok"))
    return files


def garage_with_crs(path: Path) -> Path:
    """A small generated garage (4 vehicles, 150 k points) carrying a WKT CRS and an array
    extra dimension: the vehicles are completed, so generated points get array values too."""
    import pyproj

    from zvec_core.io import write_cloud
    from zvec_core.io._las import crs_doc
    from zvec_core.synth import GarageConfig, make_garage

    g = make_garage(GarageConfig(seed=4, size=(14.0, 11.0), cars=4, points=150_000,
                                 surface_density=20))
    cloud = g.cloud
    rng = np.random.default_rng(0)
    cloud.attributes["Colors"] = rng.integers(0, 255, (len(cloud), 3)).astype(np.uint8)
    cloud.meta["crs"] = crs_doc(pyproj.CRS.from_epsg(EPSG))
    return write_cloud(path, cloud)
