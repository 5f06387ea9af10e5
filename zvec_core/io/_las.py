"""LAS/LAZ 1.2–1.4 through laspy + lazrs, every dimension kept.

Reading keeps every standard dimension of the point format (intensity, gps_time, rgb,
classification, return numbers, ...) and every extra-bytes dimension as attributes, and
records version, point format, scale, offset and extra-dimension types in
``cloud.meta["las"]`` so that writing the cloud back reuses them. Coordinates are turned
into local float64 from the stored integers (``X * scale + (offset - origin)``), so UTM
values keep their millimetres.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np

from ..cloud import PointCloud
from ..errors import CorruptFileError, InputError
from ._common import atomic_write, read_head

LAS_MAGIC = b"LASF"
_COORDS = ("X", "Y", "Z")
# Point formats by what they carry (ASPRS LAS 1.4 R15, Table 7 onwards); used when the
# cloud did not come from a LAS file.
_FORMAT_FOR = {(False, False): 6, (True, False): 7, (True, True): 8}


def laz_backend() -> tuple[laspy.LazBackend, ...]:
    """lazrs backends in order of preference (parallel first)."""
    return tuple(
        b
        for b in (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs)
        if b.is_available()
    )


def read_las(path: Path) -> PointCloud:
    head = read_head(path, 375)
    if head[:4] != LAS_MAGIC:
        raise CorruptFileError(
            f"not a LAS/LAZ file (expected signature 'LASF', found {head[:4]!r})", path
        )
    compressed = path.suffix.lower() == ".laz"
    try:
        with laspy.open(path, laz_backend=laz_backend() or None) as reader:
            header = reader.header
            claimed = int(header.point_count)
            compressed = compressed or header.are_points_compressed
            if not compressed:
                available = (path.stat().st_size - header.offset_to_point_data) // max(
                    header.point_format.size, 1
                )
                if available < claimed:
                    raise CorruptFileError(
                        f"header claims {claimed} points but the file holds only "
                        f"{max(available, 0)} (truncated?)",
                        path,
                    )
            points = reader.read_points(claimed)
    except InputError:
        raise
    except Exception as exc:  # laspy/lazrs raise a variety of types on damaged files
        raise CorruptFileError(f"cannot read LAS/LAZ data ({_short(exc)})", path) from None
    if len(points) < claimed:
        raise CorruptFileError(
            f"header claims {claimed} points but the file holds only {len(points)} "
            "(truncated?)",
            path,
        )
    scales = np.asarray(header.scales, dtype=np.float64)
    offsets = np.asarray(header.offsets, dtype=np.float64)
    raw = np.stack([np.asarray(points[c], dtype=np.float64) for c in _COORDS], axis=1)
    lo = raw.min(axis=0) * scales + offsets if len(raw) else offsets
    origin = np.floor(lo) if np.all(np.isfinite(lo)) else np.zeros(3)
    xyz = raw * scales + (offsets - origin)
    fmt = header.point_format
    attributes = {
        name: np.array(points[name])
        for name in fmt.dimension_names
        if name not in _COORDS
    }
    meta = {
        "format": "laz" if compressed else "las",
        "las": {
            "version": str(header.version),
            "point_format": int(fmt.id),
            "scales": scales.tolist(),
            "offsets": offsets.tolist(),
            "extra_dims": {
                name: np.dtype(attributes[name].dtype).str
                for name in fmt.extra_dimension_names
            },
        },
    }
    return PointCloud(xyz, origin=origin, attributes=attributes, meta=meta)


def write_las(path: Path, cloud: PointCloud, *, compress: bool | None = None) -> None:
    """Write ``cloud`` as LAS or LAZ (``compress`` defaults to the ``.laz`` extension).

    Reuses the scale/offset/point format of ``cloud.meta["las"]`` when present; otherwise
    LAS 1.4 with 1 mm scale, offset at the cloud's origin, and the smallest point format
    of 6/7/8 that holds its colours. Attributes that the point format lacks become extra
    dimensions with their own dtype.
    """
    if compress is None:
        compress = path.suffix.lower() == ".laz"
    info = cloud.meta.get("las") or {}
    attrs = cloud.attributes
    if info:
        point_format = int(info["point_format"])
        version = info.get("version", "1.4")
        scales = np.asarray(info["scales"], dtype=np.float64)
        offsets = np.asarray(info["offsets"], dtype=np.float64)
    else:
        has_rgb = all(c in attrs for c in ("red", "green", "blue"))
        point_format = _FORMAT_FOR[(has_rgb, has_rgb and "nir" in attrs)]
        version = "1.4"
        scales = np.full(3, 0.001)
        offsets = np.asarray(cloud.origin, dtype=np.float64).copy()
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = scales
    header.offsets = offsets
    standard = set(header.point_format.dimension_names)
    extra = [n for n in attrs if n not in standard]
    if extra:
        header.add_extra_dims(
            [laspy.ExtraBytesParams(name=n, type=_las_extra_type(attrs[n])) for n in extra]
        )
    ints = np.rint((cloud.xyz + (cloud.origin - offsets)) / scales)
    limit = np.iinfo(np.int32)
    if len(ints) and (ints.min() < limit.min or ints.max() > limit.max):
        raise InputError(
            "coordinates do not fit LAS int32 storage with scale "
            f"{scales.tolist()} and offset {offsets.tolist()}",
            path,
        )
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(
        len(cloud), header=header
    )
    las.X, las.Y, las.Z = (ints[:, i].astype(np.int32) for i in range(3))
    for name, values in attrs.items():
        las[name] = _fit_dimension(las, name, values)
    with atomic_write(path) as f:
        las.write(f, do_compress=compress, laz_backend=laz_backend() or None)


def _las_extra_type(values: np.ndarray) -> np.dtype:
    dtype = np.asarray(values).dtype
    if dtype == np.bool_:
        return np.dtype(np.uint8)
    return dtype


def _fit_dimension(las: laspy.LasData, name: str, values: np.ndarray) -> np.ndarray:
    """Cast ``values`` to the dimension's dtype; clip to its range (bit fields too)."""
    dim = las.point_format.dimension_by_name(name)
    target = np.dtype(dim.dtype) if dim.dtype is not None else np.asarray(values).dtype
    values = np.asarray(values)
    if values.dtype == target:
        out = values
    elif np.issubdtype(target, np.integer):
        lo, hi = np.iinfo(target).min, np.iinfo(target).max
        if dim.num_bits < 8 * target.itemsize:
            lo, hi = 0, (1 << dim.num_bits) - 1
        finite = np.nan_to_num(values.astype(np.float64), nan=0.0)
        out = np.clip(np.rint(finite), lo, hi).astype(target)
    else:
        out = values.astype(target)
    if np.issubdtype(target, np.integer) and dim.num_bits < 8 * target.itemsize:
        out = np.clip(out, 0, (1 << dim.num_bits) - 1).astype(target)
    return out


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:200]
