"""Per-point confidence of the generated points against their true error, on garage vehicles.

    .venv/bin/python -m benchmarks.confidence [--per-family N] [--split tune|report]

The second generator's garage vehicles cut by their labels (every vehicle of 300 points or
more, ``--per-family`` scenes per family and split, default 1, 8 bays per row), completed by
the prior completer with the floor given, as ``benchmarks.generalise`` completes them. Per
split:

- Spearman's rank correlation of each vehicle's generated points' confidence with minus
  their distance to the true surface (median over the vehicles);
- precision@5 cm of the confident half of each vehicle's generated points and of the other
  half (means over the vehicles);
- by fifths of all the split's generated points by confidence, the fifth's mean confidence
  against its share within 5 cm of the truth: a calibrated confidence reads the same.

The confidence table was calibrated on the tune split (``zvec_core/complete/_prior.py``,
``_CONFIDENCE``); report is not tuned on. The README's figures (Outputs, ``confidence``).
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import spearmanr

from zvec_core.complete import get_completer
from zvec_core.normalize import normalize
from zvec_core.synth._level import make_level
from zvec_core.synth.splits import split_scenes

from ._util import markdown_table

TAU = 0.05  # m


def measure(split: str, per_family: int = 1, bays: int = 8, min_points: int = 300) -> dict:
    """The figures above for one split: {"vehicles", "spearman", "confident", "other",
    "fifths_confidence", "fifths_near"}."""
    completer = get_completer()
    rhos, top, bottom, conf_all, near_all = [], [], [], [], []
    for scene in split_scenes(split, per_family, bays=bays):
        g = make_level(scene.config)
        for v in g.vehicles:
            if v["n_points"] < min_points:
                continue
            pts, truth = g.cloud.xyz[g.label == v["id"]], g.surfaces[v["id"]]
            can, t = normalize(pts)
            done = completer.complete(can, ground=t.ground_height(pts, np.array([0.0, 0.0, 1.0]), 0.0))
            conf = done.confidence[done.generated]
            if len(conf) < 10:
                continue
            err = cKDTree(truth).query(t.inverse(done.points[done.generated]))[0]
            rho = spearmanr(conf, -err).statistic
            if np.isfinite(rho):
                rhos.append(rho)
            high = conf >= np.median(conf)
            top.append(np.mean(err[high] <= TAU))
            bottom.append(np.mean(err[~high] <= TAU) if (~high).any() else np.nan)
            conf_all.append(conf)
            near_all.append(err <= TAU)
    conf, near = np.concatenate(conf_all), np.concatenate(near_all)
    fifths = np.array_split(np.argsort(conf, kind="stable"), 5)
    return {"vehicles": len(top), "spearman": float(np.median(rhos)), "confident": float(np.mean(top)),
            "other": float(np.nanmean(bottom)),
            "fifths_confidence": [float(conf[f].mean()) for f in fifths],
            "fifths_near": [float(near[f].mean()) for f in fifths]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-family", type=int, default=1, help="scenes per family and split (default 1)")
    ap.add_argument("--split", choices=("tune", "report"), action="append",
                    help="only this split (repeatable; default both)")
    args = ap.parse_args()
    rows = []
    for split in args.split or ("tune", "report"):
        m = measure(split, args.per_family)
        fifths = " / ".join(f"{c:.2f}" for c in m["fifths_confidence"])
        near = " / ".join(f"{n:.2f}" for n in m["fifths_near"])
        rows.append([split, m["vehicles"], f"{m['spearman']:.2f}", f"{m['confident']:.2f}", f"{m['other']:.2f}",
                     fifths, near])
    print(markdown_table(["split", "vehicles", "Spearman (median per vehicle)", "precision@5cm confident half",
                          "other half", "fifths by confidence: mean confidence", "share within 5 cm"], rows))


if __name__ == "__main__":
    main()
