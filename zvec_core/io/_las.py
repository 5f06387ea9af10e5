"""LAS/LAZ 1.1–1.4 through laspy + lazrs, every dimension and every record kept.

Reading keeps every standard dimension of the point format (intensity, gps_time, rgb,
classification, return numbers, ...) and every extra-bytes dimension as attributes (an
array dimension such as ``3u1`` as an (N, 3) attribute), and records in
``cloud.meta["las"]`` what writing the cloud back needs: version, point format, scale,
offset, global encoding, extra-dimension types, and the raw bytes of every VLR and EVLR
(the CRS records above all: GeoTIFF keys 34735–34737, OGC WKT 2112). ``cloud.meta["crs"]``
holds the CRS as WKT with its name and EPSG code (parsed with pyproj) for PLY/Parquet
writers and ``zvec info``. Coordinates are turned into local float64 from the stored
integers (``X * scale + (offset - origin)``), so UTM values keep their millimetres.

Records that describe the file's own layout are not copied, since the writer makes them
anew: the LASzip VLR, the extra-bytes VLR (LASF_Spec 4), and COPC's info VLR and hierarchy
EVLR (user id ``copc``: a rewritten file is no longer COPC-ordered).
"""

from __future__ import annotations

from pathlib import Path

import base64
import struct

import laspy
import numpy as np

from ..cloud import PointCloud
from ..errors import CorruptFileError, InputError, first_line
from ._common import atomic_write, read_head
from ..progress import report

LAS_MAGIC = b"LASF"
_COORDS = ("X", "Y", "Z")
# Point formats by what they carry (ASPRS LAS 1.4 R15, Table 7 onwards); used when the
# cloud did not come from a LAS file.
_FORMAT_FOR = {(False, False): 6, (True, False): 7, (True, True): 8}
# (user id, record id or None for all) of records the writer makes anew (module docstring)
_LAYOUT_RECORDS = (("laszip encoded", 22204), ("LASF_Spec", 4), ("copc", None))
# an EVLR larger than this (waveform data, say) is not carried through the pipeline
_MAX_KEPT_RECORD = 16 << 20


def laz_backend() -> tuple[laspy.LazBackend, ...]:
    """lazrs backends in order of preference (parallel first)."""
    return tuple(
        b
        for b in (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs)
        if b.is_available()
    )


def claimed_points(path: Path, header: laspy.LasHeader) -> int:
    """The header's point count; :class:`CorruptFileError` if an uncompressed file is too
    short to hold that many (checked before anything is allocated)."""
    claimed = int(header.point_count)
    if not header.are_points_compressed:
        available = (path.stat().st_size - header.offset_to_point_data) // max(
            header.point_format.size, 1)
        if available < claimed:
            raise CorruptFileError(
                f"header claims {claimed} points but the file holds only {max(available, 0)} "
                "(truncated?)", path)
    return claimed


