"""Points of a vehicle the completion should not fit: returns off its surface.

Preprocessing removes outliers on a 10 cm voxel copy of the whole scan (SOR + ROR), which
cannot see a return 5–20 cm off a surface: ghost returns from behind glass (the cabin, the
far side), the mixed returns at an edge. Inside one vehicle, at the scan's own resolution,
they stand out (a point's neighbourhood is small there): a point is left out of the fit
when it lies off the plane of its ``k`` nearest neighbours by more than ``off_plane``
observed spacings, or when its mean distance to them is ``isolation`` times theirs to
their own neighbours (a return with no surface around it; against the neighbours, not the
whole vehicle, whose density falls off with range). The completer keeps every measured
point in its output; those flagged only take no part in the symmetry plane, the body fit
and the mirror image.

Chosen on the tune split's 74 segmented vehicles (12 867 ghost returns among 590 137
points): 64 % of the ghosts flagged, 0.4 % of the other points (sharp edges, small parts). A
stricter pass (1.3 spacings, twice the neighbours' spacing) flagged 80 % of the ghosts but
1.2 % of the real points, and where there are no ghosts (the same vehicles cut out by their
true labels) the generated points' precision fell from 0.665 to 0.639 (median); at these
settings 0.657, while on the segmented vehicles it rises 0.529 → 0.536.

The filter (:func:`zvec_core.instances.lift_and_filter`) runs the off-plane test on each
accepted instance first, on the returns alone in their 5 cm voxel only (``only``), and gives
those it flags back to the background; this pass then sees what that one left.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import pca_normals


def observed_spacing(points: np.ndarray, k: int = 8, tree: cKDTree | None = None,
                     sample: int = 5000) -> float:
    """Median distance to the k-th neighbour / √k: the observation's point spacing, from at
    most ``sample`` of the points (``tree``: a KD-tree of ``points`` already built)."""
    n = len(points)
    pick = points if n <= sample else points[np.random.default_rng(0).choice(n, sample, replace=False)]
    d, _ = (tree or cKDTree(points)).query(pick, k=min(k + 1, n))
    return float(np.median(d[:, -1]) / math.sqrt(k) * 1.5)


def off_surface(points: np.ndarray, spacing: float, *, k: int = 16, off_plane: float = 2.0,
                isolation: float = 3.0, tree: cKDTree | None = None,
                only: np.ndarray | None = None, workers: int = -1) -> np.ndarray:
    """(N,) bool: the points off the surface their neighbours show (see the module's text);
    ``spacing``: the observation's point spacing, in the points' units. With ``only``
    (indices) just those points are tested, against all of them, and by the off-plane test
    alone (isolation compares a point with its neighbours' own tests); ``isolation`` 0 skips
    that test; ``workers``: the neighbour query's threads (scipy starts Python threads for
    each query: for a few thousand points one thread is quicker)."""
    n = len(points)
    flag = np.zeros(n, bool)
    if n <= k or (only is not None and len(only) == 0):
        return flag
    test = points if only is None else points[only]
    d, nb = (tree or cKDTree(points)).query(test, k=k + 1, workers=workers)
    d, nb = d[:, 1:], nb[:, 1:]  # the point itself is its own nearest neighbour
    normal, centre = pca_normals(points, nb)
    off = np.abs(np.einsum("ij,ij->i", test - centre, normal)) > off_plane * spacing
    if only is not None:
        flag[only] = off
        return flag
    if isolation > 0:
        mean_d = d.mean(axis=1)
        # isolation against the neighbours' own spacing, not the vehicle's: a scan's density
        # falls off with range, and the far end of a vehicle seen from one end is sparse but real
        off |= mean_d > isolation * np.median(mean_d[nb], axis=1)
    return off
