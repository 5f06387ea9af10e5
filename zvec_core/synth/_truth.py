"""The ground-truth sidecar of a synthetic scan: writing it beside the scan, reading it back.

For a scan ``garage.laz`` the sidecar is three files next to it:

``garage.truth.json``            schema ``zvec.truth/1``: config, origin, true planes,
                                 one record per vehicle (type, size, pose, box, points seen)
``garage.truth-labels.parquet``  per scan point, in file order: ``label`` (int32 vehicle id,
                                 -1 background, -2 outlier) and ``class`` (uint8, CLASSES)
``garage.truth-surfaces.parquet`` dense complete outer surface of every vehicle:
                                 ``vehicle_id``, ``x, y, z`` (local, relative to ``origin``)

Planes are ``normal · p = d`` in local coordinates (world = origin + local).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import CorruptFileError, FileAccessError
from ..io import atomic_write, write_cloud
from ._garage import GarageScan
from ._scanner import CLASSES

SCHEMA = "zvec.truth/1"


@dataclass
class GroundTruth:
    label: np.ndarray
    cls: np.ndarray
    vehicles: list[dict]
    surfaces: dict[int, np.ndarray]
    planes: dict[str, dict]
    origin: np.ndarray
    config: dict
    path: Path

    def vehicle(self, vid: int) -> dict:
        return next(v for v in self.vehicles if v["id"] == vid)


def sidecar_paths(scan_path: str | os.PathLike) -> dict[str, Path]:
    p = Path(scan_path)
    stem = p.with_suffix("")
    return {
        "json": stem.with_name(stem.name + ".truth.json"),
        "labels": stem.with_name(stem.name + ".truth-labels.parquet"),
        "surfaces": stem.with_name(stem.name + ".truth-surfaces.parquet"),
    }


def save_scan(scan: GarageScan, path: str | os.PathLike) -> dict[str, Path]:
    """Write the scan (format from ``path``'s extension) and its sidecar; return all paths.

    Sidecar first, scan last; if anything fails, the files written so far are removed.
    """
    path = Path(path)
    paths = sidecar_paths(path)
    written: list[Path] = []
    try:
        labels = pa.table({"label": scan.label, "class": scan.cls})
        with atomic_write(paths["labels"]) as f:
            pq.write_table(labels, f, compression="zstd")
        written.append(paths["labels"])
        ids = np.concatenate([np.full(len(s), vid, np.int32) for vid, s in scan.surfaces.items()]
                             ) if scan.surfaces else np.zeros(0, np.int32)
        pts = np.concatenate(list(scan.surfaces.values())) if scan.surfaces else np.zeros((0, 3))
        surf = pa.table({"vehicle_id": ids, "x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]})
        with atomic_write(paths["surfaces"]) as f:
            pq.write_table(surf, f, compression="zstd")
        written.append(paths["surfaces"])
        doc = {
            "schema": SCHEMA,
            "scan": path.name,
            "points": int(len(scan.cloud)),
            "origin": scan.cloud.origin.tolist(),
            "config": json.loads(scan.config.model_dump_json()),
            "classes": CLASSES,
            "labels": {"vehicle": ">= 0", "background": -1, "outlier": -2},
            "planes": scan.planes,
            "counts": {
                "vehicle": int(np.count_nonzero(scan.label >= 0)),
                "background": int(np.count_nonzero(scan.label == -1)),
                "outlier": int(np.count_nonzero(scan.label == -2)),
            },
            "vehicles": scan.vehicles,
            "files": {k: v.name for k, v in paths.items() if k != "json"},
        }
        with atomic_write(paths["json"]) as f:
            f.write(json.dumps(doc, indent=1).encode())
        written.append(paths["json"])
        write_cloud(path, scan.cloud)
        written.append(path)
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return {"scan": path, **paths}


def load_truth(path: str | os.PathLike) -> GroundTruth:
    """Read a sidecar given its ``.truth.json`` or the scan it belongs to."""
    path = Path(path)
    json_path = path if path.name.endswith(".truth.json") else sidecar_paths(path)["json"]
    if not json_path.is_file():
        raise FileAccessError("no ground-truth sidecar (expected *.truth.json)", json_path)
    try:
        doc = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise CorruptFileError(f"not valid JSON ({exc})", json_path) from None
    if doc.get("schema") != SCHEMA:
        raise CorruptFileError(f"schema is {doc.get('schema')!r}, expected {SCHEMA!r}", json_path)
    folder = json_path.parent
    try:
        labels = pq.read_table(folder / doc["files"]["labels"])
        surf = pq.read_table(folder / doc["files"]["surfaces"])
    except (OSError, pa.ArrowException, KeyError) as exc:
        raise CorruptFileError(f"sidecar parquet unreadable ({exc})", json_path) from None
    label = labels.column("label").to_numpy()
    if len(label) != doc["points"]:
        raise CorruptFileError(
            f"labels hold {len(label)} rows but the scan has {doc['points']} points", json_path
        )
    ids = surf.column("vehicle_id").to_numpy()
    pts = np.stack([surf.column(c).to_numpy() for c in "xyz"], 1)
    order = np.argsort(ids, kind="stable")
    ids, pts = ids[order], pts[order]
    uniq, start = np.unique(ids, return_index=True)
    surfaces = {int(u): s for u, s in zip(uniq, np.split(pts, start[1:]))} if len(uniq) else {}
    return GroundTruth(label, labels.column("class").to_numpy(), doc["vehicles"], surfaces,
                       doc["planes"], np.asarray(doc["origin"]), doc["config"], json_path)
