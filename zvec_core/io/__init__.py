"""Point-cloud files: one reader and one writer entry point that dispatch on the file.

>>> cloud = read_cloud("scan.laz")          # LAS/LAZ, PLY, PCD or Parquet
>>> write_cloud("scan.parquet", cloud)      # format from the extension

Every reader returns a :class:`~zvec_core.cloud.PointCloud` (local float64 coordinates,
origin, original index, attributes) and raises a :mod:`zvec_core.errors` exception naming
the file and the problem for anything it cannot use: an unknown extension, wrong magic
bytes, a truncated body, a header that claims more points than the file holds, zero
points, NaN/inf coordinates, a file it may not read. Writers are atomic: a temporary file
beside the target is renamed over it only when complete.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..cloud import PointCloud
from ..errors import InputError, UnsupportedFormatError
from ._common import atomic_write, check_readable, validate_cloud
from ._las import crs_label, read_las, write_las
from ._parquet import cloud_to_table, read_parquet, table_to_cloud, write_parquet
from ._pcd import read_pcd, write_pcd
from ._probe import Probe, probe
from ._ply import read_ply, write_ply

__all__ = [
    "FORMATS",
    "MAX_EXTENT_M",
    "check_extent",
    "file_sha256",
    "atomic_write",
    "cloud_to_table",
    "crs_label",
    "format_of",
    "probe_file",
    "Probe",
    "read_cloud",
    "table_to_cloud",
    "write_cloud",
]

#: extension → format name
FORMATS = {
    ".las": "las",
    ".laz": "laz",
    ".ply": "ply",
    ".pcd": "pcd",
    ".parquet": "parquet",
    ".pq": "parquet",
}
_READERS = {"las": read_las, "laz": read_las, "ply": read_ply, "pcd": read_pcd,
            "parquet": read_parquet}


def format_of(path: str | os.PathLike) -> str:
    """Format name for ``path``'s extension; :class:`UnsupportedFormatError` otherwise."""
    suffix = Path(path).suffix.lower()
    try:
        return FORMATS[suffix]
    except KeyError:
        known = ", ".join(sorted(FORMATS))
        what = f"extension {suffix!r}" if suffix else "no extension"
        raise UnsupportedFormatError(
            f"unknown point-cloud format ({what}); use one of {known}", path
        ) from None


def read_cloud(path: str | os.PathLike) -> PointCloud:
    """Read any supported point-cloud file.

    Parameters
    ----------
    path : str or path-like
        ``.las``, ``.laz``, ``.ply``, ``.pcd``, ``.parquet``/``.pq``.

    Returns
    -------
    PointCloud
        ``meta["format"]`` names the format read.

    Raises
    ------
    zvec_core.errors.InputError
        Subclasses say what is wrong; the message names the file.
    """
    path = Path(path)
    fmt = format_of(path)
    check_readable(path)
    cloud = _READERS[fmt](path)
    return validate_cloud(cloud, path)


def probe_file(path: str | os.PathLike) -> Probe:
    """Format and point count of a point-cloud file from its header alone (no points read);
    the same errors as :func:`read_cloud` for what a header can show."""
    path = Path(path)
    fmt = format_of(path)
    check_readable(path)
    return probe(path, fmt)


def write_cloud(path: str | os.PathLike, cloud: PointCloud) -> Path:
    """Write ``cloud`` in the format of ``path``'s extension, atomically; returns the path.

    LAS/LAZ reuse the scale/offset/point format the cloud was read with (if any) and store
    other attributes as extra dimensions; PLY and PCD are binary with double x/y/z in world
    coordinates; Parquet keeps local coordinates, origin, index and metadata exactly.
    """
    path = Path(path)
    fmt = format_of(path)
    if fmt in ("las", "laz"):
        write_las(path, cloud, compress=fmt == "laz")
    elif fmt == "ply":
        write_ply(path, cloud)
    elif fmt == "pcd":
        write_pcd(path, cloud)
    else:
        write_parquet(path, cloud)
    return path


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's bytes, streamed."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# the widest scan a run takes: a garage level is well under 1 km across; 10 km at 5 cm is a
# 200 000-pixel-wide bird's-eye view — a scan wider is in the wrong unit or has a stray point
MAX_EXTENT_M = 10_000.0


def check_extent(cloud, path) -> None:
    """Refuse a scan wider than :data:`MAX_EXTENT_M` (an InputError naming the file) before
    any stage allocates a raster for it."""
    span = np.ptp(cloud.xyz, axis=0) if len(cloud) else np.zeros(3)
    if float(span.max()) > MAX_EXTENT_M:
        raise InputError(
            f"the points span {span[0]:.3g} × {span[1]:.3g} × {span[2]:.3g} m, wider than any "
            f"garage ({MAX_EXTENT_M:,.0f} m at most): wrong units, or stray points far away?", path)
