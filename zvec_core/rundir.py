"""Run-directory files (DESIGN.md "Run directory"): instance clouds, BEV pictures, the
segmentation document, and reading them back for evaluation.

Instance clouds are PLY with double x/y/z in scene (world) coordinates, every attribute
of the scan, and ``point_index``: the row of each point in the input scan, so that any
output point traces back to the input (and ``zvec eval`` can score instances).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .cloud import PointCloud
from .errors import CorruptFileError, FileAccessError
from .io import atomic_write, read_cloud, write_cloud

SEGMENTS_SCHEMA = "zvec.segments/1"


def write_json(path: str | os.PathLike, doc: dict) -> None:
    with atomic_write(Path(path)) as f:
        f.write(json.dumps(doc, indent=1, default=_json_default).encode())


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def instance_cloud(cloud: PointCloud, indices: np.ndarray) -> PointCloud:
    """The instance's points with their attributes and ``point_index`` (scan row)."""
    sub = cloud.subset(indices)
    sub.attributes["point_index"] = sub.index.astype(np.int64)
    return sub


def write_instance_partial(out: Path, iid: int, cloud: PointCloud, indices: np.ndarray) -> str:
    """Write ``instances/<id>/partial.ply``; returns its path relative to ``out``."""
    rel = Path("instances") / str(iid) / "partial.ply"
    (out / rel).parent.mkdir(parents=True, exist_ok=True)
    write_cloud(out / rel, instance_cloud(cloud, indices))
    return rel.as_posix()


def read_instances(run: str | os.PathLike) -> tuple[dict, list[dict]]:
    """The run's document (manifest.json, else segments.json) and its instances."""
    run = Path(run)
    for name in ("manifest.json", "segments.json"):
        path = run / name
        if path.is_file():
            try:
                doc = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise CorruptFileError(f"not valid JSON ({exc})", path) from None
            return doc, doc.get("instances", [])
    raise FileAccessError("no manifest.json or segments.json (not a ZVeC run directory)", run)


def instance_point_indices(run: str | os.PathLike, inst: dict) -> np.ndarray:
    """Scan rows of an instance's measured points (from its partial cloud)."""
    rel = inst.get("files", {}).get("partial")
    if not rel:
        return np.zeros(0, np.int64)
    cloud = read_cloud(Path(run) / rel)
    if "point_index" not in cloud.attributes:
        raise CorruptFileError("partial cloud has no point_index property", Path(run) / rel)
    return cloud.attributes["point_index"].astype(np.int64)


_SOFTWARE: dict | None = None


def software() -> dict:
    """The program that wrote a run directory: the package version and a hash of the
    source of zvec_core, tasks and flows (what a bug report names)."""
    global _SOFTWARE
    if _SOFTWARE is None:
        import hashlib
        from importlib import metadata

        root = Path(__file__).resolve().parent.parent
        h = hashlib.sha256()
        for pkg in ("zvec_core", "tasks", "flows"):
            for p in sorted((root / pkg).rglob("*")):
                if p.suffix in (".py", ".j2") and "__pycache__" not in p.parts:
                    h.update(p.relative_to(root).as_posix().encode())
                    h.update(p.read_bytes())
        try:
            version = metadata.version("zvec")
        except metadata.PackageNotFoundError:
            version = None
        _SOFTWARE = {"zvec": version, "code": h.hexdigest()[:12]}
    return dict(_SOFTWARE)
