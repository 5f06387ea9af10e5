"""Metrics: instance segmentation against ground truth (the paper's completion metrics
join this module with the completion stage)."""

from __future__ import annotations

import numpy as np

from .geometry import pca_normals


def instance_scores(predicted: list[np.ndarray], truth: np.ndarray, *,
                    domain: np.ndarray | None = None, iou_threshold: float = 0.5,
                    min_truth_points: int = 100) -> dict:
    """Instance precision, recall and mean IoU over scan points.

    Parameters
    ----------
    predicted : list of (K_i,) int arrays
        Scan-point indices of each predicted instance (may overlap).
    truth : (N,) int array
        Per scan point: vehicle id ≥ 0, or negative for background/outlier.
    domain : (M,) int array, optional
        Scan points that were segmented (e.g. those that survived preprocessing); truth
        instances are measured inside it. All points when None.
    iou_threshold : float
        A prediction matches a truth instance at IoU ≥ this (0.5: matches are unique).
    min_truth_points : int
        Truth vehicles with fewer points in the domain are not counted (nothing to find).

    Returns
    -------
    dict
        precision, recall, mean_iou (over matches), tp, fp, fn, n_predicted, n_truth, and
        ``matches``: list of (predicted index, truth id, IoU).
    """
    truth = np.asarray(truth)
    in_domain = np.ones(len(truth), bool) if domain is None else np.zeros(len(truth), bool)
    if domain is not None:
        in_domain[np.asarray(domain)] = True
    t_dom = np.where(in_domain, truth, -1)
    n_ids = int(truth.max()) + 1 if len(truth) and truth.max() >= 0 else 0
    t_size = np.bincount(t_dom[t_dom >= 0], minlength=n_ids)
    counted = np.flatnonzero(t_size >= min_truth_points)
    p_size = np.array([len(p) for p in predicted], dtype=np.int64)
    if predicted and n_ids:
        pid = np.repeat(np.arange(len(predicted)), p_size)
        pts = np.concatenate(predicted).astype(np.int64)
        tl = t_dom[pts]
        ok = tl >= 0
        inter = np.bincount(pid[ok] * n_ids + tl[ok], minlength=len(predicted) * n_ids)
        inter = inter.reshape(len(predicted), n_ids)
    else:
        inter = np.zeros((len(predicted), n_ids), np.int64)
    union = p_size[:, None] + t_size[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    matches = []
    used_p, used_t = set(), set()
    for flat in np.argsort(-iou, axis=None):
        p, t = divmod(int(flat), max(n_ids, 1))
        if iou[p, t] < iou_threshold:
            break
        if p in used_p or t in used_t or t not in set(counted.tolist()):
            continue
        used_p.add(p)
        used_t.add(t)
        matches.append((p, t, float(iou[p, t])))
    tp = len(matches)
    n_pred, n_truth = len(predicted), len(counted)
    return {
        "precision": tp / n_pred if n_pred else 1.0,
        "recall": tp / n_truth if n_truth else 1.0,
        "mean_iou": float(np.mean([m[2] for m in matches])) if matches else 0.0,
        "tp": tp, "fp": n_pred - tp, "fn": n_truth - tp,
        "n_predicted": n_pred, "n_truth": n_truth, "matches": matches,
    }


# ----------------------------------------------------------------- completion metrics
#
# The paper's eight (§Evaluation Metrics) plus ground-truth ones. Neighbourhood sizes,
# bins and sample counts are not given in the paper; ours are documented per function.
# Distances are in the units of the inputs (the paper reports canonical, unit-extent
# clouds; GenPC reports CD-L1 ×100).


def _nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point of ``a`` to its nearest neighbour in ``b``."""
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a, k=1, workers=-1)[0]


def chamfer(generated: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """The paper's Chamfer L1 and L2 over Λ, the union of both directions' NN distances:
    d_L1 = E_Λ|d|, d_L2 = sqrt(E_Λ d²)."""
    lam = np.concatenate([_nn(generated, reference), _nn(reference, generated)])
    return float(np.mean(np.abs(lam))), float(np.sqrt(np.mean(lam**2)))


def chamfer_l1_genpc(generated: np.ndarray, reference: np.ndarray) -> float:
    """GenPC's CD-L1: (mean NN distance gen→ref + mean ref→gen) / 2 (NOTES.md)."""
    return float((_nn(generated, reference).mean() + _nn(reference, generated).mean()) / 2)


def fscore(generated: np.ndarray, reference: np.ndarray, tau: float) -> dict:
    """F-score at ``tau`` with accuracy (mean gen→ref) and completeness (mean ref→gen)."""
    d_gr, d_rg = _nn(generated, reference), _nn(reference, generated)
    p, r = float(np.mean(d_gr <= tau)), float(np.mean(d_rg <= tau))
    return {"fscore": 2 * p * r / (p + r) if p + r else 0.0, "precision": p, "recall": r,
            "accuracy": float(d_gr.mean()), "completeness": float(d_rg.mean())}


def _equal_samples(a: np.ndarray, b: np.ndarray, n: int, seed: int):
    rng = np.random.default_rng(seed)
    n = min(n, len(a), len(b))
    return a[rng.choice(len(a), n, replace=False)], b[rng.choice(len(b), n, replace=False)]


def emd(generated: np.ndarray, reference: np.ndarray, *, n: int = 1024, seed: int = 0) -> float:
    """Earth mover's distance between equally sampled sets (n points each, without
    replacement): mean ‖x − φ(x)‖ under the optimal bijection φ, solved exactly
    (Hungarian algorithm, scipy ``linear_sum_assignment``)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    a, b = _equal_samples(generated, reference, n, seed)
    cost = cdist(a, b)
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].mean())


def sinkhorn(generated: np.ndarray, reference: np.ndarray, *, n: int = 1024, reg: float = 0.01,
             seed: int = 0) -> float:
    """Sinkhorn distance Σ P_ij ‖x_i − y_j‖ of the entropy-regularised plan (POT, uniform
    weights) between equally sampled sets; ``reg`` in distance units (0.01: unit-scale
    clouds)."""
    import ot
    from scipy.spatial.distance import cdist

    a, b = _equal_samples(generated, reference, n, seed)
    cost = cdist(a, b)
    w = np.full(len(a), 1.0 / len(a))
    # plain Sinkhorn is ~70× faster than POT's log-domain solver here and agrees with it
    # while cost/reg stays far from float64 underflow; if not, the stabilised solver, and if
    # that fails too (cost/reg ~1e4 makes both NaN), the log-domain one
    for method in ("sinkhorn", "sinkhorn_stabilized", "sinkhorn_log"):
        plan = ot.sinkhorn(w, w, cost, reg, method=method, numItermax=1000, stopThr=1e-7, warn=False)
        value = float(np.sum(plan * cost))
        if np.isfinite(value) and plan.sum() >= 0.99:
            break
    return value


def kl_occupancy(reference: np.ndarray, generated: np.ndarray, *, bins: int = 32,
                 eps: float = 1e-8) -> float:
    """D_KL(H_r ‖ H_g) of 3-D occupancy histograms over the common bounding box
    (``bins`` per axis, each histogram normalised to sum 1; ε in the denominator as in
    the paper)."""
    both = np.concatenate([reference, generated])
    lo, hi = both.min(axis=0), both.max(axis=0)
    hi = np.where(hi > lo, hi, lo + 1e-9)
    edges = [np.linspace(lo[i], hi[i], bins + 1) for i in range(3)]
    hr = np.histogramdd(reference, bins=edges)[0].ravel()
    hg = np.histogramdd(generated, bins=edges)[0].ravel()
    hr, hg = hr / hr.sum(), hg / hg.sum()
    m = hr > 0
    return float(np.sum(hr[m] * np.log(hr[m] / (hg[m] + eps))))


def _knn(points: np.ndarray, k: int):
    from scipy.spatial import cKDTree

    k = min(k, len(points))
    return cKDTree(points).query(points, k=k, workers=-1)


def surface_smoothness(points: np.ndarray, *, k: int = 16) -> float:
    """Mean |(p_i − μ_i) · n_i| with μ_i, n_i the centroid and normal (smallest principal
    axis) of p_i's k nearest neighbours (itself included)."""
    _, idx = _knn(points, k)
    normals, mu = pca_normals(points, idx)
    return float(np.mean(np.abs(np.einsum("ni,ni->n", points - mu, normals))))


def density_cv(points: np.ndarray, *, k: int = 16, eps: float = 1e-12) -> float:
    """σ_ρ / (μ_ρ + ε) of the local density ρ_i = k / (4/3 π r_k³), r_k the distance to the
    k-th nearest neighbour."""
    dist, _ = _knn(points, k + 1)
    r = np.maximum(dist[:, -1], 1e-12)
    rho = k / (4.0 / 3.0 * np.pi * r**3)
    return float(rho.std() / (rho.mean() + eps))


def voxel_coverage(points: np.ndarray, *, grid: int = 32) -> float:
    """Share of occupied voxels in the bounding box cut into cubic voxels of edge
    (largest extent / ``grid``)."""
    lo = points.min(axis=0)
    size = float(np.ptp(points, axis=0).max()) / grid
    if size <= 0:
        return 1.0
    dims = np.maximum(np.ceil(np.ptp(points, axis=0) / size).astype(np.int64), 1)
    ijk = np.minimum(np.floor((points - lo) / size).astype(np.int64), dims - 1)
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    return float(len(np.unique(key)) / np.prod(dims))


def no_reference_metrics(points: np.ndarray) -> dict:
    return {"surface_smoothness": surface_smoothness(points), "density_cv": density_cv(points),
            "voxel_coverage": voxel_coverage(points)}


def reference_metrics(generated: np.ndarray, reference: np.ndarray) -> dict:
    """The paper's distribution metrics of completed (P_g) vs observed/reference (P_r)."""
    l1, l2 = chamfer(generated, reference)
    return {"kl": kl_occupancy(reference, generated), "emd": emd(generated, reference),
            "sinkhorn": sinkhorn(generated, reference), "chamfer_l1": l1, "chamfer_l2": l2}


def uniform_resample(points: np.ndarray, n: int = 16384) -> np.ndarray:
    """About ``n`` points spread evenly over ``points``: one per cell of a voxel grid whose
    edge is searched (bisection) so that the occupied cells number ≈ n. Stands in for the
    farthest-point sampling to 16 384 points that GenPC evaluates on (NOTES.md), at a
    fraction of its cost; clouds with ≤ n points come back unchanged."""
    if len(points) <= n:
        return points
    lo = points.min(axis=0)
    ext = float(np.ptp(points, axis=0).max())

    def pick(size):
        key = np.floor((points - lo) / size).astype(np.int64)
        dims = key.max(axis=0) + 1
        flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        _, first = np.unique(flat, return_index=True)
        return first

    a, b = ext / 2000, ext / 4
    for _ in range(18):
        mid = np.sqrt(a * b)
        if len(pick(mid)) > n:
            a = mid
        else:
            b = mid
    return points[np.sort(pick(b))]
