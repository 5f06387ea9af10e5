"""Point sets of simple shapes for the tests' hand-made scenes."""

from __future__ import annotations

import numpy as np


def box_surface(rng: np.random.Generator, n: int, lo, hi) -> np.ndarray:
    """``n`` points on the four sides and the top of a box (``lo``, ``hi``: its corners), as
    a scanner around it sees a vehicle-sized block."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    p = lo + rng.random((n, 3)) * (hi - lo)
    face = rng.integers(0, 5, n)
    for f, (axis, end) in enumerate(((1, lo), (1, hi), (0, lo), (0, hi), (2, hi))):
        p[face == f, axis] = end[axis]
    return p
