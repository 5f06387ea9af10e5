"""GenPC stage 4, geometry-preserving fusion: the generated object aligned to the partial,
then merged so that every observed point stays and generated points fill only where the
partial has none.

GenPC's ``reg_xyz.py`` (liannuaa/GenPC, MIT; NOTES.md): yaw starts × isotropic scales over
[0.8, 1.5] with point-to-point ICP of the partial onto the generated cloud, the cost being
the one-sided Chamfer partial→generated plus 0.5 × generated→partial; then a per-axis
scale grid over [0.8, 1.2]³ with ICP; then generated points within 1 cm of the partial are
dropped, the rest merged, outliers removed. The paper's Eq. 3 adds a colour term
(β·CD_rgb: the partial coloured from the generated image, compared with the colours of
its nearest generated points); the released code has β = 0.

Two departures, both measured on synthetic partials fed their own true surface
(tests/zvec_core/test_genpc.py): the generated→partial term is off by default (weight 0,
GenPC 0.5) — it shrinks a car seen from one side onto the side seen — and the per-axis
scales pay ``axis_prior`` × Σ log² s, so that an axis the partial does not pin down keeps
the generated shape's proportions instead of whichever grid value comes first.

What the canonical frame gives that GenPC's search has to find: the partial is Y-up with
its length along x, and the ground under it is known. So the generated object is turned
Y-up, its long horizontal axis laid along x by PCA, and each start places it on the
ground with its box at either end or the middle of the partial's along x and z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ...config import GenPCFusionConfig

_UP = {"x": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),  # x → y
       "y": np.eye(3),
       "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])}  # z → y


def to_y_up(points: np.ndarray, up_axis: str) -> np.ndarray:
    """``points`` rotated (proper rotation) so that ``up_axis`` becomes +y."""
    return np.asarray(points, dtype=np.float64) @ _UP[up_axis].T


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def lay_along_x(points: np.ndarray) -> np.ndarray:
    """Y-up ``points`` turned about y so that their long horizontal axis (PCA of x, z) is
    x, centred on their box, scaled to a unit longest side."""
    p = np.asarray(points, dtype=np.float64)
    xz = p[:, [0, 2]] - p[:, [0, 2]].mean(axis=0)
    _, vecs = np.linalg.eigh(xz.T @ xz)
    major = vecs[:, -1]
    p = p @ _yaw(np.degrees(np.arctan2(major[1], major[0]))).T  # major → +x
    lo, hi = p.min(axis=0), p.max(axis=0)
    return (p - (lo + hi) / 2) / max(float(np.max(hi - lo)), 1e-12)


@dataclass
class Fusion:
    """The generated points fusion adds (canonical frame) and how it placed them."""

    points: np.ndarray  # (M, 3)
    colours: np.ndarray  # (M, 3) in [0, 1]
    confidence: np.ndarray  # (M,) float32 in [0, 1]
    transform: np.ndarray  # (4, 4): lay_along_x(to_y_up(generated)) → canonical (incl. per-axis scale)
    info: dict = field(default_factory=dict)


def _homogeneous(linear: np.ndarray, shift: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = linear, shift
    return m


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def _thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per ``voxel`` cell (the first), for the search's small clouds."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


class _Scorer:
    """GenPC's alignment cost of a placed generated cloud: mean partial→generated distance
    + ``inverse_weight`` × mean generated→partial (of the generated points near the
    partial's box) + ``colour_weight`` × mean colour distance (L1 / 3) of coloured partial
    points to their nearest generated point."""

    def __init__(self, partial, partial_rgb, generated, generated_rgb, config: GenPCFusionConfig):
        self.partial = partial
        self.tree = cKDTree(partial)
        self.generated, self.generated_rgb = generated, generated_rgb
        self.generated_tree = cKDTree(generated)
        # the generated→partial term counts only generated points inside the partial's box
        # (grown by the ICP reach): the far side of a car seen from one side has no partial
        # to be near, and counting it shrinks the car onto what was seen (GenPC counts all)
        self.lo = partial.min(axis=0) - config.icp_distance
        self.hi = partial.max(axis=0) + config.icp_distance
        self.rgb = partial_rgb
        self.coloured = None if partial_rgb is None else np.isfinite(partial_rgb).all(axis=1)
        self.config = config

    def __call__(self, m: np.ndarray) -> tuple[float, float]:
        """(cost, mean partial→generated distance) of the generated cloud placed by ``m``."""
        a = m[:3, :3]
        gram = a.T @ a
        s2 = gram[0, 0]
        if np.allclose(gram, s2 * np.eye(3), rtol=1e-9, atol=1e-12):
            # a turn and one scale: the partial taken into the generated cloud's frame meets
            # the same nearest points, at distances 1/s of the placed ones (no tree to build)
            d1, nn = self.generated_tree.query((self.partial - m[:3, 3]) @ np.linalg.inv(a).T)
            d1 = d1 * np.sqrt(s2)
            placed = None
        else:
            placed = _apply(m, self.generated)
            d1, nn = cKDTree(placed).query(self.partial)
        cost = float(d1.mean())
        if self.config.inverse_weight > 0:
            placed = _apply(m, self.generated) if placed is None else placed
            inside = placed[((placed >= self.lo) & (placed <= self.hi)).all(axis=1)]
            cost += self.config.inverse_weight * (self.tree.query(inside)[0].mean() if len(inside) else 0.0)
        if (self.config.colour_weight > 0 and self.generated_rgb is not None and self.coloured is not None
                and self.coloured.any()):
            c = self.coloured
            cost += self.config.colour_weight * float(np.abs(self.rgb[c] - self.generated_rgb[nn[c]]).mean())
        return cost, float(d1.mean())


def _icp(source: np.ndarray, target: np.ndarray, distance: float) -> np.ndarray:
    """(4, 4) point-to-point ICP transform taking ``source`` onto ``target`` (Open3D)."""
    import open3d as o3d

    def cloud(p):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))

    res = o3d.pipelines.registration.registration_icp(
        cloud(source), cloud(target), distance, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
    return np.asarray(res.transformation)


def _placements(partial: np.ndarray, size: np.ndarray, ground: float | None) -> list[np.ndarray]:
    """Centres of a box of ``size`` standing on the ground (or on the partial's lowest point),
    at the partial's low end, middle or high end along x and along z."""
    lo, hi = partial.min(axis=0), partial.max(axis=0)
    floor = lo[1] if ground is None else ground
    y = floor + size[1] / 2
    out = []
    for ax in ((lo[0] + size[0] / 2), (lo[0] + hi[0]) / 2, (hi[0] - size[0] / 2)):
        for az in ((lo[2] + size[2] / 2), (lo[2] + hi[2]) / 2, (hi[2] - size[2] / 2)):
            out.append(np.array([ax, y, az]))
    return out


def align(partial: np.ndarray, generated: np.ndarray, config: GenPCFusionConfig, *,
          partial_rgb: np.ndarray | None = None, generated_rgb: np.ndarray | None = None,
          ground: float | None = None) -> tuple[np.ndarray, dict]:
    """The (4, 4) transform placing ``generated`` (Y-up, laid along x: :func:`lay_along_x`)
    on the canonical ``partial``, and the search's figures."""
    cfg = config
    # ICP on clouds thinned to icp_voxel; costs on the generated cloud thinned 3× finer
    # (a partial point's distance to a cloud of spacing h is ~h/3 even when exactly placed)
    pi, gi, fi = _thin(partial, cfg.icp_voxel), _thin(generated, cfg.icp_voxel), _thin(generated, cfg.icp_voxel / 3)
    p, g, fine = partial[pi], generated[gi], generated[fi]
    g_rgb = None if generated_rgb is None else generated_rgb[fi]
    p_rgb = None if partial_rgb is None else partial_rgb[pi]
    score = _Scorer(p, p_rgb, fine, g_rgb, cfg)
    best = (np.inf, None, None)
    span = g.max(axis=0) - g.min(axis=0)

    def consider(m0: np.ndarray, label: dict, penalty: float = 0.0):
        nonlocal best
        placed = _apply(m0, g)
        fix = np.linalg.inv(_icp(p, placed, cfg.icp_distance))  # ICP moves the partial; undo on the generated
        m = fix @ m0
        cost, fit = score(m)
        cost += penalty
        if cost < best[0]:
            best = (cost, m, {**label, "fit": fit, "cost": cost})

    lo_s, hi_s, n_s = cfg.scales
    starts = []
    for k in range(cfg.yaw_starts):
        yaw = 360.0 * k / cfg.yaw_starts
        rot = _yaw(yaw)
        size = np.abs(rot) @ span
        for s in np.linspace(lo_s, hi_s, int(n_s)):
            for centre in _placements(partial, s * size, ground):
                m0 = _homogeneous(s * rot, centre)
                starts.append((score(m0)[0], m0, {"yaw_deg": yaw, "scale": float(s)}))
    # ICP from the most promising starts only (their cost before ICP; a few ms each)
    starts.sort(key=lambda t: t[0])
    for _, m0, label in starts[: cfg.icp_starts]:
        consider(m0, label)
    coarse = best[1]
    lo_a, hi_a, n_a = cfg.axis_scales
    grid = np.linspace(lo_a, hi_a, int(n_a))
    centre = _apply(coarse, g).mean(axis=0)
    for sx in grid:
        for sy in grid:
            for sz in grid:
                stretch = np.diag([sx, sy, sz])  # along the canonical axes, about the placed centre
                m0 = _homogeneous(stretch, centre - stretch @ centre) @ coarse
                consider(m0, {**best[2], "axis_scales": [float(sx), float(sy), float(sz)]},
                         penalty=cfg.axis_prior * float(np.sum(np.log([sx, sy, sz]) ** 2)))
    info = {k: v for k, v in best[2].items()}
    info.setdefault("axis_scales", [1.0, 1.0, 1.0])
    m = refine(p, fine, best[1], cfg)
    cost, fit = score(m)
    if cost < best[0]:
        return m, {**info, "cost": cost, "fit": fit, "refined": True}
    return best[1], {**info, "refined": False}


def refine(partial: np.ndarray, generated: np.ndarray, m: np.ndarray, config: GenPCFusionConfig,
           iterations: int = 20, ridge: float = 1e-3) -> np.ndarray:
    """``m`` refined by alternating a rigid step (Kabsch on the nearest pairs within
    ``icp_distance``) and a per-axis scale step (least squares, pulled towards 1 by
    ``ridge`` × the pair count, so that an axis the partial does not span — a side view's
    width — keeps its scale): the grids' steps of 7 % and 10 % made continuous."""
    for _ in range(iterations):
        placed = _apply(m, generated)
        d, nn = cKDTree(placed).query(partial, distance_upper_bound=config.icp_distance)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            break
        p, q = partial[ok], placed[nn[ok]]
        pc, qc = p.mean(axis=0), q.mean(axis=0)
        u, _, vt = np.linalg.svd((q - qc).T @ (p - pc))
        flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        r = (u @ flip @ vt).T  # the rotation taking q's spread onto p's (Kabsch)
        q = (q - qc) @ r.T
        y = p - pc
        n = len(p)
        scale = (np.sum(q * y, axis=0) + ridge * n) / (np.sum(q * q, axis=0) + ridge * n)
        # q ↦ scale · r (q − qc) + pc
        m = _homogeneous(np.diag(scale) @ r, pc - np.diag(scale) @ r @ qc) @ m
    return m


def fuse(partial: np.ndarray, generated: np.ndarray, config: GenPCFusionConfig, *,
         partial_rgb: np.ndarray | None = None, generated_rgb: np.ndarray | None = None,
         up_axis: str = "y", ground: float | None = None, seed: int = 0) -> Fusion:
    """Align the generated cloud (its own frame, ``up_axis`` up) to the canonical partial
    and keep what fills the partial's gaps.

    Parameters
    ----------
    partial : (N, 3) ndarray of float64
        The canonical partial (Y-up, length along x). Never changed; the caller keeps it.
    generated : (P, 3) ndarray
        The image-to-3D model's points in its own frame and scale.
    partial_rgb, generated_rgb : (N, 3), (P, 3) ndarray in [0, 1], optional
        Colours for paper Eq. 3's colour term (NaN rows of ``partial_rgb``: not coloured).
    ground : float, optional
        Canonical y of the ground: the object stands on it; nothing is added below it.

    Returns
    -------
    Fusion
        Only the generated points to add: farther than ``merge_radius`` from every partial
        point, above the ground, not statistical outliers, at most ``max_generated``.
    """
    cfg = config
    partial = np.asarray(partial, dtype=np.float64)
    laid = lay_along_x(to_y_up(generated, up_axis))
    m, info = align(partial, laid, cfg, partial_rgb=partial_rgb, generated_rgb=generated_rgb, ground=ground)
    placed = _apply(m, laid)
    rgb = np.full((len(placed), 3), 0.5) if generated_rgb is None else np.asarray(generated_rgb, float)
    d, _ = cKDTree(partial).query(placed)
    keep = d > cfg.merge_radius
    if ground is not None:
        keep &= placed[:, 1] >= ground
    keep &= ~_outliers(partial, placed, keep, cfg)
    idx = np.flatnonzero(keep)
    if len(idx) > cfg.max_generated:
        idx = np.sort(np.random.default_rng(seed).choice(idx, cfg.max_generated, replace=False))
    quality = float(np.clip(1.0 - info["fit"] / cfg.icp_distance, 0.0, 1.0))
    confidence = (quality * np.exp(-d[idx] / cfg.confidence_scale)).astype(np.float32)
    info.update(generated_points=int(len(placed)), added=int(len(idx)), quality=quality)
    return Fusion(placed[idx], rgb[idx], confidence, m, info)


def _outliers(partial: np.ndarray, placed: np.ndarray, candidates: np.ndarray,
              config: GenPCFusionConfig) -> np.ndarray:
    """(P,) bool: candidate generated points that are statistical outliers of the fused
    cloud (mean distance to ``sor_k`` neighbours above mean + ``sor_std`` · std; Open3D's
    ``remove_statistical_outlier`` rule). Measured points are never removed."""
    union = np.concatenate([partial, placed[candidates]])
    k = min(config.sor_k, len(union) - 1)
    out = np.zeros(len(placed), bool)
    if k < 1:
        return out
    d, _ = cKDTree(union).query(union, k=k + 1)
    mean = d[:, 1:].mean(axis=1)
    bad = mean > mean.mean() + config.sor_std * mean.std()
    out[np.flatnonzero(candidates)] = bad[len(partial):]
    return out
