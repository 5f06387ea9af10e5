"""Completion metrics against independent references (scipy, POT, brute force) and invariants."""

from __future__ import annotations

import itertools

import numpy as np
import ot
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from zvec_core import metrics as M


def test_chamfer_matches_brute_force(rng):
    a, b = rng.random((300, 3)), rng.random((200, 3)) + 0.1
    d = cdist(a, b)
    lam = np.concatenate([d.min(1), d.min(0)])
    l1, l2 = M.chamfer(a, b)
    assert l1 == pytest.approx(lam.mean()) and l2 == pytest.approx(np.sqrt((lam**2).mean()))
    assert M.chamfer(a, b) == pytest.approx(M.chamfer(b, a))  # symmetric
    assert M.chamfer(a, a) == (0.0, 0.0)
    assert M.chamfer_l1_genpc(a, b) == pytest.approx((d.min(1).mean() + d.min(0).mean()) / 2)


def test_emd_is_exact(rng):
    a, b = rng.random((6, 3)), rng.random((6, 3))
    d = cdist(a, b)
    best = min(np.mean(d[np.arange(6), list(p)]) for p in itertools.permutations(range(6)))
    assert M.emd(a, b) == pytest.approx(best)
    a, b = rng.random((200, 3)), rng.random((200, 3))
    w = np.full(200, 1 / 200)
    assert M.emd(a, b) == pytest.approx(ot.emd2(w, w, cdist(a, b)))  # POT's exact solver
    assert M.emd(a, a) == 0.0


def test_sinkhorn_matches_pot_and_approaches_emd(rng):
    a, b = rng.random((150, 3)), rng.random((150, 3)) + [0.3, 0, 0]
    w = np.full(150, 1 / 150)
    cost = cdist(a, b)
    plan = ot.sinkhorn(w, w, cost, 0.05, method="sinkhorn_log", numItermax=5000, stopThr=1e-10)
    assert M.sinkhorn(a, b, reg=0.05) == pytest.approx(np.sum(plan * cost), rel=1e-4)
    exact = M.emd(a, b)
    assert M.sinkhorn(a, b, reg=0.005) == pytest.approx(exact, rel=0.05)
    assert M.sinkhorn(a, b, reg=0.005) >= exact - 1e-9  # a transport plan costs at least the optimum


def test_kl_occupancy(rng):
    a = rng.random((5000, 3))
    assert M.kl_occupancy(a, a) == pytest.approx(0.0, abs=1e-4)  # ε in the denominator: not exactly 0
    b = rng.random((5000, 3)) * [1, 1, 0.5]
    kl = M.kl_occupancy(a, b)
    assert kl > 0.5  # half the reference's cells are empty in b
    near = a + rng.normal(0, 0.01, a.shape)
    assert 0 <= M.kl_occupancy(a, near) < kl
    # brute force on a 2-bin grid
    r = np.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9], [0.9, 0.9, 0.8]])
    g = np.array([[0.1, 0.1, 0.1], [0.1, 0.2, 0.1], [0.9, 0.9, 0.9]])
    hr = np.array([1, 2]) / 3
    hg = np.array([2, 1]) / 3
    want = np.sum(hr * np.log(hr / (hg + 1e-8)))
    assert M.kl_occupancy(r, g, bins=2) == pytest.approx(want)


def test_no_reference_metrics_behave(rng):
    xy = rng.random((4000, 2))
    plane = np.c_[xy, np.zeros(4000)]
    assert M.surface_smoothness(plane) < 1e-9
    s1 = M.surface_smoothness(plane + [0, 0, 1] * rng.normal(0, 0.002, (4000, 1)))
    s2 = M.surface_smoothness(plane + [0, 0, 1] * rng.normal(0, 0.01, (4000, 1)))
    assert 0 < s1 < s2  # monotone in noise
    g = np.stack(np.meshgrid(*[np.arange(20)] * 2), -1).reshape(-1, 2) * 0.05
    grid = np.c_[g, np.zeros(len(g))]
    clustered = np.concatenate([grid[:200], grid[:200] * 0.1])
    assert M.density_cv(grid) < 0.3 < M.density_cv(clustered)
    cube = np.stack(np.meshgrid(*[np.arange(32) + 0.5] * 3), -1).reshape(-1, 3)
    assert M.voxel_coverage(cube) == pytest.approx(1.0)
    slanted = np.c_[cube[:, :2], cube[:, 0]]  # the plane z = x inside its cubic box
    assert M.voxel_coverage(slanted) == pytest.approx(1 / 32, rel=0.05)


