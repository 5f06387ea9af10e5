"""The normalisation ablation (paper Table 2) on synthetic vehicles with known surfaces.

Protocol (paper §Ablation Study): a near-complete instance is the reference; a partial
input is made by removing surface regions; the partial is completed under four variants
of the normalisation and scored against the reference with Chamfer L1/L2, EMD and
Sinkhorn. Here the near-complete instance is a synthetic vehicle's dense outer surface
(with range-like noise) at a random pose in scene coordinates; partial inputs cut away
two to three regions (balls around random surface points, 25–45 % of the points). The
variants:

``none``      the completer sees scene coordinates (metres, Z-up)
``center``    centroid centring only
``orient``    centring + PCA heading (no axis change, no scaling)
``full``      Z→Y, centring, heading, l_x ≥ l_z, bbox recentring, unit scale

Completed clouds go back through each variant's inverse to scene coordinates, and the
distances are divided by the reference's largest extent (so they read like the paper's
unit-scale numbers).
"""

from __future__ import annotations

import numpy as np

from .complete import Completer
from .metrics import chamfer, emd, sinkhorn
from .normalize import NormalizeConfig, normalize
from .synth import make_partial_vehicle

VARIANTS = {
    "none": NormalizeConfig(axis_change=False, center=False, orient=False, recenter=False, scale=False),
    "center": NormalizeConfig(axis_change=False, center=True, orient=False, recenter=False, scale=False),
    "orient": NormalizeConfig(axis_change=False, center=True, orient=True, recenter=False, scale=False),
    "full": NormalizeConfig(),
}
METRICS = ("chamfer_l1", "chamfer_l2", "emd", "sinkhorn")


def ablation_cases(n: int, seed: int = 0, points: int = 8000) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (partial, reference) pairs in scene coordinates."""
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n):
        pv = make_partial_vehicle(seed * 1000 + k, view="orbit", points=200, surface_density=600)
        ref = pv.surface[rng.choice(len(pv.surface), min(points, len(pv.surface)), replace=False)]
        ref = ref + rng.normal(0, 0.005, ref.shape)
        keep = np.ones(len(ref), bool)
        target = rng.uniform(0.25, 0.45)
        while keep.mean() > 1 - target:
            centre = ref[rng.integers(len(ref))]
            radius = rng.uniform(0.4, 0.9)
            keep &= np.linalg.norm(ref - centre, axis=1) > radius
        cases.append((ref[keep], ref))
    return cases


def run_ablation(completer: Completer, cases) -> dict[str, dict[str, tuple[float, float]]]:
    """Mean and std of each metric per variant."""
    table = {}
    for name, cfg in VARIANTS.items():
        rows = []
        for partial, ref in cases:
            canonical, t = normalize(partial, cfg)
            done = completer.complete(canonical)
            restored = t.inverse(done.points)
            scale = float(np.ptp(ref, axis=0).max())
            l1, l2 = chamfer(restored, ref)
            rows.append([l1 / scale, l2 / scale, emd(restored, ref) / scale,
                         sinkhorn(restored, ref, reg=0.01 * scale) / scale])
        rows = np.asarray(rows)
        table[name] = {m: (float(rows[:, i].mean()), float(rows[:, i].std()))
                       for i, m in enumerate(METRICS)}
    return table
