"""PCD (PCL's format) 0.7: ascii and binary read/write here; binary_compressed via Open3D.

Fields other than x/y/z become attributes (a field with COUNT k > 1 becomes ``name_0`` …
``name_{k-1}``); PCL's packed ``rgb``/``rgba`` float is unpacked into red/green/blue
uint8. Writing is binary with double x/y/z in world coordinates (PCL reads ``F 8``).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..cloud import PointCloud, default_origin
from ..errors import CorruptFileError
from ._common import atomic_write

_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2",
          ("I", 4): "i4", ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2",
          ("U", 4): "u4", ("U", 8): "u8"}
_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
         "POINTS", "DATA")


def read_pcd(path: Path) -> PointCloud:
    with open(path, "rb") as f:
        header, body_start = _parse_header(f, path)
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        if not (len(fields) == len(sizes) == len(types) == len(counts)):
            raise CorruptFileError("PCD FIELDS/SIZE/TYPE/COUNT lengths differ", path)
        try:
            n = int(header.get("POINTS", [None])[0] or
                    int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
        except (KeyError, ValueError):
            raise CorruptFileError("PCD header has no valid POINTS/WIDTH", path) from None
        missing = [c for c in "xyz" if c not in fields]
        if missing:
            raise CorruptFileError(f"PCD fields lack {', '.join(missing)}", path)
        try:
            dtype = np.dtype([
                (name, _TYPES[(t, s)], (c,)) if c > 1 else (name, _TYPES[(t, s)])
                for name, s, t, c in zip(fields, sizes, types, counts)
            ])
        except KeyError:
            raise CorruptFileError("PCD has an unknown TYPE/SIZE pair", path) from None
        mode = header["DATA"][0].lower()
        if mode == "ascii":
            data = _read_ascii(f, path, dtype, n)
        elif mode == "binary":
            need = n * dtype.itemsize
            buf = f.read(need)
            if len(buf) < need:
                raise CorruptFileError(
                    f"header claims {n} points but the file holds only "
                    f"{len(buf) // dtype.itemsize} (truncated?)",
                    path,
                )
            data = np.frombuffer(buf, dtype=dtype, count=n)
        elif mode == "binary_compressed":
            return _read_compressed(path)
        else:
            raise CorruptFileError(f"unknown PCD DATA mode {mode!r}", path)
    world = np.stack([data[c].astype(np.float64) for c in "xyz"], axis=1)
    attributes: dict[str, np.ndarray] = {}
    for name in fields:
        if name in ("x", "y", "z"):
            continue
        col = np.ascontiguousarray(data[name])
        if name in ("rgb", "rgba") and col.ndim == 1 and col.dtype.itemsize == 4:
            packed = col.view(np.uint32)
            attributes["red"] = ((packed >> 16) & 255).astype(np.uint8)
            attributes["green"] = ((packed >> 8) & 255).astype(np.uint8)
            attributes["blue"] = (packed & 255).astype(np.uint8)
        elif col.ndim == 2:
            for i in range(col.shape[1]):
                attributes[f"{name}_{i}"] = col[:, i].copy()
        else:
            attributes[name] = col.copy()
    finite = np.isfinite(world).all(axis=1)
    return PointCloud.from_world(
        world, origin=default_origin(world[finite]), attributes=attributes,
        meta={"format": "pcd"},
    )


def _parse_header(f, path: Path):
    header: dict[str, list[str]] = {}
    for _ in range(64):
        line = f.readline()
        if not line:
            break
        text = line.decode("ascii", "replace").strip()
        if not text or text.startswith("#"):
            continue
        words = text.split()
        if words[0] not in _KEYS:
            raise CorruptFileError(
                f"not a PCD file (unexpected header line {text[:40]!r})", path
            )
        header[words[0]] = words[1:]
        if words[0] == "DATA":
            return header, f.tell()
    raise CorruptFileError("not a PCD file (no FIELDS … DATA header)", path)


def _read_ascii(f, path, dtype, n):
    flat = [(name, dtype[name].base, int(np.prod(dtype[name].shape or (1,))))
            for name in dtype.names]
    ncol = sum(c for _, _, c in flat)
    try:
        table = np.loadtxt(io.StringIO(f.read().decode("ascii", "replace")),
                           dtype=np.float64, max_rows=n, ndmin=2, usecols=range(ncol))
    except ValueError as exc:
        raise CorruptFileError(f"bad PCD ascii data ({exc})", path) from None
    if len(table) < n:
        raise CorruptFileError(
            f"header claims {n} points but the file holds only {len(table)} (truncated?)",
            path,
        )
    out = np.empty(n, dtype=dtype)
    col = 0
    for name, base, count in flat:
        block = table[:, col : col + count]
        if name in ("rgb", "rgba") and base.itemsize == 4 and count == 1:
            # PCL's ascii writer prints packed colour as the uint32 integer (pcd_io.cpp,
            # writeASCII); older files print the float. Integers are re-packed bit-exact.
            v = block[:, 0]
            if np.all((v == np.round(v)) & (v >= 0) & (v < 2**32)):
                out[name] = v.astype(np.uint32).view(base)
            else:
                out[name] = v.astype(base)
        else:
            out[name] = block.reshape(out[name].shape).astype(base)
        col += count
    return out


def _read_compressed(path: Path) -> PointCloud:
    import open3d as o3d  # LZF-compressed PCD: decode with Open3D's reader

    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        raise CorruptFileError("cannot decode binary_compressed PCD", path)
    world = pcd.point.positions.numpy().astype(np.float64)
    attributes = {}
    for key in pcd.point:
        if key == "positions":
            continue
        values = pcd.point[key].numpy()
        if values.ndim == 2 and values.shape[1] == 1:
            attributes[key] = values[:, 0].copy()
        elif key == "colors" and values.ndim == 2:
            scale = 255.0 if values.dtype.kind == "f" else 1.0
            for i, c in enumerate(("red", "green", "blue")):
                attributes[c] = np.clip(values[:, i] * scale, 0, 255).astype(np.uint8)
        elif values.ndim == 2:
            for i in range(values.shape[1]):
                attributes[f"{key}_{i}"] = values[:, i].copy()
    return PointCloud.from_world(world, attributes=attributes, meta={"format": "pcd"})


def write_pcd(path: Path, cloud: PointCloud) -> None:
    """Binary PCD 0.7 with double world x/y/z and every attribute as its own field."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    for name, values in cloud.attributes.items():
        dt = np.dtype(np.uint8) if values.dtype == np.bool_ else values.dtype
        fields.append((name, "<" + dt.str[1:], values.shape[1:]))
    data = np.empty(len(cloud), dtype=fields)
    world = cloud.world
    for i, c in enumerate("xyz"):
        data[c] = world[:, i]
    for name, values in cloud.attributes.items():
        data[name] = values
    kinds = {"f": "F", "i": "I", "u": "U"}
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format (written by zvec)",
        "VERSION 0.7",
        "FIELDS " + " ".join(f[0] for f in fields),
        "SIZE " + " ".join(str(np.dtype(f[1]).itemsize) for f in fields),
        "TYPE " + " ".join(kinds[np.dtype(f[1]).kind] for f in fields),
        "COUNT " + " ".join(str(f[2][0]) if len(f) > 2 and f[2] else "1" for f in fields),
        f"WIDTH {len(cloud)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(cloud)}",
        "DATA binary",
    ]) + "\n"
    with atomic_write(path) as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())
