"""The weight-free vehicle-prior completer (default backend, CPU).

Works in the canonical frame (Y up, X along the vehicle, Z across it, unit extent) and
adds points only where the surface was not observed, at the observed spacing:

1. **Symmetry plane** z = z₀, estimated from the partial itself: the candidate whose
   mirror image best overlaps the observation (30th percentile of mirrored points'
   nearest-neighbour distances — robust to the part that has no counterpart, such as a
   side seen alone). Without symmetric evidence (residual above
   ``symmetry_max_residual``) it falls back to the box centre.
2. **Mirroring**: mirrored points that land where nothing was observed are kept; they
   carry the real shape of the far side.
3. **Parametric body**: a loft of super-elliptic cross-sections along X between the
   underbody and a per-station roof line, with per-station half-width, a global
   exponent (boxiness) and tumblehome (narrower greenhouse). Roof line and half-widths
   come from the observed and mirrored points per station (median-smoothed, gaps
   interpolated); exponent and tumblehome are fitted by minimising the one-sided Chamfer
   distance from the observation to the body (grid search over 24 combinations).
4. **Fusion**: body samples at the observed spacing (no underbody, no end caps — an
   unseen end stays open rather than being guessed inside the car) fill what the
   observation and its mirror image left uncovered.

Limits: the body has no wheel arches or mirrors (wheels come only from mirroring); an end
of the vehicle that was never seen is not extrapolated.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial import cKDTree

from ..config import PriorConfig
from . import Completion
from ._body import fit_body

_EXPONENTS = (2.5, 3.0, 4.0, 5.0, 6.0, 8.0)
_TUMBLEHOME = (0.0, 0.1, 0.2, 0.3)
_BELT = 0.62  # belt line as a share of the height above the underbody
# outer surface of a unit-length car in the canonical frame (sides, roof/hood, ends), ≈
_SURFACE_AREA = 1.6


def observed_spacing(points: np.ndarray, k: int = 8) -> float:
    """Median distance to the k-th neighbour / √k: the observation's point spacing."""
    n = len(points)
    sample = points if n <= 5000 else points[np.random.default_rng(0).choice(n, 5000, replace=False)]
    d, _ = cKDTree(points).query(sample, k=min(k + 1, n))
    return float(np.median(d[:, -1]) / math.sqrt(k) * 1.5)


def symmetry_plane(points: np.ndarray, *, quantile: float = 30.0, margin: float = 0.05,
                   ) -> tuple[float, float]:
    """(z₀, residual): the plane z = z₀ whose mirror image overlaps the points best.

    Only points at least ``margin`` from the candidate plane vote (a side panel seen
    alone would otherwise mirror onto itself about its own plane), and at least a fifth
    of the points must vote; otherwise the candidate scores infinity.
    """
    n = len(points)
    rng = np.random.default_rng(1)
    tree = cKDTree(points if n <= 10000 else points[rng.choice(n, 10000, replace=False)])
    sample = points if n <= 1000 else points[rng.choice(n, 1000, replace=False)]
    lo, hi = points[:, 2].min(), points[:, 2].max()
    cap = 0.1  # distances beyond are "no counterpart" (and stop the search early)

    def score(z0: float) -> float:
        far = np.abs(sample[:, 2] - z0) > margin
        if far.mean() < 0.2:
            return np.inf
        m = sample[far].copy()
        m[:, 2] = 2 * z0 - m[:, 2]
        d, _ = tree.query(m, k=1, distance_upper_bound=cap)
        return float(np.percentile(np.minimum(d, cap), quantile))

    grid = np.linspace(lo, hi, 41)
    scores = [score(z) for z in grid]
    best = float(grid[int(np.argmin(scores))])
    step = (hi - lo) / 40
    fine = np.linspace(best - step, best + step, 21)
    fs = [score(z) for z in fine]
    k = int(np.argmin(fs))
    return float(fine[k]), float(fs[k])


def _width_prior_plane(points: np.ndarray) -> float:
    """Symmetry plane for a vehicle seen from one side: half a typical width (0.41 ×
    length; European cars 1.7–2.0 m wide at 3.8–5.4 m long) inward from the denser side."""
    z = points[:, 2]
    lo, hi = z.min(), z.max()
    half = 0.205 * np.ptp(points[:, 0])
    near_lo = np.mean(z < lo + 0.1 * (hi - lo + 1e-9))
    near_hi = np.mean(z > hi - 0.1 * (hi - lo + 1e-9))
    return float(lo + half) if near_lo >= near_hi else float(hi - half)


def _stations(points: np.ndarray, z0: float, base: float, n_st: int):
    """Per-station half-width and top over X, median-smoothed, gaps interpolated."""
    x = points[:, 0]
    lo, hi = float(x.min()), float(x.max())
    edges = np.linspace(lo, hi, n_st + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_st - 1)
    above = points[:, 1] > base
    half = np.full(n_st, np.nan)
    top = np.full(n_st, np.nan)
    dz = np.abs(points[:, 2] - z0)
    for i in range(n_st):  # loop over stations (≤ 64), not points
        sel = which == i
        if sel.sum() >= 3:
            top[i] = np.percentile(points[sel, 1], 99)
            s2 = sel & above
            if s2.sum() >= 3:
                half[i] = np.percentile(dz[s2], 99)
    for arr in (half, top):
        ok = np.isfinite(arr)
        if not ok.any():
            arr[:] = 0.1
        else:
            arr[~ok] = np.interp(centres[~ok], centres[ok], arr[ok])
        arr[:] = median_filter(arr, size=3, mode="nearest")
    return centres, half, top


