"""Parquet (pyarrow): the internal format between stages.

Columns ``x, y, z`` (local float64), ``index`` (int64) and one column per attribute with
its dtype (an (N, k) attribute as a fixed-size list of k); the schema metadata key ``zvec``
holds ``{"origin": [...], "meta": {...}}`` so that the cloud comes back exactly, LAS
scale/offset and records included, and ``crs_wkt`` the CRS as WKT for other programs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..cloud import PointCloud, default_origin
from ..errors import CorruptFileError
from ._common import atomic_write, read_head

PARQUET_MAGIC = b"PAR1"
_RESERVED = ("x", "y", "z", "index")


def cloud_to_table(cloud: PointCloud) -> pa.Table:
    columns = {c: cloud.xyz[:, i] for i, c in enumerate("xyz")}
    columns["index"] = cloud.index
    for name, values in cloud.attributes.items():
        if name in _RESERVED:
            raise ValueError(f"attribute name {name!r} is reserved")
        if values.ndim == 2:
            values = pa.FixedSizeListArray.from_arrays(
                pa.array(np.ascontiguousarray(values).reshape(-1)), values.shape[1])
        columns[name] = values
    table = pa.table(columns)
    extra = {"origin": cloud.origin.tolist(), "meta": cloud.meta}
    metadata = {"zvec": json.dumps(extra)}
    if cloud.meta.get("crs"):
        metadata["crs_wkt"] = cloud.meta["crs"]["wkt"]
    return table.replace_schema_metadata(metadata)


def _column(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name)
    if pa.types.is_fixed_size_list(col.type):
        flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), col.type.list_size)
    return col.to_numpy(zero_copy_only=False)


def table_to_cloud(table: pa.Table, path: Path | None = None) -> PointCloud:
    names = table.column_names
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise CorruptFileError(f"Parquet file lacks columns {', '.join(missing)}", path)
    raw = (table.schema.metadata or {}).get(b"zvec")
    extra = json.loads(raw) if raw else {}
    xyz = np.stack([table.column(c).to_numpy().astype(np.float64) for c in "xyz"], axis=1)
    origin = np.asarray(extra.get("origin") or default_origin(xyz), dtype=np.float64)
    if not raw:  # a foreign Parquet file: x/y/z are world coordinates
        xyz = xyz - origin
    index = table.column("index").to_numpy() if "index" in names else None
    attributes = {n: _column(table, n) for n in names if n not in _RESERVED}
    meta = extra.get("meta") or {"format": "parquet"}
    return PointCloud(xyz, origin=origin, index=index, attributes=attributes, meta=meta)


def read_parquet(path: Path) -> PointCloud:
    if read_head(path, 4) != PARQUET_MAGIC:
        raise CorruptFileError("not a Parquet file (expected signature 'PAR1')", path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise CorruptFileError(f"cannot read Parquet data ({exc})", path) from None
    return table_to_cloud(table, path)


def write_parquet(path: Path, cloud: PointCloud) -> None:
    table = cloud_to_table(cloud)
    with atomic_write(path) as f:
        pq.write_table(table, f, compression="zstd")