def _check_chunk_table(path: Path, header: laspy.LasHeader) -> None:
    """:class:`CorruptFileError` if a LAZ file's chunk table is damaged: lazrs aborts the
    whole process (not an exception) on a table that claims billions of chunks. The table's
    offset is the int64 at the start of the point data; the table starts with its version
    (0) and chunk count (LASzip's laszip_dll.cpp, read_chunk_table); an offset of -1 (a
    streaming writer's) is left to lazrs, which then scans the chunks."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(header.offset_to_point_data)
        raw = f.read(8)
        table = struct.unpack("<q", raw)[0] if len(raw) == 8 else None
        if table == -1:
            return
        head = b""
        if table is not None and header.offset_to_point_data + 8 <= table <= size - 8:
            f.seek(table)
            head = f.read(8)
    ok = len(head) == 8
    if ok:
        version, chunks = struct.unpack("<II", head)
        ok = version == 0 and 0 < chunks <= max(int(header.point_count), 1)
    if not ok:
        raise CorruptFileError("LAZ chunk table is damaged or missing (truncated?)", path)


_READ_CHUNK = 2_000_000  # points per read: the progress bar moves every ~0.5 s of LAZ decoding


def _read_points(reader, claimed: int):
    """The file's point records, read in chunks into one array with the progress told
    (:mod:`zvec_core.progress`); fewer than ``claimed`` if the file ends early."""
    if claimed <= _READ_CHUNK:
        return reader.read_points(claimed)
    header = reader.header
    records = np.empty(claimed, header.point_format.dtype())
    n = 0
    while n < claimed:
        chunk = reader.read_points(min(_READ_CHUNK, claimed - n))
        if len(chunk) == 0:
            break
        records[n:n + len(chunk)] = chunk.array
        n += len(chunk)
        report("read", n, claimed)
    return laspy.ScaleAwarePointRecord(records[:n], header.point_format, header.scales, header.offsets)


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
            claimed = claimed_points(path, header)
            compressed = compressed or header.are_points_compressed
            if header.are_points_compressed and claimed:  # no points: nothing to decode
                _check_chunk_table(path, header)
            points = _read_points(reader, claimed)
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
    vlrs, evlrs, dropped = _read_records(path)
    meta = {
        "format": "laz" if compressed else "las",
        "las": {
            "version": str(header.version),
            "point_format": int(fmt.id),
            "scales": scales.tolist(),
            "offsets": offsets.tolist(),
            "global_encoding": int(header.global_encoding.value),
            "extra_dims": {
                name: _extra_type(attributes[name]) for name in fmt.extra_dimension_names
            },
            "vlrs": vlrs,
            "evlrs": evlrs,
        },
    }
    if dropped:
        meta["las"]["dropped_records"] = dropped
    crs = _parse_crs(header)
    if crs:
        meta["crs"] = crs
    return PointCloud(xyz, origin=origin, attributes=attributes, meta=meta)


def _read_records(path: Path) -> tuple[list[dict], list[dict], list[str]]:
    """Every VLR and EVLR of the file as ``{user_id, record_id, description, data}`` (data
    base64 of the raw bytes, so that they are written back byte for byte), less the layout
    records of ``_LAYOUT_RECORDS``; and the names of records left out for their size.

    Parsed from the file itself rather than from laspy's objects, which re-serialise the
    records they understand (ASPRS LAS 1.4 R15 §2.5: VLR header 54 bytes, EVLR 60).
    """
    kept: tuple[list[dict], list[dict]] = ([], [])
    dropped: list[str] = []
    with open(path, "rb") as f:
        head = f.read(375)
        minor = head[25]
        header_size, _, n_vlrs = struct.unpack_from("<HII", head, 94)
        spans = [(header_size, n_vlrs, False)]
        if minor >= 4 and len(head) >= 247:
            start_evlr, n_evlrs = struct.unpack_from("<QI", head, 235)
            if n_evlrs and start_evlr:
                spans.append((start_evlr, n_evlrs, True))
        size = path.stat().st_size
        for start, count, extended in spans:
            f.seek(start)
            for _ in range(count):
                raw = f.read(60 if extended else 54)
                if len(raw) < (60 if extended else 54):
                    break
                if extended:
                    user, rid, length, desc = struct.unpack("<2x16sHQ32s", raw)
                else:
                    user, rid, length, desc = struct.unpack("<2x16sHH32s", raw)
                user_id = user.split(b"\0", 1)[0].decode("ascii", "replace")
                name = f"{user_id}/{rid}"
                if length > min(_MAX_KEPT_RECORD, size):
                    dropped.append(name)
                    f.seek(length, 1)
                    continue
                data = f.read(length)
                if any(user_id == u and r in (None, rid) for u, r in _LAYOUT_RECORDS):
                    continue
                kept[extended].append({
                    "user_id": user_id, "record_id": int(rid),
                    "description": desc.split(b"\0", 1)[0].decode("ascii", "replace"),
                    "data": base64.b64encode(data).decode("ascii"),
                })
    return kept[0], kept[1], dropped


def _parse_crs(header: laspy.LasHeader) -> dict | None:
    """``{"wkt", "name", "epsg"}`` of the file's CRS records, or None (none, or not
    understood by pyproj)."""
    try:
        crs = header.parse_crs()
    except Exception:  # malformed GeoTIFF keys or WKT: the records are still kept
        return None
    return crs_doc(crs) if crs is not None else None


def crs_doc(crs) -> dict:
    """The JSON form of a pyproj CRS kept in ``cloud.meta["crs"]``."""
    try:
        epsg = crs.to_epsg(min_confidence=70)
    except Exception:
        epsg = None
    return {"wkt": crs.to_wkt(), "name": crs.name, "epsg": epsg}


def crs_label(meta: dict) -> str | None:
    """Short human form of the cloud's CRS: ``EPSG:32633 (WGS 84 / UTM zone 33N)``."""
    crs = meta.get("crs")
    if not crs:
        return None
    return f"EPSG:{crs['epsg']} ({crs['name']})" if crs.get("epsg") else crs.get("name") or "WKT"


