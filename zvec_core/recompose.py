"""Stage 6 — recomposition: completed instances back into the scene.

Paper §Recomposition: each completed canonical cloud goes back through the exact inverse
of its normalisation (:meth:`CanonicalTransform.inverse`), and the scene is the background
merged with every restored instance, P_scene = P_bg ∪ ⋃ P_k.

The scene keeps every measured point that preprocessing kept as a real return — the
background (floor, ceiling and walls included: a digital twin needs them; only the
points the denoiser removed as outliers are left out) and each vehicle's measured points,
all with their original attributes and index. Generated points get ``completed = 1``,
``index = -1``, and attributes a LAS reader can live with: intensity, gps_time and
classification from the instance's median (mode for classification), zero for the rest.
Every point carries ``instance_id`` (int32, -1 for the background) and ``confidence``
(float32: 1 for measured points, the completer's estimate for generated ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cloud import PointCloud

_MEDIAN_ATTRS = ("intensity", "gps_time")
_MODE_ATTRS = ("classification", "point_source_id", "user_data")


@dataclass
class RestoredInstance:
    """One vehicle in scene (local) coordinates."""

    id: int
    measured: np.ndarray  # (K,) int64 rows of the scan
    generated: np.ndarray  # (G, 3) float64 local coordinates of generated points
    confidence: np.ndarray | None = None  # (G,) in [0, 1]; zeros when not given


def generated_attributes(scan: PointCloud, measured: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """Attributes for ``n`` generated points of an instance whose measured rows are given."""
    out = {}
    for name, values in scan.attributes.items():
        mine = values[measured] if len(measured) else values[:0]
        if name in _MEDIAN_ATTRS and len(mine) and values.ndim == 1:
            fill = np.median(mine.astype(np.float64))
            if not np.isfinite(fill):
                fill = 0.0
        elif name in _MODE_ATTRS and len(mine) and values.ndim == 1:
            vals, counts = np.unique(mine, return_counts=True)
            fill = vals[np.argmax(counts)]
        else:
            fill = 0
        if np.issubdtype(values.dtype, np.integer):
            info = np.iinfo(values.dtype)
            fill = int(np.clip(np.rint(fill), info.min, info.max))
        out[name] = np.full((n,) + values.shape[1:], fill, dtype=values.dtype)
    return out


def recompose(scan: PointCloud, background: np.ndarray, instances: list[RestoredInstance],
              ) -> PointCloud:
    """The completed scene.

    Parameters
    ----------
    scan : PointCloud
        The input scan (local coordinates).
    background : (B,) int array
        Scan rows that are background (disjoint from the instances' measured rows).
    instances : list of RestoredInstance

    Returns
    -------
    PointCloud
        Background, then each instance's measured then generated points; attributes of
        the scan plus ``instance_id`` and ``completed``; ``index`` = scan row (-1 for
        generated points); the scan's origin and LAS metadata (scale/offset reused on
        write).
    """
    parts_xyz = [scan.xyz[background]]
    parts_idx = [scan.index[background]]
    parts_attr = [{k: v[background] for k, v in scan.attributes.items()}]
    parts_iid = [np.full(len(background), -1, np.int32)]
    parts_done = [np.zeros(len(background), np.uint8)]
    parts_conf = [np.ones(len(background), np.float32)]
    for inst in instances:
        m = np.asarray(inst.measured, dtype=np.int64)
        g = np.asarray(inst.generated, dtype=np.float64).reshape(-1, 3)
        parts_xyz += [scan.xyz[m], g]
        parts_idx += [scan.index[m], np.full(len(g), -1, np.int64)]
        parts_attr += [{k: v[m] for k, v in scan.attributes.items()},
                       generated_attributes(scan, m, len(g))]
        parts_iid += [np.full(len(m) + len(g), inst.id, np.int32)]
        parts_done += [np.zeros(len(m), np.uint8), np.ones(len(g), np.uint8)]
        conf = np.zeros(len(g)) if inst.confidence is None else np.asarray(inst.confidence).reshape(-1)
        parts_conf += [np.ones(len(m), np.float32), conf.astype(np.float32)]
    attrs = {k: np.concatenate([p[k] for p in parts_attr]) for k in scan.attributes}
    attrs["instance_id"] = np.concatenate(parts_iid)
    attrs["completed"] = np.concatenate(parts_done)
    attrs["confidence"] = np.concatenate(parts_conf)
    meta = dict(scan.meta)
    return PointCloud(np.concatenate(parts_xyz), origin=scan.origin.copy(),
                      index=np.concatenate(parts_idx), attributes=attrs, meta=meta)
