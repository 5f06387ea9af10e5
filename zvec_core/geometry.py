"""Small geometric helpers shared by stages (the complete stage's cache version covers
this module: completions depend on it)."""

from __future__ import annotations

import numpy as np


def pca_normals(points: np.ndarray, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals, centroids) of neighbourhoods ``points[neighbours]`` ((n, k) indices):
    each normal the smallest principal axis (unsigned)."""
    nb = points.take(neighbours, axis=0)  # (a gather: 2.5 × fancy indexing's speed here)
    mu = np.einsum("nkj->nj", nb) / nb.shape[1]  # (the mean over axis 1, its sums in its order: 4 × its speed)
    centred = nb - mu[:, None]
    cov = centred.transpose(0, 2, 1) @ centred  # (batched matmul: ~3× einsum's speed here)
    return smallest_eigenvector(cov), mu


def smallest_eigenvector(cov: np.ndarray) -> np.ndarray:
    """(n, 3) unit eigenvectors (unsigned) of the smallest eigenvalue of symmetric 3 × 3
    matrices ``cov`` (n, 3, 3), in closed form: the eigenvalue by the trigonometric
    solution of the characteristic cubic (O. K. Smith, "Eigenvalues of a symmetric 3 × 3
    matrix", Comm. ACM 4(4), 1961), the vector as the longest cross product of two rows of
    cov − λI. About 4× ``np.linalg.eigh``'s speed on 50 k matrices (18 ms against 76 ms here); matrices whose two smallest
    eigenvalues (nearly) coincide — a line or a point, whose normal is undefined — and any
    the closed form cannot resolve go to ``eigh``."""
    a = np.asarray(cov, dtype=np.float64)
    n = len(a)
    if n == 0:
        return np.zeros((0, 3))
    a00, a01, a02 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2]
    a11, a12, a22 = a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
           + a02 * (a01 * a12 - b11 * a02))
    safe = np.where(p > 0, p, 1.0)
    r = np.clip(det / (2.0 * safe ** 3), -1.0, 1.0)
    lam = q + 2.0 * p * np.cos(np.arccos(r) / 3.0 + 2.0 * np.pi / 3.0)  # the smallest root
    m00, m11, m22 = a00 - lam, a11 - lam, a22 - lam
    # cross products of the rows (m00 a01 a02), (a01 m11 a12), (a02 a12 m22)
    c = np.empty((3, 3, n))
    c[0] = (a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - a01 * a01)  # r0 × r1
    c[1] = (a01 * m22 - a02 * a12, a02 * a02 - m00 * m22, m00 * a12 - a01 * a02)  # r0 × r2
    c[2] = (m11 * m22 - a12 * a12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02)  # r1 × r2
    norm2 = (c * c).sum(axis=1)  # (3 pairs, n)
    best = np.argmax(norm2, axis=0)
    cols = np.arange(n)
    v = c[best, :, cols]  # (n, 3)
    length = np.sqrt(norm2[best, cols])
    # a cross product is ~ (λ₂ − λ₃)(λ₁ − λ₃) in size; against the matrix's scale squared,
    # below 1e-5 the vector is not resolved well by this route
    scale = np.maximum(np.abs(a).reshape(n, 9).max(axis=1), 1e-300)
    bad = ~(length > 1e-5 * scale ** 2)
    out = v / np.where(bad, 1.0, length)[:, None]
    if bad.any():
        out[bad] = np.linalg.eigh(a[bad])[1][:, :, 0]
    return out
