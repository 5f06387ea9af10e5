"""Small geometric helpers shared by stages (the complete stage's cache version covers
this module: completions depend on it)."""

from __future__ import annotations

import numpy as np


def pca_normals(points: np.ndarray, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals, centroids) of neighbourhoods ``points[neighbours]`` ((n, k) indices):
    each normal the smallest principal axis (unsigned)."""
    nb = points[neighbours]
    mu = nb.mean(axis=1)
    centred = nb - mu[:, None]
    cov = centred.transpose(0, 2, 1) @ centred  # (batched matmul: ~3× einsum's speed here)
    return np.linalg.eigh(cov)[1][:, :, 0], mu