def _extra_type(values: np.ndarray) -> str:
    """laspy's type string of an extra dimension: ``"f8"``, or ``"3u1"`` for an array."""
    values = np.asarray(values)
    base = np.dtype(np.uint8) if values.dtype == np.bool_ else values.dtype
    code = base.str[1:]
    return f"{values.shape[1]}{code}" if values.ndim == 2 else code


def write_las(path: Path, cloud: PointCloud, *, compress: bool | None = None) -> None:
    """Write ``cloud`` as LAS or LAZ (``compress`` defaults to the ``.laz`` extension).

    Reuses the scale/offset/point format/global encoding of ``cloud.meta["las"]`` when
    present and copies its VLRs and EVLRs byte for byte (EVLRs need LAS 1.4); otherwise
    LAS 1.4 with 1 mm scale, offset at the cloud's origin, the smallest point format of
    6/7/8 that holds its colours, and the CRS of ``cloud.meta["crs"]`` if any. Attributes
    that the point format lacks become extra dimensions with their own dtype ((N, k)
    attributes as array dimensions).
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
            [laspy.ExtraBytesParams(name=n, type=_extra_type(attrs[n])) for n in extra]
        )
    evlrs = []
    if info:
        header.global_encoding.value = int(info.get("global_encoding", 0))
        for rec in info.get("vlrs", ()):
            header.vlrs.append(_vlr(rec))
        evlrs = [_vlr(rec) for rec in info.get("evlrs", ())]
    elif cloud.meta.get("crs"):
        import pyproj

        header.add_crs(pyproj.CRS.from_wkt(cloud.meta["crs"]["wkt"]))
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
    if evlrs and header.version.minor >= 4:
        from laspy.vlrs.vlrlist import VLRList

        las.evlrs = VLRList(evlrs)
    with atomic_write(path) as f:
        las.write(f, do_compress=compress, laz_backend=laz_backend() or None)


def _vlr(rec: dict) -> laspy.VLR:
    return laspy.VLR(rec["user_id"], int(rec["record_id"]), rec.get("description", ""),
                     base64.b64decode(rec["data"]))


def _fit_dimension(las: laspy.LasData, name: str, values: np.ndarray) -> np.ndarray:
    """Cast ``values`` to the dimension's dtype; clip to its range (bit fields too)."""
    dim = las.point_format.dimension_by_name(name)
    values = np.asarray(values)
    if dim.dtype is None:  # a bit field (return number, classification of formats 0-5, flags)
        target = np.dtype(np.uint8 if dim.num_bits <= 8 else np.uint16)
    else:
        target = np.dtype(dim.dtype).base
    if not np.issubdtype(target, np.integer):
        return values if values.dtype == target else values.astype(target)
    bits = dim.num_bits < 8 * target.itemsize  # a field narrower than its storage type
    lo, hi = (0, (1 << dim.num_bits) - 1) if bits else (np.iinfo(target).min, np.iinfo(target).max)
    if values.dtype == target:
        return np.clip(values, lo, hi) if bits else values
    finite = np.nan_to_num(values.astype(np.float64), nan=0.0)
    return np.clip(np.rint(finite), lo, hi).astype(target)


def _short(exc: BaseException) -> str:
    return first_line(exc)[:200]
