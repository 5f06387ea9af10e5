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
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import pca_normals


def off_surface(points: np.ndarray, spacing: float, *, k: int = 16, off_plane: float = 2.0,
                isolation: float = 3.0, tree: cKDTree | None = None) -> np.ndarray:
    """(N,) bool: the points off the surface their neighbours show (see the module's text);
    ``spacing``: the observation's point spacing, in the points' units."""
    n = len(points)
    if n <= k:
        return np.zeros(n, bool)
    d, nb = (tree or cKDTree(points)).query(points, k=k + 1, workers=-1)
    d, nb = d[:, 1:], nb[:, 1:]  # the point itself is its own nearest neighbour
    normal, centre = pca_normals(points, nb)
    off = np.abs(np.einsum("ij,ij->i", points - centre, normal))
    mean_d = d.mean(axis=1)
    # isolation against the neighbours' own spacing, not the vehicle's: a scan's density
    # falls off with range, and the far end of a vehicle seen from one end is sparse but real
    local = np.median(mean_d[nb], axis=1)
    return (off > off_plane * spacing) | (mean_d > isolation * local)
