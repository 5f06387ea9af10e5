"""The shared geometric helpers against numpy's LAPACK eigensolver."""

import numpy as np
import pytest

from zvec_core.geometry import pca_normals, smallest_eigenvector


def _agree(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|cos| of the angle between unsigned unit vectors, row by row."""
    return np.abs(np.einsum("ni,ni->n", a, b))


def test_smallest_eigenvector_matches_eigh_on_random_symmetric_matrices():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(2000, 3, 3))
    cov = m @ m.transpose(0, 2, 1) * 10.0 ** rng.uniform(-8, 3, (2000, 1, 1))
    v = smallest_eigenvector(cov)
    w, ref = np.linalg.eigh(cov)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    # where the two smallest eigenvalues are apart, the vector is defined: the same one
    gap = (w[:, 1] - w[:, 0]) / w[:, 2]
    ok = gap > 1e-3
    assert ok.mean() > 0.9
    assert _agree(v[ok], ref[ok, :, 0]).min() > 1 - 1e-9
    # and always an eigenvector of the smallest eigenvalue (Rayleigh quotient)
    rq = np.einsum("ni,nij,nj->n", v, cov, v)
    assert np.allclose(rq, w[:, 0], rtol=0, atol=1e-9 * w[:, 2])


@pytest.mark.parametrize("case", ["plane", "line", "point", "isotropic", "tilted plane"])
def test_pca_normals_of_degenerate_and_planar_neighbourhoods(case):
    rng = np.random.default_rng(1)
    k = 12
    if case == "plane":
        pts = np.c_[rng.uniform(-1, 1, (600, 2)), np.zeros(600)]
    elif case == "tilted plane":
        u = rng.uniform(-1, 1, (600, 2))
        a, b = np.array([1.0, 0.0, 0.3]), np.array([0.0, 1.0, -0.7])
        pts = u[:, :1] * a + u[:, 1:] * b + 5.0  # offset: centring must not lose precision
    elif case == "line":
        pts = np.c_[rng.uniform(-1, 1, 600), np.zeros((600, 2))]
    elif case == "point":
        pts = np.ones((600, 3))
    else:
        pts = rng.normal(size=(600, 3))
    nb = np.stack([rng.choice(600, k, replace=False) for _ in range(600)])
    if case in ("plane", "tilted plane"):
        from scipy.spatial import cKDTree

        nb = cKDTree(pts).query(pts, k=k)[1]
    normals, mu = pca_normals(pts, nb)
    assert np.all(np.isfinite(normals))
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert np.allclose(mu, pts[nb].mean(axis=1))
    if case == "plane":
        assert _agree(normals, np.tile([0.0, 0.0, 1.0], (600, 1))).min() > 1 - 1e-12
    if case == "tilted plane":
        true = np.cross([1.0, 0.0, 0.3], [0.0, 1.0, -0.7])
        assert _agree(normals, np.tile(true / np.linalg.norm(true), (600, 1))).min() > 1 - 1e-9
    if case == "line":  # any vector across the line is a smallest axis
        assert np.abs(normals[:, 0]).max() < 1e-9
