"""Stage 1 — preprocessing: boundary planes, height band, decoupled denoising.

Paper §Data Preprocessing. Three steps:

1. **Boundary planes.** The scan's "up" is estimated first from per-tile low points
   (the floor is the lowest surface in every tile), so ramps and tilted scans work. Along
   that axis, a height histogram is sliced: the lowest dense slice is the floor, the
   highest dense slice (if any, high enough, parallel and covering the floor) the ceiling.
   A vectorised RANSAC plane fit on a slab around each slice, refined by least squares on
   its inliers, gives the planes.
2. **Height band.** Keep points with ``min_height < h ≤ max_height`` where ``h`` is the
   distance above the fitted ground plane (paper: ground removed, nothing above a 2 m
   vehicle height).
3. **Decoupled denoising.** Voxel-downsample; run SOR and ROR on the downsampled copy
   only; then remove every dense point within the expansion radius ``r`` of a detected
   outlier with one bulk KD-tree query. The paper's Eq. 1 literally defines P_clean as
   the points *within* r of an outlier; its text ("detected outliers are … removed")
   makes the intent plain, and we keep the complement.
"""

from __future__ import annotations

import math
import time

import numpy as np
from pydantic import BaseModel, ConfigDict
from scipy.spatial import cKDTree

from .cloud import PointCloud
from .config import BandConfig, DenoiseConfig, PlaneConfig, PreprocessConfig
from .errors import InputError
from .progress import report

__all__ = [
    "Plane",
    "PreprocessRecord",
    "above_band",
    "denoise",
    "detect_outliers",
    "fit_boundary_planes",
    "height_band",
    "near_outliers",
    "preprocess",
    "ransac_plane",
    "voxel_downsample",
]


class Plane(BaseModel):
    """``normal · p = d`` in the cloud's local coordinates; ``normal`` is a unit vector
    pointing up (into the scan)."""

    model_config = ConfigDict(frozen=True)

    normal: tuple[float, float, float]
    d: float
    inliers: int = 0
    rmse: float = 0.0

    def height(self, xyz: np.ndarray) -> np.ndarray:
        """Signed distance of each point above the plane, (N,) float64."""
        return xyz @ np.asarray(self.normal) - self.d


class PreprocessRecord(BaseModel):
    """What preprocessing found and did; goes into the manifest. Planes are in the local
    frame of the input cloud, whose world position is ``origin``."""

    origin: tuple[float, float, float]
    ground: Plane
    ceiling: Plane | None
    ceiling_height: float | None
    # the height band kept, m above the ground (BandConfig's min_height, max_height)
    band: tuple[float, float] = (0.05, 2.0)
    # how high above the ground the points above the band go that are kept for the roofs of
    # vehicles taller than it (:func:`above_band`)
    roof_top: float = 3.0
    tilt_deg: float
    counts: dict[str, int]
    seconds: dict[str, float]


# ---------------------------------------------------------------------------- planes