def test_fscore(rng):
    a = rng.random((1000, 3))
    f = M.fscore(a, a, 0.01)
    assert f["fscore"] == 1.0 and f["accuracy"] == 0.0
    assert M.fscore(a + [1, 0, 0], a, 0.05)["fscore"] < M.fscore(a + [0.02, 0, 0], a, 0.05)["fscore"]
    assert M.fscore(a[:500], a, 0.001)["recall"] == pytest.approx(0.5, abs=0.02)


def test_instance_scores_against_hand_counts():
    truth = np.array([0, 0, 0, 0, 1, 1, 1, -1, -1, 2])
    preds = [np.array([0, 1, 2]), np.array([4, 5, 6, 7]), np.array([7, 8, 9])]  # last: IoU 1/3
    s = M.instance_scores(preds, truth, min_truth_points=1)
    assert s["tp"] == 2 and s["fp"] == 1 and s["fn"] == 1
    ious = sorted(m[2] for m in s["matches"])
    assert ious == pytest.approx([0.75, 0.75])
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == pytest.approx(2 / 3)
    # a domain that excludes a vehicle's points changes what counts
    s2 = M.instance_scores(preds, truth, domain=np.arange(9), min_truth_points=1)
    assert s2["n_truth"] == 2

    assert s2["fn"] == 0 and s2["recall"] == pytest.approx(1.0) and s2["precision"] == pytest.approx(2 / 3)
    assert s["n_predicted"] == 3 and s["mean_iou"] == pytest.approx(0.75)
    # nothing predicted, nothing true: perfect by convention, no matches
    empty = M.instance_scores([], np.full(5, -1))
    assert (empty["precision"], empty["recall"], empty["mean_iou"], empty["tp"]) == (1.0, 1.0, 0.0, 0)
    assert M.instance_scores([np.array([0, 1])], np.full(5, -1))["precision"] == 0.0
    assert M.instance_scores([], truth, min_truth_points=1)["recall"] == 0.0


def _brute_instance_scores(preds, truth, domain, thr, min_pts):
    """Sets, one pair at a time: IoU of every pair, then matched greedily by IoU."""
    dom = set(range(len(truth))) if domain is None else set(domain.tolist())
    true = {t: {i for i in dom if truth[i] == t} for t in set(truth.tolist()) if t >= 0}
    counted = {t for t, pts in true.items() if len(pts) >= min_pts}
    pairs = []
    for p, pred in enumerate(preds):
        ps = set(pred.tolist())
        for t, ts in true.items():
            inter = len(ps & ts)
            pairs.append((inter / (len(ps) + len(ts) - inter) if inter else 0.0, p, t))
    matches, used_p, used_t = [], set(), set()
    for iou, p, t in sorted(pairs, key=lambda x: -x[0]):
        if iou >= thr and p not in used_p and t not in used_t and t in counted:
            used_p.add(p), used_t.add(t), matches.append(iou)
    return len(matches), len(counted), sorted(matches)


@pytest.mark.parametrize("seed", range(6))
def test_instance_scores_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    truth = rng.integers(-1, 6, 300)
    preds = []
    for t in range(6):  # each truth found in part, with strays; some split in two
        pts = np.flatnonzero(truth == t)
        keep = pts[rng.random(len(pts)) < rng.uniform(0.3, 1.0)]
        stray = rng.choice(300, int(rng.integers(0, 20)), replace=False)
        pred = np.unique(np.concatenate([keep, stray]))
        preds += np.array_split(pred, 2) if rng.random() < 0.3 else [pred]
    domain = np.sort(rng.choice(300, 260, replace=False)) if seed % 2 else None
    thr, min_pts = (0.5, 20) if seed < 3 else (0.3, 40)
    s = M.instance_scores(preds, truth, domain=domain, iou_threshold=thr, min_truth_points=min_pts)
    tp, n_truth, ious = _brute_instance_scores(preds, truth, domain, thr, min_pts)
    assert (s["tp"], s["n_truth"], s["fp"], s["fn"]) == (tp, n_truth, len(preds) - tp, n_truth - tp)
    assert sorted(m[2] for m in s["matches"]) == pytest.approx(ious)
    assert s["precision"] == pytest.approx(tp / len(preds)) and s["recall"] == pytest.approx(tp / n_truth)
    assert s["mean_iou"] == pytest.approx(np.mean(ious) if ious else 0.0)
    for p, t, iou in s["matches"]:
        assert isinstance(p, int) and isinstance(t, int)


