"""PLY (ascii, binary little/big endian), vertex element, any scalar properties.

Reading keeps every scalar vertex property other than x/y/z as an attribute with its
declared type; x/y/z may be float or double. Other elements (faces, ...) are skipped when
they come after the vertices; before the vertices only scalar-only elements can be
skipped. Writing is binary little-endian with **double** x/y/z in world coordinates (the
run-directory contract; CloudCompare and PDAL read it) and the attributes after them.
ZVeC writes its LAS metadata into a ``comment zvec {...}`` header line so that a cloud that
went LAS → PLY → LAS keeps its scale, offset, VLRs and CRS (EVLRs, which may be large, are
left out), and the CRS as ``comment crs_wkt <WKT>`` for other programs. An (N, k) attribute
is written as k properties ``name_0`` … ``name_{k-1}`` and read back as one when the zvec
comment names it.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..cloud import PointCloud, default_origin
from ..errors import CorruptFileError
from ._common import atomic_write

# PLY type names (both the original and the sized spellings) to numpy.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NUMPY_TO_PLY = {
    "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
    "i4": "int", "u4": "uint", "f4": "float", "f8": "double",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER = 1 << 20


class _Element:
    def __init__(self, name: str, count: int):
        self.name = name
        self.count = count
        self.props: list[tuple[str, str]] = []  # (name, numpy type code)
        self.has_list = False


def _parse_header(f, path: Path):
    magic = f.readline()
    if magic.rstrip(b"\r\n") != b"ply":
        raise CorruptFileError(
            f"not a PLY file (expected 'ply' on the first line, found {magic[:16]!r})", path
        )
    fmt, elements, comments, read = None, [], [], len(magic)
    while True:
        line = f.readline()
        read += len(line)
        if not line:
            raise CorruptFileError("PLY header has no 'end_header' line", path)
        if read > _MAX_HEADER:
            raise CorruptFileError("PLY header longer than 1 MiB (not a PLY file?)", path)
        shown = line.decode("ascii", "replace").strip()  # for messages: the line as text
        words = shown.split()
        if not words:
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "format":
            if len(words) < 2 or words[1] not in _FORMATS:
                raise CorruptFileError(f"unknown PLY format line {shown!r}", path)
            fmt = words[1]
        elif key == "element":
            try:
                elements.append(_Element(words[1], int(words[2])))
            except (IndexError, ValueError):
                raise CorruptFileError(f"bad PLY element line {shown!r}", path) from None
            if elements[-1].count < 0:
                raise CorruptFileError(f"negative element count in {shown!r}", path)
        elif key == "property":
            if not elements:
                raise CorruptFileError("PLY property before any element", path)
            if len(words) >= 2 and words[1] == "list":
                elements[-1].has_list = True
                elements[-1].props.append((words[-1], "list"))
                continue
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise CorruptFileError(f"bad PLY property line {shown!r}", path)
            elements[-1].props.append((words[2], _PLY_TYPES[words[1]]))
        elif key in ("comment", "obj_info"):
            comments.append(line.decode("utf-8", "replace").rstrip("\r\n")[len(key) + 1 :])
    if fmt is None:
        raise CorruptFileError("PLY header has no 'format' line", path)
    return fmt, elements, comments, f.tell()


def read_ply(path: Path) -> PointCloud:
    with open(path, "rb") as f:
        fmt, elements, comments, body_start = _parse_header(f, path)
        vertex = next((e for e in elements if e.name == "vertex"), None)
        if vertex is None:
            raise CorruptFileError("PLY file has no 'vertex' element", path)
        names = [p[0] for p in vertex.props]
        missing = [c for c in "xyz" if c not in names]
        if missing:
            raise CorruptFileError(f"PLY vertex element lacks {', '.join(missing)}", path)
        if vertex.has_list:
            raise CorruptFileError("PLY vertex element has list properties (unsupported)", path)
        before = elements[: elements.index(vertex)]
        if _FORMATS[fmt] is None:
            data = _read_ascii_vertices(f, path, before, vertex)
        else:
            data = _read_binary_vertices(f, path, fmt, before, vertex, body_start)
    world = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
    meta = {"format": "ply", "ply": {"binary": _FORMATS[fmt] is not None}}
    for comment in comments:
        if comment.startswith("zvec "):
            try:
                meta.update(json.loads(comment[5:]))
            except json.JSONDecodeError:
                pass
        elif comment.startswith("crs_wkt ") and "crs" not in meta:
            meta["crs"] = {"wkt": comment[8:].strip(), "name": None, "epsg": None}
    arrays = meta.pop("arrays", None) or {}
    attributes = {n: np.array(data[n]) for n in names if n not in ("x", "y", "z")}
    for name, k in arrays.items():
        parts = [f"{name}_{i}" for i in range(int(k))]
        if all(p in attributes for p in parts):
            attributes[name] = np.stack([attributes.pop(p) for p in parts], axis=1)
    return PointCloud.from_world(
        world, origin=default_origin(world[np.isfinite(world).all(axis=1)]),
        attributes=attributes, meta=meta,
    )


def _read_binary_vertices(f, path, fmt, before, vertex, body_start):
    endian = _FORMATS[fmt]
    skip = 0
    for e in before:
        if e.has_list:
            raise CorruptFileError(
                f"PLY element {e.name!r} with list properties precedes the vertices "
                "(unsupported)",
                path,
            )
        skip += e.count * np.dtype([(n, endian + t) for n, t in e.props]).itemsize
    dtype = np.dtype([(n, endian + t) for n, t in vertex.props])
    need = skip + vertex.count * dtype.itemsize
    size = path.stat().st_size - body_start
    if size < need:
        have = max(size - skip, 0) // dtype.itemsize
        raise CorruptFileError(
            f"header claims {vertex.count} vertices but the file holds only {have} "
            "(truncated?)",
            path,
        )
    f.seek(body_start + skip)
    buf = f.read(vertex.count * dtype.itemsize)
    data = np.frombuffer(buf, dtype=dtype, count=vertex.count)
    return {n: data[n].astype(data[n].dtype.newbyteorder("=")) for n in dtype.names}


def _read_ascii_vertices(f, path, before, vertex):
    for e in before:
        for _ in range(e.count):
            if not f.readline():
                raise CorruptFileError(f"PLY body ends inside element {e.name!r}", path)
    text = f.read().decode("ascii", "replace")
    ncol = len(vertex.props)
    if vertex.count == 0:
        return {n: np.empty(0, dtype=t) for n, t in vertex.props}
    try:
        table = np.loadtxt(
            io.StringIO(text), dtype=np.float64, max_rows=vertex.count, ndmin=2,
            usecols=range(ncol),
        )
    except ValueError as exc:
        raise CorruptFileError(f"bad PLY ascii vertex data ({exc})", path) from None
    if len(table) < vertex.count:
        raise CorruptFileError(
            f"header claims {vertex.count} vertices but the file holds only {len(table)} "
            "(truncated?)",
            path,
        )
    return {n: table[:, i].astype(t) for i, (n, t) in enumerate(vertex.props)}


def write_ply(path: Path, cloud: PointCloud, *, ascii: bool = False) -> None:
    """Binary little-endian PLY (or ascii) with double world x/y/z and all attributes."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    columns = []
    arrays = {}
    for name, values in cloud.attributes.items():
        code = _ply_code(values.dtype)
        if values.ndim == 2:
            arrays[name] = values.shape[1]
            for i in range(values.shape[1]):
                fields.append((f"{name}_{i}", "<" + code))
                columns.append((f"{name}_{i}", values[:, i], code))
        else:
            fields.append((name, "<" + code))
            columns.append((name, values, code))
    data = np.empty(len(cloud), dtype=fields)
    world = cloud.world
    data["x"], data["y"], data["z"] = world[:, 0], world[:, 1], world[:, 2]
    for name, values, code in columns:
        data[name] = values.astype(code)
    lines = ["ply", f"format {'ascii' if ascii else 'binary_little_endian'} 1.0"]
    keep = {k: cloud.meta[k] for k in ("las", "crs") if k in cloud.meta}
    if "las" in keep:
        keep["las"] = {k: v for k, v in keep["las"].items() if k != "evlrs"}
    if arrays:
        keep["arrays"] = arrays
    if keep:
        lines.append("comment zvec " + json.dumps(keep, separators=(",", ":")))
    if cloud.meta.get("crs"):
        lines.append("comment crs_wkt " + " ".join(cloud.meta["crs"]["wkt"].split()))
    lines.append(f"element vertex {len(cloud)}")
    lines += [f"property {_NUMPY_TO_PLY[np.dtype(t).str[1:]]} {n}" for n, t in fields]
    lines.append("end_header")
    with atomic_write(path) as f:
        f.write(("\n".join(lines) + "\n").encode("utf-8"))
        if ascii:
            fmts = ["%.17g" if np.dtype(t).kind == "f" else "%d" for _, t in fields]
            np.savetxt(f, _as_rows(data), fmt=fmts)
        else:
            f.write(data.tobytes())


def _as_rows(data: np.ndarray) -> np.ndarray:
    return np.stack([data[n].astype(np.float64) for n in data.dtype.names], axis=1)


def _ply_code(dtype: np.dtype) -> str:
    """The numpy type code a PLY property can hold for ``dtype`` (64-bit ints → double)."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return "u1"
    code = dtype.str[1:]
    if code in _NUMPY_TO_PLY:
        return code
    return "f8"
