"""Instances: BEV masks lifted to points, and the geometric filter of paper Eq. 2.

A mask lifts to the points of its pixels through the BEV inverse map. Each instance is
then tested (paper Eq. 2):

    n ≥ n_min  ∧  h_min ≤ H ≤ h_max  ∧  L ≤ l_max  ∧  ρ ≥ τ_ratio  ∧  σ_z ≥ τ_std

with H the instance's top height above ground (99.5th percentile, robust to a stray
return), L its footprint length (minimum-area rectangle of its points on the ground), ρ
the share of its points above ``elevated_height`` and σ_z the standard deviation of its
heights. We add L ≥ l_min: a pillar cut by the 2 m band is as tall as a van, dense and
vertical, and only its footprint gives it away. A rejected instance keeps the first
criterion it failed as a readable reason, for the manifest.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel

from .bev import BEVImage
from .config import FilterConfig
from .preprocess import Plane
from .segment import InstanceMask


class InstanceStats(BaseModel):
    n_points: int
    height: float  # H, m
    length: float  # L, m
    width: float  # m
    center_xy: tuple[float, float]  # levelled frame, m
    yaw_deg: float  # footprint rectangle long-axis angle in the levelled frame
    elevated_fraction: float  # ρ
    z_std: float  # σ_z, m


@dataclass
class Instance:
    id: int
    indices: np.ndarray  # into the segmented cloud
    score: float
    stats: InstanceStats
    accepted: bool
    reason: str | None


def footprint(xy: np.ndarray) -> tuple[float, float, tuple[float, float], float]:
    """Minimum-area rectangle of 2-D points: (length, width, centre, long-axis angle °)."""
    if len(xy) < 3:
        c = xy.mean(axis=0) if len(xy) else np.zeros(2)
        return 0.0, 0.0, (float(c[0]), float(c[1])), 0.0
    centre = xy.mean(axis=0)
    (cx, cy), (w, h), angle = cv2.minAreaRect((xy - centre).astype(np.float32))
    if w < h:
        w, h, angle = h, w, angle + 90.0
    return float(w), float(h), (float(cx + centre[0]), float(cy + centre[1])), float(angle % 180.0)


def instance_stats(xyz: np.ndarray, ground: Plane, config: FilterConfig) -> InstanceStats:
    """Eq. 2's quantities for one instance's points (local frame)."""
    from .bev import leveling_rotation

    h = ground.height(xyz)
    xy = xyz @ leveling_rotation(ground.normal)[:2].T
    length, width, centre, yaw = footprint(xy)
    n = len(xyz)
    return InstanceStats(
        n_points=n,
        height=float(np.percentile(h, 99.5)) if n else 0.0,
        length=length, width=width, center_xy=centre, yaw_deg=yaw,
        elevated_fraction=float(np.mean(h > config.elevated_height)) if n else 0.0,
        z_std=float(np.std(h)) if n else 0.0,
    )


def check(stats: InstanceStats, config: FilterConfig) -> str | None:
    """None if the instance passes Eq. 2 (+ l_min), else why not (first failure)."""
    c = config
    if stats.n_points < c.n_min:
        return f"points {stats.n_points} < n_min {c.n_min}"
    if stats.height < c.h_min:
        return f"height {stats.height:.2f} m < h_min {c.h_min:g} m"
    if stats.height > c.h_max:
        return f"height {stats.height:.2f} m > h_max {c.h_max:g} m"
    if stats.length > c.l_max:
        return f"length {stats.length:.2f} m > l_max {c.l_max:g} m"
    if stats.length < c.l_min:
        return f"length {stats.length:.2f} m < l_min {c.l_min:g} m"
    if stats.elevated_fraction < c.tau_ratio:
        return (f"elevated fraction {stats.elevated_fraction:.2f} < τ_ratio {c.tau_ratio:g} "
                f"(points above {c.elevated_height:g} m)")
    if stats.z_std < c.tau_std:
        return f"height spread σ_z {stats.z_std:.2f} m < τ_std {c.tau_std:g} m"
    return None


def lift_and_filter(xyz: np.ndarray, bev: BEVImage, masks: list[InstanceMask], ground: Plane,
                    config: FilterConfig | None = None) -> list[Instance]:
    """Lift every mask to its points and apply the filter; ids follow the order of
    decreasing point count (largest first), accepted and rejected alike."""
    config = config or FilterConfig()
    lifted = [(bev.points_of(m.mask), m.score) for m in masks]
    lifted.sort(key=lambda t: -len(t[0]))
    out = []
    for k, (idx, score) in enumerate(lifted):
        stats = instance_stats(xyz[idx], ground, config)
        reason = check(stats, config)
        out.append(Instance(k, idx, float(score), stats, reason is None, reason))
    return out
