"""Robustness to input sparsity (paper Table 3 protocol).

Each input is randomly downsampled (fixed seed) to 50, 25, 10, 5 and 1 % of its points and
completed; KL divergences of 3-D occupancy histograms (:func:`metrics.kl_occupancy`, 32³
bins over the common box) compare completed(down) with raw(down), with raw(full), and with
completed(full). Everything happens in the canonical frame of the full input, so the
histograms of one input share their box. Completed clouds are resampled evenly to 16 384
points first (GenPC evaluates on 16 384 farthest-point samples): a completion's density
should not echo the density of its input. Where the floor under an input is known (a
vehicle cut from a scan), the full and every sparse completion get it, as the pipeline
gives it: the floor comes from the scene, not from the vehicle's points.

KL measures agreement between two clouds, not accuracy (an exactly right completion of a
1 % input reads about 0.8 against the completion of the full one: README, issue 6). So, where
the inputs' true surfaces are known (``truths``, the generator's), every completion is also
scored against the truth in the input's frame — F-score at ``tau`` and GenPC's CD-L1 of
completed(down) ‖ truth, and the same of the full input's completion (``"full"``) — and
:func:`kl_noise_floor` gives what the KL protocol reads for two disjoint halves of one scan."""

from __future__ import annotations

import numpy as np

from .complete import Completer
from .config import NormalizeConfig
from .metrics import chamfer_l1_genpc, fscore, kl_occupancy, uniform_resample
from .normalize import normalize

RATIOS = (0.5, 0.25, 0.1, 0.05, 0.01)


def robustness(completer: Completer, inputs: list[np.ndarray], *, ratios=RATIOS, seed: int = 0,
               normalize_config: NormalizeConfig | None = None, min_points: int = 30,
               floors: list | None = None, truths: list | None = None, tau: float = 0.05) -> dict:
    """Mean KL per ratio: {ratio: {"vs_raw_down", "vs_raw_full", "vs_completed_full", "n"}}.

    ``floors``: per input, the floor plane ``(normal, d)`` (``normal · p = d``, the input's
    frame) or None; None for all: the completer estimates it. ``truths``: per input, points
    of its true surface (input frame): each ratio's entry then has ``"f_score"`` (at ``tau``,
    input units) and ``"cd_l1"`` against it, and the result a ``"full"`` entry with the
    same for the full input's completion."""
    for name, extra in (("floors", floors), ("truths", truths)):
        if extra is not None and len(extra) != len(inputs):
            raise ValueError(f"{len(extra)} {name} for {len(inputs)} inputs")
    rng = np.random.default_rng(seed)
    keys = ("vs_raw_down", "vs_raw_full", "vs_completed_full") + (("f_score", "cd_l1") if truths else ())
    acc = {r: {k: [] for k in keys} for r in ratios}
    whole = {"f_score": [], "cd_l1": []}

    def score(into: dict, done: np.ndarray, t, truth) -> None:
        completed = t.inverse(done)
        into["f_score"].append(fscore(completed, truth, tau)["fscore"])
        into["cd_l1"].append(chamfer_l1_genpc(completed, truth))

    for i, pts in enumerate(inputs):
        canonical, t = normalize(pts, normalize_config)
        plane = floors[i] if floors is not None else None
        ground = None if plane is None else t.ground_height(pts, *plane)
        full_done = completer.complete(canonical, ground=ground).points
        full = uniform_resample(full_done)
        if truths:
            score(whole, full_done, t, truths[i])
        for r in ratios:
            k = max(int(round(r * len(canonical))), min_points)
            if k >= len(canonical) and r < 1:
                k = len(canonical)
            down = canonical[rng.choice(len(canonical), k, replace=False)]
            done_pts = completer.complete(down, ground=ground).points
            done = uniform_resample(done_pts)
            acc[r]["vs_raw_down"].append(kl_occupancy(down, done))
            acc[r]["vs_raw_full"].append(kl_occupancy(canonical, done))
            acc[r]["vs_completed_full"].append(kl_occupancy(full, done))
            if truths:
                score(acc[r], done_pts, t, truths[i])
    out: dict = {r: {**{k: float(np.mean(v)) for k, v in d.items()}, "n": len(d["vs_raw_down"])}
                 for r, d in acc.items()}
    if truths:
        out["full"] = {k: float(np.mean(v)) for k, v in whole.items()}
    return out


def kl_noise_floor(inputs: list[np.ndarray], normalize_config: NormalizeConfig | None = None,
                   seed: int = 0) -> float:
    """Mean KL between two disjoint random halves of each raw (canonical) input, each
    resampled to 16 384 even points as the completions are: what the protocol reads for
    identical shapes (printed beside every KL figure)."""
    rng = np.random.default_rng(seed)
    kls = []
    for pts in inputs:
        can, _ = normalize(pts, normalize_config)
        order = rng.permutation(len(can))
        half = len(can) // 2
        kls.append(kl_occupancy(uniform_resample(can[order[:half]]), uniform_resample(can[order[half:]])))
    return float(np.mean(kls))
