"""Completion metrics against independent references (scipy, POT, brute force) and invariants."""

from __future__ import annotations

import itertools

import numpy as np
import ot
import pytest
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
