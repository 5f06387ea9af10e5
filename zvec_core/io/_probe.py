"""What a point-cloud file holds, from its header alone (milliseconds, no points read).

The preflight check uses it to refuse a file before any stage runs: wrong magic, a header
that the file's size contradicts, a point count too small to work with or too large to
allocate.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import CorruptFileError, EmptyCloudError, InputError


@dataclass(frozen=True)
class Probe:
    """Header facts of a point-cloud file."""

    format: str
    points: int
    detail: str = ""  # version / encoding, for the check table


def probe_las(path: Path) -> Probe:
    import laspy

    from ._las import LAS_MAGIC, claimed_points, laz_backend, read_head

    head = read_head(path, 4)
    if head != LAS_MAGIC:
        raise CorruptFileError(
            f"not a LAS/LAZ file (expected signature 'LASF', found {head!r})", path)
    try:
        with laspy.open(path, laz_backend=laz_backend() or None) as reader:
            header = reader.header
    except Exception as exc:
        raise CorruptFileError(f"cannot read the LAS header ({str(exc)[:160]})", path) from None
    claimed = claimed_points(path, header)
    kind = "laz" if header.are_points_compressed else "las"
    return Probe(kind, claimed, f"LAS {header.version}, point format {header.point_format.id}")


def probe_ply(path: Path) -> Probe:
    import numpy as np

    from ._ply import _FORMATS, _parse_header

    with open(path, "rb") as f:
        fmt, elements, _, body_start = _parse_header(f, path)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise CorruptFileError("PLY file has no 'vertex' element", path)
    if _FORMATS[fmt] is not None and not vertex.has_list:
        before = elements[: elements.index(vertex)]
        if not any(e.has_list for e in before):
            skip = sum(e.count * np.dtype([(n, "<" + t) for n, t in e.props]).itemsize
                       for e in before)
            item = np.dtype([(n, "<" + t) for n, t in vertex.props]).itemsize
            have = max(path.stat().st_size - body_start - skip, 0) // max(item, 1)
            if have < vertex.count:
                raise CorruptFileError(
                    f"header claims {vertex.count} vertices but the file holds only {have} "
                    "(truncated?)", path)
    return Probe("ply", vertex.count, fmt)


def probe_pcd(path: Path) -> Probe:
    from ._pcd import _parse_header

    with open(path, "rb") as f:
        header, _ = _parse_header(f, path)
    try:
        n = int(header.get("POINTS", [None])[0] or
                int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
    except (KeyError, ValueError, IndexError):
        raise CorruptFileError("PCD header has no valid POINTS/WIDTH", path) from None
    return Probe("pcd", n, header.get("DATA", ["?"])[0])


def probe_parquet(path: Path) -> Probe:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ._parquet import PARQUET_MAGIC, read_head

    if read_head(path, 4) != PARQUET_MAGIC:
        raise CorruptFileError("not a Parquet file (expected signature 'PAR1')", path)
    try:
        meta = pq.read_metadata(path)
    except (pa.ArrowException, OSError) as exc:
        raise CorruptFileError(f"cannot read Parquet metadata ({exc})", path) from None
    names = set(meta.schema.names)
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise CorruptFileError(f"Parquet file lacks columns {', '.join(missing)}", path)
    return Probe("parquet", int(meta.num_rows), f"{meta.num_row_groups} row groups")


_PROBES = {"las": probe_las, "laz": probe_las, "ply": probe_ply, "pcd": probe_pcd,
           "parquet": probe_parquet}

#: more points than this are refused outright (LAS 1.4 allows 2⁶⁴; memory does not)
MAX_POINTS = 2_000_000_000


def probe(path: Path, fmt: str) -> Probe:
    """Header facts of ``path`` (format ``fmt``); raises an :class:`InputError` naming the
    file for a wrong magic, a contradicting header, zero points or an absurd count."""
    p = _PROBES[fmt](path)
    if p.points == 0:
        raise EmptyCloudError("the file holds zero points", path)
    if p.points > MAX_POINTS:
        raise InputError(f"header claims {p.points:,} points, more than ZVeC reads "
                         f"({MAX_POINTS:,}): split the scan into tiles", path)
    return p
