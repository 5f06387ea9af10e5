"""Robustness to input sparsity (paper Table 3 protocol).

Each input is randomly downsampled (fixed seed) to 50, 25, 10, 5 and 1 % of its points and
completed; KL divergences of 3-D occupancy histograms (:func:`metrics.kl_occupancy`, 32³
bins over the common box) compare completed(down) with raw(down), with raw(full), and with
completed(full). Everything happens in the canonical frame of the full input, so the
histograms of one input share their box. Completed clouds are resampled evenly to 16 384
points first (GenPC evaluates on 16 384 farthest-point samples): a completion's density
should not echo the density of its input. Where the floor under an input is known (a
vehicle cut from a scan), the full and every sparse completion get it, as the pipeline
gives it: the floor comes from the scene, not from the vehicle's points."""

from __future__ import annotations

import numpy as np

from .complete import Completer
from .config import NormalizeConfig
from .metrics import kl_occupancy, uniform_resample
from .normalize import normalize

RATIOS = (0.5, 0.25, 0.1, 0.05, 0.01)


def robustness(completer: Completer, inputs: list[np.ndarray], *, ratios=RATIOS, seed: int = 0,
               normalize_config: NormalizeConfig | None = None, min_points: int = 30,
               floors: list | None = None) -> dict:
    """Mean KL per ratio: {ratio: {"vs_raw_down", "vs_raw_full", "vs_completed_full", "n"}}.

    ``floors``: per input, the floor plane ``(normal, d)`` (``normal · p = d``, the input's
    frame) or None; None for all: the completer estimates it."""
    if floors is not None and len(floors) != len(inputs):
        raise ValueError(f"{len(floors)} floors for {len(inputs)} inputs")
    rng = np.random.default_rng(seed)
    acc = {r: {"vs_raw_down": [], "vs_raw_full": [], "vs_completed_full": []} for r in ratios}
    for i, pts in enumerate(inputs):
        canonical, t = normalize(pts, normalize_config)
        plane = floors[i] if floors is not None else None
        ground = None if plane is None else t.ground_height(pts, *plane)
        full = uniform_resample(completer.complete(canonical, ground=ground).points)
        for r in ratios:
            k = max(int(round(r * len(canonical))), min_points)
            if k >= len(canonical) and r < 1:
                k = len(canonical)
            down = canonical[rng.choice(len(canonical), k, replace=False)]
            done = uniform_resample(completer.complete(down, ground=ground).points)
            acc[r]["vs_raw_down"].append(kl_occupancy(down, done))
            acc[r]["vs_raw_full"].append(kl_occupancy(canonical, done))
            acc[r]["vs_completed_full"].append(kl_occupancy(full, done))
    return {r: {**{k: float(np.mean(v)) for k, v in d.items()}, "n": len(d["vs_raw_down"])}
            for r, d in acc.items()}