def test_fscore_against_brute_force(rng):
    a, b = rng.random((300, 3)), rng.random((250, 3)) + [0.05, 0, 0]
    d = cdist(a, b)
    f = M.fscore(a, b, 0.08)
    p, r = np.mean(d.min(1) <= 0.08), np.mean(d.min(0) <= 0.08)
    assert f["precision"] == pytest.approx(p) and f["recall"] == pytest.approx(r)
    assert f["fscore"] == pytest.approx(2 * p * r / (p + r))
    assert f["accuracy"] == pytest.approx(d.min(1).mean()) and f["completeness"] == pytest.approx(d.min(0).mean())
    on_tau = M.fscore(np.zeros((1, 3)), np.array([[0.5, 0, 0]]), 0.5)  # within τ includes τ
    assert on_tau["fscore"] == 1.0
    assert M.fscore(np.zeros((1, 3)), np.ones((1, 3)), 0.1)["fscore"] == 0.0


def test_emd_and_sinkhorn_on_samples(rng):
    a, b = rng.random((400, 3)), rng.random((300, 3))
    full = M.emd(a[:300], b)
    sub = [M.emd(a, b, n=120, seed=s) for s in range(3)]
    assert len(set(sub)) == 3 and full not in sub  # n points of each, drawn by the seed
    assert M.emd(a[:300], b, n=300) == full and M.emd(a[:300], b, n=299) != full
    assert M.emd(a, b, n=120, seed=1) == M.emd(a, b, n=120, seed=1)
    i = np.random.default_rng(4).choice(400, 120, replace=False)
    j = np.random.default_rng(4).choice(300, 120, replace=False)  # not the generator's own draw
    assert M.emd(a, b, n=120, seed=4) != pytest.approx(M.emd(a[i], b[j]))
    # cost/reg of ~1e4: plain and stabilised Sinkhorn both end in NaN; the log-domain one does not
    w = np.full(100, 0.01)
    far = rng.random((100, 3)) + [1.0, 0, 0]
    cost = cdist(a[:100], far)
    plan = ot.sinkhorn(w, w, cost, 2e-4, method="sinkhorn_log", numItermax=5000, stopThr=1e-10)
    value = M.sinkhorn(a[:100], far, reg=2e-4)
    assert value == pytest.approx(np.sum(plan * cost), rel=0.02)  # 1 000 iterations: within 2 %
    mid = rng.random((100, 3)) + [0.3, 0, 0]  # cost/reg ~ 300: the stabilised solver's range
    plan = ot.sinkhorn(w, w, cdist(a[:100], mid), 3e-3, method="sinkhorn_log", numItermax=5000, stopThr=1e-10)
    assert M.sinkhorn(a[:100], mid, reg=3e-3) == pytest.approx(np.sum(plan * cdist(a[:100], mid)), rel=1e-3)


def test_kl_with_empty_cells_uses_epsilon():
    r = np.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9]])
    g = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.1]])  # the reference's second cell is empty here
    want = 0.5 * np.log(0.5 / 1.0) + 0.5 * np.log(0.5 / 1e-8)
    assert M.kl_occupancy(r, g, bins=2) == pytest.approx(want)
    assert M.kl_occupancy(r, g, bins=2, eps=1e-4) == pytest.approx(0.5 * np.log(0.5 / (1 + 1e-4)) + 0.5 * np.log(0.5 / 1e-4))
    flat = np.c_[np.random.default_rng(0).random((50, 2)), np.zeros(50)]  # a zero-height box
    assert M.kl_occupancy(flat, flat) == pytest.approx(0.0, abs=1e-6)