def body_surface(centres, half, top, base, z0, exponent, tumblehome, n_angle=48,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the lofted body surface (no underbody) and their section angle."""
    t = np.linspace(0, 2 * np.pi, n_angle, endpoint=False)
    ct, st = np.cos(t), np.sin(t)
    ez = np.sign(ct) * np.abs(ct) ** (2 / exponent)
    ey = np.sign(st) * np.abs(st) ** (2 / exponent)
    keep = st > -0.3  # drop the underbody and lower sill (hidden behind wheels and ground)
    yc = (top + base) / 2
    hh = np.maximum((top - base) / 2, 1e-3)
    y = yc[:, None] + hh[:, None] * ey[None, keep]
    belt = base + _BELT * (top - base)
    narrowing = np.clip((y - belt[:, None]) / np.maximum(top - belt, 1e-6)[:, None], 0, 1)
    z = z0 + half[:, None] * ez[None, keep] * (1 - tumblehome * narrowing)
    x = np.broadcast_to(centres[:, None], y.shape)
    return np.stack([x, y, z], -1).reshape(-1, 3), np.broadcast_to(t[keep], y.shape).ravel()


def _densify(centres, half, top, base, z0, exponent, tumblehome, spacing):
    """Body samples at roughly ``spacing`` (stations and angles refined to it)."""
    length = centres[-1] - centres[0] if len(centres) > 1 else 0.1
    n_x = int(np.clip(length / spacing, 8, 400))
    xs = np.linspace(centres[0], centres[-1], n_x)
    h = np.interp(xs, centres, half)
    tp = np.interp(xs, centres, top)
    perimeter = float(np.max(2 * (tp - base) + 4 * h))
    n_a = int(np.clip(perimeter / spacing, 24, 600))
    pts, _ = body_surface(xs, h, tp, base, z0, exponent, tumblehome, n_angle=n_a)
    return pts


class PriorCompleter:
    name = "prior"

    def __init__(self, config: PriorConfig | None = None):
        self.config = config or PriorConfig()

    def complete(self, partial: np.ndarray, ground: float | None = None) -> Completion:
        cfg = self.config
        t0 = time.perf_counter()
        p = np.asarray(partial, dtype=np.float64)
        info: dict = {}
        if len(p) < 20:
            return Completion(p.copy(), np.zeros(len(p), bool), {"skipped": "fewer than 20 points"})
        observed = observed_spacing(p, cfg.density_k)
        # generated points follow the observed spacing, but never sparser than a surface of
        # ``target_points`` (GenPC outputs a fixed 20 k); a sparse observation covers only
        # what lies within ``coverage_radius`` of its points, so the completion of a 1 %
        # subsample looks like the completion of the whole
        spacing = min(observed, math.sqrt(_SURFACE_AREA / cfg.target_points))
        # ... and never denser than ``max_points`` over the whole surface (a cap applied
        # afterwards would thin them at random, leaving holes)
        spacing = max(spacing, math.sqrt(_SURFACE_AREA / cfg.max_points))
        cover = cfg.coverage_radius if observed > 1.5 * spacing else max(cfg.coverage_radius, 1.5 * spacing)
        tree = cKDTree(p)
        z0, residual = symmetry_plane(p)
        symmetric = residual <= cfg.symmetry_max_residual
        if not symmetric:
            z0 = _width_prior_plane(p)
            info["symmetry"] = "fallback: width prior from the seen side"
        body = None
        if cfg.body:
            # a clean mirror image (residual ≤ 0.5 % of the length) pins the plane; a
            # rougher one only guides the body, whose two sides then place it
            body, fit = fit_body(p, z0, symmetric, ground=ground, seed=cfg.seed,
                                 z0_weight=5.0 * min(1.0, (0.005 / max(residual, 1e-9)) ** 2))
            info.update(fit)
            z0 = body.z0
        info.update(z0=z0, symmetry_residual=residual, spacing=spacing, observed_spacing=observed)
        generated = []
        mirrored = np.zeros((0, 3))
        if cfg.symmetry:
            m = _thin(p, spacing)  # one mirrored point per generated-spacing voxel
            m[:, 2] = 2 * z0 - m[:, 2]
            d, _ = tree.query(m, k=1, distance_upper_bound=cover)
            mirrored = m[~np.isfinite(d)]
            generated.append(mirrored)
        if body is not None:
            surf = body.sample(spacing)
            d, _ = tree.query(surf, k=1, distance_upper_bound=cover)
            surf = surf[~np.isfinite(d)]
            if len(mirrored) and len(surf):
                dm, _ = cKDTree(mirrored).query(surf, k=1, distance_upper_bound=cover)
                surf = surf[~np.isfinite(dm)]
            generated.append(surf)
        gen = np.concatenate(generated) if generated else np.zeros((0, 3))
        gen = _thin(gen, spacing)
        if len(gen) > cfg.max_points:
            gen = gen[np.random.default_rng(cfg.seed).choice(len(gen), cfg.max_points, replace=False)]
        info["seconds"] = time.perf_counter() - t0
        points = np.concatenate([p, gen])
        flags = np.r_[np.zeros(len(p), bool), np.ones(len(gen), bool)]
        return Completion(points, flags, info)


def _thin(points: np.ndarray, spacing: float) -> np.ndarray:
    """One point per voxel of edge ``spacing`` (the first in each), vectorised."""
    if len(points) == 0:
        return points
    key = np.floor((points - points.min(axis=0)) / spacing).astype(np.int64)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]