def ransac_plane(points: np.ndarray, *, threshold: float, iterations: int, sample: int,
                 rng: np.random.Generator, hint: np.ndarray | None = None,
                 max_angle_deg: float = 90.0) -> tuple[np.ndarray, float, np.ndarray]:
    """Vectorised RANSAC plane fit with least-squares refinement.

    Hypotheses from random triples are scored together on a subsample (one matrix
    product per chunk); the best is refined by an SVD fit on its inliers among all
    ``points`` (twice).

    Parameters
    ----------
    points : (N, 3) ndarray of float64
    threshold : float
        Inlier distance, m.
    iterations : int
        Number of hypotheses.
    sample : int
        Points used to score hypotheses.
    rng : numpy Generator
    hint : (3,) ndarray, optional
        Expected normal direction; hypotheses farther than ``max_angle_deg`` are dropped,
        and the result is oriented to agree with it.

    Returns
    -------
    normal : (3,) ndarray, unit
    d : float
    inliers : (N,) ndarray of bool
    """
    n_pts = len(points)
    if n_pts < 3:
        raise ValueError(f"need at least 3 points for a plane, got {n_pts}")
    scored = points if n_pts <= sample else points[rng.choice(n_pts, sample, replace=False)]
    idx = rng.integers(0, len(scored), (iterations, 3))
    a, b, c = scored[idx[:, 0]], scored[idx[:, 1]], scored[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    normals[ok] /= norms[ok, None]
    if hint is not None:
        hint = np.asarray(hint, dtype=np.float64) / np.linalg.norm(hint)
        flip = normals @ hint < 0
        normals[flip] *= -1
        ok &= normals @ hint >= math.cos(math.radians(max_angle_deg))
    if not ok.any():
        raise ValueError("no valid plane hypothesis (degenerate points or angle limit)")
    normals, a = normals[ok], a[ok]
    ds = np.einsum("ij,ij->i", normals, a)
    centre = scored.mean(axis=0)
    local = scored - centre  # better conditioned distances
    ds_local = ds - normals @ centre
    best, best_count = 0, -1
    for s in range(0, len(normals), 64):
        dist = np.abs(local @ normals[s : s + 64].T - ds_local[s : s + 64])
        counts = np.count_nonzero(dist < threshold, axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = s + k, int(counts[k])
    normal, d = normals[best], float(ds[best])
    inliers = np.abs(points @ normal - d) < threshold
    for _ in range(2):
        if inliers.sum() < 3:
            break
        normal, d = _lsq_plane(points[inliers])
        if hint is not None and normal @ hint < 0:
            normal, d = -normal, -d
        inliers = np.abs(points @ normal - d) < threshold
    return normal, d, inliers


def _lsq_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    centre = points.mean(axis=0)
    cov = np.cov((points - centre).T)
    w, v = np.linalg.eigh(cov)
    normal = v[:, 0]
    return normal, float(normal @ centre)


def _tile_percentile_points(xyz: np.ndarray, values: np.ndarray, tile: float, q: float,
                            min_count: int = 10) -> np.ndarray:
    """Per xy tile, the point whose ``values`` sits at percentile ``q`` (vectorised)."""
    ij = np.floor(xyz[:, :2] / tile).astype(np.int64)
    ij -= ij.min(axis=0)
    key = ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]
    order = np.lexsort((values, key))
    _, start, count = np.unique(key[order], return_index=True, return_counts=True)
    keep = count >= min_count
    pick = start[keep] + np.floor(q / 100.0 * (count[keep] - 1)).astype(np.int64)
    return xyz[order[pick]]


def _coverage(cover: np.ndarray, base: np.ndarray, tile: float) -> float:
    """Share of ``base``'s occupied xy tiles that ``cover`` also occupies (boolean grids)."""
    lo = base[:, :2].min(axis=0)
    shape = np.floor((base[:, :2].max(axis=0) - lo) / tile).astype(np.int64) + 1
    grids = []
    for pts in (base, cover):
        ij = np.floor((pts[:, :2] - lo) / tile).astype(np.int64)
        ok = np.all((ij >= 0) & (ij < shape), axis=1)
        grid = np.zeros(shape, dtype=bool)
        grid[ij[ok, 0], ij[ok, 1]] = True
        grids.append(grid)
    return float((grids[0] & grids[1]).sum() / max(grids[0].sum(), 1))


def fit_boundary_planes(xyz: np.ndarray, config: PlaneConfig | None = None,
                        ) -> tuple[Plane, Plane | None, dict]:
    """Ground and (if present) ceiling planes of a garage scan.

    Parameters
    ----------
    xyz : (N, 3) ndarray of float64
        Local coordinates, roughly z-up (a few degrees of tilt or a ramp are fine).
    config : PlaneConfig

    Returns
    -------
    ground : Plane
    ceiling : Plane or None
        None when no dense, parallel, floor-covering slice lies above
        ``min_ceiling_height``.
    info : dict
        ``tilt_deg`` of the ground normal from +z; ``ceiling_height`` (median height of
        the ceiling inliers above the ground) or ``ceiling_reason`` when there is none.
    """
    cfg = config or PlaneConfig()
    rng = np.random.default_rng(cfg.seed)
    n = len(xyz)
    if n < cfg.min_points:
        raise InputError(f"too few points to fit a floor: {n:,} (at least {cfg.min_points} needed)")
    sub = xyz if n <= 1_000_000 else xyz[rng.choice(n, 1_000_000, replace=False)]

    # 1. up axis from per-tile low points
    seeds = _tile_percentile_points(sub, sub[:, 2], cfg.tile_size, cfg.seed_percentile)
    if len(seeds) >= 3:
        up, _, _ = ransac_plane(seeds, threshold=0.1, iterations=cfg.ransac_iterations,
                                sample=cfg.ransac_sample, rng=rng, hint=np.array([0, 0, 1.0]),
                                max_angle_deg=30.0)
    else:
        up = np.array([0.0, 0.0, 1.0])

    # 2. height histogram along up: lowest dense slice → ground. A slice needs a share of
    # the fullest bin and, in sparse scans, an absolute count (else a stray low point wins).
    h0 = sub @ up
    counts, edges = _histogram(h0, cfg.histogram_bin)
    need = max(cfg.dense_fraction * counts.max(), min(cfg.min_floor_points, counts.max()))
    dense = np.flatnonzero(counts >= need)
    lo_bin = dense[0]
    slab = (xyz @ up >= edges[lo_bin] - cfg.slab) & (xyz @ up <= edges[lo_bin + 1] + cfg.slab)
    try:
        g_n, g_d, g_in = ransac_plane(xyz[slab], threshold=cfg.ransac_threshold,
                                      iterations=cfg.ransac_iterations, sample=cfg.ransac_sample,
                                      rng=rng, hint=up, max_angle_deg=10.0)
    except ValueError:  # too few or degenerate points in the lowest slice
        raise InputError(
            f"no floor found: the lowest dense slice holds {int(slab.sum())} points that fit no "
            "level plane") from None
    g_pts = xyz[slab][g_in]
    # tiles no larger than a twentieth of the scan's extent, so that the outline of a single
    # object (a car's lower edges) does not pass for a floor in a small scan
    extent = float(np.max(np.ptp(sub[:, :2], axis=0)))
    floor_cover = _coverage(g_pts, sub, min(cfg.tile_size, max(extent / 20, 0.05)))
    if floor_cover < cfg.min_floor_coverage or len(g_pts) < cfg.min_floor_points:
        raise InputError(
            f"no floor found: the lowest dense slice covers {floor_cover:.0%} of the footprint "
            f"(at least {cfg.min_floor_coverage:.0%} needed; is this a garage scan?)")
    ground = Plane(normal=tuple(g_n), d=g_d, inliers=int(g_in.sum()),
                   rmse=float(np.sqrt(np.mean((g_pts @ g_n - g_d) ** 2))))
    info = {"tilt_deg": math.degrees(math.acos(np.clip(g_n[2], -1, 1))), "floor_coverage": floor_cover}

    # 3. highest dense slice above min_ceiling_height → ceiling, if it is one
    h = sub @ g_n - g_d
    counts, edges = _histogram(h, cfg.histogram_bin)
    high = np.flatnonzero((counts >= cfg.dense_fraction * counts.max())
                          & (edges[:-1] >= cfg.min_ceiling_height))
    if len(high) == 0:
        info["ceiling_reason"] = f"no dense slice above {cfg.min_ceiling_height} m"
        return ground, None, info
    top = high[-1]
    hh = xyz @ g_n - g_d
    slab = (hh >= edges[top] - cfg.slab) & (hh <= edges[top + 1] + cfg.slab)
    c_n, c_d, c_in = ransac_plane(xyz[slab], threshold=cfg.ransac_threshold,
                                  iterations=cfg.ransac_iterations, sample=cfg.ransac_sample,
                                  rng=rng, hint=g_n, max_angle_deg=cfg.max_ceiling_angle_deg)
    c_pts = xyz[slab][c_in]
    cover = _coverage(c_pts, g_pts, cfg.tile_size)
    if cover < cfg.min_ceiling_coverage:
        info["ceiling_reason"] = (
            f"highest dense slice covers {cover:.0%} of the floor "
            f"(< {cfg.min_ceiling_coverage:.0%})"
        )
        return ground, None, info
    ceiling = Plane(normal=tuple(c_n), d=c_d, inliers=int(c_in.sum()),
                    rmse=float(np.sqrt(np.mean((c_pts @ c_n - c_d) ** 2))))
    info["ceiling_coverage"] = cover
    info["ceiling_height"] = float(np.median(c_pts @ g_n - g_d))
    return ground, ceiling, info


def _histogram(values: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = float(values.min()), float(values.max())
    nbins = max(int(math.ceil((hi - lo) / width)), 1)
    return np.histogram(values, bins=nbins, range=(lo, lo + nbins * width))


# ---------------------------------------------------------------------------- band


def height_band(xyz: np.ndarray, ground: Plane, config: BandConfig | None = None) -> np.ndarray:
    """Mask of points with ``min_height < h ≤ max_height`` above the ground plane."""
    cfg = config or BandConfig()
    h = ground.height(xyz)
    return (h > cfg.min_height) & (h <= cfg.max_height)


# ---------------------------------------------------------------------------- denoise


def column_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of an (N, D) array, one column at a time: numpy reduces the first
    axis of a narrow array in steps of D elements, 10–20 × slower here for D = 2 or 3."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)``, as :func:`column_min`."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


def voxel_keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64: each point's voxel (cubes of ``voxel`` from the points' lower corner) as
    one flat key; equal keys, same voxel."""
    ijk = np.floor((xyz - column_min(xyz)) / voxel).astype(np.int64)
    dims = column_max(ijk) + 1
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def voxel_downsample(xyz: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroid of each occupied voxel and each point's voxel index (one sort)."""
    _, inverse, counts = np.unique(voxel_keys(xyz, voxel), return_inverse=True, return_counts=True)
    centroids = np.stack(
        [np.bincount(inverse, weights=xyz[:, i], minlength=len(counts)) for i in range(3)], 1
    ) / counts[:, None]
    return centroids, inverse


def detect_outliers(points: np.ndarray, config: DenoiseConfig | None = None,
                    ) -> tuple[np.ndarray, dict]:
    """SOR and ROR on ``points`` (the downsampled copy); mask of outliers and counts.

    SOR follows Open3D's ``remove_statistical_outlier``: mean distance to the k nearest
    neighbours (the point itself included), outlier above μ + ratio·σ over the cloud. ROR
    follows ``remove_radius_outlier`` (0.20 keeps a point when more than ``nb_points``
    points, itself included, lie within the radius): outlier with fewer than
    ``ror_min_points`` *other* points within ``ror_radius``, tested as "the
    ``ror_min_points``-th nearest other point lies farther than the radius" — the same
    answer, much faster than counting (NOTES.md). Both come from one kNN query; the tests
    check both against Open3D.
    """
    cfg = config or DenoiseConfig()
    m = len(points)
    outlier = np.zeros(m, dtype=bool)
    counts = {"sor": 0, "ror": 0}
    if m == 0:
        return outlier, counts
    k = min(max(cfg.sor_neighbors if cfg.sor else 1, cfg.ror_min_points + 1 if cfg.ror else 1), m)
    dist = cKDTree(points).query(points, k=k, workers=-1)[0].reshape(m, k) if k > 1 else None
    if cfg.sor and dist is not None:
        mean_d = dist[:, : cfg.sor_neighbors].mean(axis=1)
        sor_out = mean_d > mean_d.mean() + cfg.sor_std_ratio * mean_d.std(ddof=1)  # as Open3D
        counts["sor"] = int(sor_out.sum())
        outlier |= sor_out
    if cfg.ror:
        if cfg.ror_min_points >= m:
            ror_out = np.ones(m, dtype=bool)
        else:
            ror_out = dist[:, cfg.ror_min_points] > cfg.ror_radius
        counts["ror"] = int(ror_out.sum())
        outlier |= ror_out
    return outlier, counts


def near_outliers(points: np.ndarray, outliers: np.ndarray, radius: float, *,
                  voxel_of: np.ndarray | None = None, centroids: np.ndarray | None = None,
                  voxel_size: float | None = None) -> np.ndarray:
    """Mask of ``points`` within ``radius`` of any of ``outliers`` (paper Eq. 1's set).

    One bulk KD-tree query of the points against a tree of the outliers. With the voxel
    map (``voxel_of`` per point, the voxel ``centroids`` and ``voxel_size``), only points
    whose voxel centroid lies within ``radius + voxel_size·√3`` of an outlier are queried —
    no point farther can be within ``radius`` — which skips most of a dense cloud.
    """
    near = np.zeros(len(points), dtype=bool)
    if len(outliers) == 0 or len(points) == 0:
        return near
    tree = cKDTree(outliers)
    if voxel_of is not None:
        reach = radius + voxel_size * math.sqrt(3.0)
        dv, _ = tree.query(centroids, k=1, distance_upper_bound=reach, workers=-1)
        candidates = np.flatnonzero(np.isfinite(dv)[voxel_of])
    else:
        candidates = np.arange(len(points))
    dp, _ = tree.query(points[candidates], k=1, distance_upper_bound=radius, workers=-1)
    near[candidates[dp <= radius]] = True
    return near


def denoise(xyz: np.ndarray, config: DenoiseConfig | None = None) -> tuple[np.ndarray, dict]:
    """Decoupled SOR + ROR: detect on a voxel-downsampled copy, remove near outliers densely.

    Parameters
    ----------
    xyz : (N, 3) ndarray of float64
    config : DenoiseConfig

    Returns
    -------
    keep : (N,) ndarray of bool
        False for every point within ``expansion_radius`` of a detected outlier voxel
        centroid (the complement of paper Eq. 1's set; see the module docstring).
    info : dict
        Counts (voxels, SOR/ROR outliers among them, dense points removed) and seconds.
    """
    cfg = config or DenoiseConfig()
    info: dict = {"seconds": {}}
    if len(xyz) == 0:
        info.update(voxels=0, sor_outliers=0, ror_outliers=0, outlier_voxels=0, removed=0)
        return np.ones(0, dtype=bool), info
    t0 = time.perf_counter()
    centroids, inverse = voxel_downsample(xyz, cfg.voxel_size)
    info["seconds"]["voxel"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    outlier, counts = detect_outliers(centroids, cfg)
    info["seconds"]["sor_ror"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    near = near_outliers(xyz, centroids[outlier], cfg.expansion_radius, voxel_of=inverse,
                         centroids=centroids, voxel_size=cfg.voxel_size)
    info["seconds"]["map_back"] = time.perf_counter() - t0
    info.update(voxels=len(centroids), sor_outliers=counts["sor"], ror_outliers=counts["ror"],
                outlier_voxels=int(outlier.sum()), removed=int(near.sum()))
    return ~near, info


# ---------------------------------------------------------------------------- stage


def preprocess(cloud: PointCloud, config: PreprocessConfig | None = None,
               ) -> tuple[PointCloud, PreprocessRecord]:
    """Planes → height band → decoupled denoising.

    Parameters
    ----------
    cloud : PointCloud
        The scan (not modified).
    config : PreprocessConfig

    Returns
    -------
    cleaned : PointCloud
        The kept points with their original indices and attributes.
    record : PreprocessRecord
        Planes, counts removed per step and seconds per step.
    """
    cfg = config or PreprocessConfig()
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    ground, ceiling, info = fit_boundary_planes(cloud.xyz, cfg.planes)
    seconds["planes"] = time.perf_counter() - t0
    report("preprocess", 1, 3)

    t0 = time.perf_counter()
    in_band = height_band(cloud.xyz, ground, cfg.band)
    h = ground.height(cloud.xyz)
    band_idx = np.flatnonzero(in_band)
    seconds["band"] = time.perf_counter() - t0
    report("preprocess", 2, 3)

    keep_band, dinfo = denoise(cloud.xyz[band_idx], cfg.denoise)
    for key, s in dinfo["seconds"].items():
        seconds[f"denoise_{key}"] = s
    kept = band_idx[keep_band]
    cleaned = cloud.subset(kept)
    report("preprocess", 3, 3)
    seconds["total"] = time.perf_counter() - t_all
    counts = {
        "input": len(cloud),
        "ground_and_below": int(np.count_nonzero(h <= cfg.band.min_height)),
        "above_band": int(np.count_nonzero(h > cfg.band.max_height)),
        # ... of them kept aside for the roofs of vehicles taller than the band (above_band())
        "above_band_for_roofs": int(np.count_nonzero((h > cfg.band.max_height)
                                                     & (h <= _roof_top(info.get("ceiling_height"), cfg.band)))),
        "band": len(band_idx),
        "voxels": dinfo["voxels"],
        "sor_outlier_voxels": dinfo["sor_outliers"],
        "ror_outlier_voxels": dinfo["ror_outliers"],
        "outlier_voxels": dinfo["outlier_voxels"],
        "denoise_removed": dinfo["removed"],
        "output": len(cleaned),
    }
    record = PreprocessRecord(origin=tuple(cloud.origin.tolist()), ground=ground, ceiling=ceiling,
                              ceiling_height=info.get("ceiling_height"),
                              band=(cfg.band.min_height, cfg.band.max_height),
                              roof_top=_roof_top(info.get("ceiling_height"), cfg.band), tilt_deg=info["tilt_deg"], counts=counts,
                              seconds={k: round(v, 4) for k, v in seconds.items()})
    return cleaned, record


def outlier_rows(cloud: PointCloud, cleaned: PointCloud, record: PreprocessRecord,
                 band: BandConfig | None = None) -> np.ndarray:
    """Rows of ``cloud`` that were in the height band but removed as noise."""
    in_band = height_band(cloud.xyz, record.ground, band or BandConfig())
    kept = np.zeros(len(cloud), dtype=bool)
    kept[np.searchsorted(cloud.index, cleaned.index)] = True
    return np.flatnonzero(in_band & ~kept)


def above_band(cloud: PointCloud, record: PreprocessRecord, band: BandConfig | None = None) -> np.ndarray:
    """Rows of ``cloud`` above the height band and below the ceiling by
    ``band.roof_clearance`` (up to ``band.roof_max_height`` where no ceiling was found):
    where the roofs of vehicles taller than the band are. Nothing of them is segmented;
    each accepted vehicle takes back its own (:func:`.instances.lift_and_filter`)."""
    cfg = band or BandConfig()
    h = record.ground.height(cloud.xyz)
    return np.flatnonzero((h > cfg.max_height) & (h <= _roof_top(record.ceiling_height, cfg)))


def _roof_top(ceiling_height: float | None, band: BandConfig) -> float:
    return band.roof_max_height if ceiling_height is None else ceiling_height - band.roof_clearance