def test_no_reference_metrics_against_brute_force(rng):
    pts = rng.random((150, 3)) * [1, 1, 0.2]
    d = cdist(pts, pts)
    order = np.argsort(d, axis=1, kind="stable")
    k = 16
    dev = []
    for i in range(len(pts)):
        nb = pts[order[i, :k]]
        w, v = np.linalg.eigh(np.cov(nb.T))
        dev.append(abs((pts[i] - nb.mean(0)) @ v[:, 0]))
    assert M.surface_smoothness(pts, k=k) == pytest.approx(np.mean(dev))
    r = np.sort(d, axis=1)[:, k]  # the k-th neighbour, itself not counted
    rho = k / (4 / 3 * np.pi * r**3)
    assert M.density_cv(pts, k=k) == pytest.approx(rho.std() / rho.mean())
    size = np.ptp(pts, axis=0).max() / 8
    dims = np.maximum(np.ceil(np.ptp(pts, axis=0) / size), 1)
    cells = {tuple(np.minimum(np.floor((p - pts.min(0)) / size), dims - 1)) for p in pts}
    assert M.voxel_coverage(pts, grid=8) == pytest.approx(len(cells) / np.prod(dims))
    assert M.voxel_coverage(np.ones((5, 3))) == 1.0  # one point, repeated: nothing to divide
    nr = M.no_reference_metrics(pts)
    assert nr == {"surface_smoothness": M.surface_smoothness(pts), "density_cv": M.density_cv(pts),
                  "voxel_coverage": M.voxel_coverage(pts)}
    b = pts + 0.01
    ref = M.reference_metrics(pts, b)
    l1, l2 = M.chamfer(pts, b)
    assert ref == {"kl": M.kl_occupancy(b, pts), "emd": M.emd(pts, b), "sinkhorn": M.sinkhorn(pts, b),
                   "chamfer_l1": l1, "chamfer_l2": l2}


def test_uniform_resample_spreads_about_n_points(rng):
    dense = np.concatenate([rng.random((20000, 3)) * [0.2, 1, 1], rng.random((5000, 3)) + [1, 0, 0]])
    out = M.uniform_resample(dense, 2000)
    assert 0.85 * 2000 <= len(out) <= 2000
    assert (cdist(out[:50], dense).min(1) == 0).all()  # a subset of the input
    assert len(np.unique(out, axis=0)) == len(out)
    # by volume, not by count: the sparse block holds 5 k of 25 k points and 1/1.2 of the space
    assert 0.75 < np.mean(out[:, 0] >= 1) < 0.9
    small = rng.random((100, 3))
    assert M.uniform_resample(small, 100) is small


def test_instance_scores_edge_cases():
    # one vehicle, id 0 (all else background): found
    truth = np.r_[np.zeros(100, int), np.full(50, -1)]
    s = M.instance_scores([np.arange(100)], truth)  # default: a truth of 100 points counts
    assert (s["tp"], s["n_truth"]) == (1, 1) and s["mean_iou"] == 1.0
    assert M.instance_scores([np.arange(99)], np.zeros(99, int))["n_truth"] == 0  # 99 points: not
    # no points at all
    assert M.instance_scores([], np.array([], int))["n_truth"] == 0
    # a one-point prediction of a one-point truth is IoU 1, above any threshold below it
    one = np.array([-1, 0, -1])
    assert M.instance_scores([np.array([1])], one, iou_threshold=0.9, min_truth_points=1)["tp"] == 1
    # an empty prediction never matches, not even a truth with no points in the domain
    s = M.instance_scores([np.array([], int)], one, domain=np.array([0, 2]), min_truth_points=0)
    assert s["tp"] == 0
    # below 0.5 a prediction may overlap two truths and a truth two predictions: each matched once
    two = np.r_[np.zeros(4, int), np.ones(4, int)]
    s = M.instance_scores([np.arange(8)], two, iou_threshold=0.3, min_truth_points=1)  # IoU 0.5 with each
    assert s["tp"] == 1 and s["precision"] == 1.0 and s["recall"] == 0.5
    s = M.instance_scores([np.arange(4), np.arange(3)], two[:4], iou_threshold=0.3, min_truth_points=1)
    assert s["tp"] == 1 and s["matches"][0][:2] == (0, 0)  # the better one


