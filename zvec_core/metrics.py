"""Metrics: instance segmentation against ground truth (the paper's completion metrics
join this module with the completion stage)."""

from __future__ import annotations

import numpy as np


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