def test_documented_defaults_of_the_sampled_metrics(rng):
    """n = 1024 samples with seed 0 (EMD, Sinkhorn), reg 0.01, 32 bins, k = 16, 16 384 points."""
    a, b = rng.random((1100, 3)), rng.random((1100, 3)) + [0.1, 0, 0]
    assert M.emd(a, b) == M.emd(a, b, n=1024, seed=0) != M.emd(a, b, n=1024, seed=1)
    assert M.sinkhorn(a, b) == M.sinkhorn(a, b, n=1024, reg=0.01, seed=0)
    assert M.sinkhorn(a, b) != M.sinkhorn(a, b, n=1024, seed=1)
    assert M.emd(a[:100], b) > 0  # n is capped by the smaller cloud
    assert M.kl_occupancy(a, b) == M.kl_occupancy(a, b, bins=32) != M.kl_occupancy(a, b, bins=33)
    assert M.surface_smoothness(a) == M.surface_smoothness(a, k=16) != M.surface_smoothness(a, k=17)
    assert M.density_cv(a) == M.density_cv(a, k=16) != M.density_cv(a, k=17)
    many = rng.random((20000, 3))
    assert 0.85 * 16384 <= len(M.uniform_resample(many)) <= 16384


def test_kl_histograms_are_per_axis_over_the_common_box():
    # a flat, wide box far from the origin: each axis gets its own bins
    r = np.array([[1000.0, 5.0, 0.1], [1010.0, 5.0, 0.1], [1010.0, 6.0, 0.2]])
    g = np.array([[1000.0, 5.0, 0.1], [1000.0, 6.0, 0.1], [1010.0, 6.0, 0.2]])
    # 2 bins per axis: r fills cells (0,0,0) (1,0,0) (1,1,1); g fills (0,0,0) (0,1,0) (1,1,1)
    want = 1 / 3 * np.log((1 / 3) / (1 / 3 + 1e-8)) * 2 + 1 / 3 * np.log((1 / 3) / 1e-8)
    assert M.kl_occupancy(r, g, bins=2) == pytest.approx(want)


def test_voxel_coverage_of_a_flat_cloud_counts_one_layer():
    g = np.stack(np.meshgrid(np.arange(32) + 0.5, np.arange(32) + 0.5), -1).reshape(-1, 2)
    assert M.voxel_coverage(np.c_[g, np.zeros(len(g))]) == 1.0  # a plane in its own (flat) box


def test_uniform_resample_covers_the_cloud_everywhere(rng):
    plane = np.c_[rng.random((40000, 2)), np.zeros(40000)] + [500.0, -20.0, 3.0]  # far from the origin
    out = M.uniform_resample(plane, 400)
    assert 0.85 * 400 <= len(out) <= 400
    gap = cKDTree(out).query(plane)[0].max()
    assert gap < 3 / np.sqrt(400), gap  # every input point near a kept one (cells ~1/20 wide)


def test_the_completion_gaps_benchmark_accounts_every_true_point_to_one_region_and_fate():
    from benchmarks.gaps import REGIONS, decompose, regions

    # one true point in each region of a 4 m × 2 m × 1.5 m vehicle (its own frame)
    truth = np.array([[0.0, 0.0, 0.2], [0.0, 0.95, 0.2], [1.9, 0.0, 0.2], [1.9, 0.0, 1.0],
                      [0.0, 0.0, 1.45], [0.0, 0.99, 1.0]])
    size = (4.0, 2.0, 1.5)
    assert [REGIONS[r] for r in regions(truth, *size)] == ["under", "low side", "low end", "end", "roof", "side"]
    observed = truth[:2]  # the first two seen
    generated = np.array([truth[2] + [0.03, 0.0, 0.0],  # the bumper rebuilt, 3 cm off
                          [0.0, 0.0, 2.0]])  # and a point 55 cm above the roof
    c = decompose(truth, observed, generated, lambda p: p, size)
    assert c["seen"].tolist() == [1, 1, 0, 0, 0, 0]
    assert c["rebuilt"].tolist() == [0, 0, 1, 0, 0, 0]
    assert c["missed"].tolist() == [0, 0, 0, 1, 1, 1]
    assert c["far"].tolist() == [0, 0, 0, 1, 1, 1]  # each missed one 0.55–0.8 m from any point
    assert np.array_equal(c["seen"] + c["rebuilt"] + c["missed"], c["truth"])
    assert c["generated"].tolist() == [0, 0, 1, 0, 1, 0] and c["good"].tolist() == [0, 0, 1, 0, 0, 0]
