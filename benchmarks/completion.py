"""Completion benchmark (issue targets: completed CD-L1 ≤ 0.4 × the partial's, F@5 cm ≥ 0.9).

    .venv/bin/python -m benchmarks.completion [--n 60] [--waymo ../shared/data/waymo_car]

1. Synthetic partial vehicles with ground truth (all body types; aisle, side, front and
   roof views, 20 k points): CD-L1 (GenPC's definition, metres) and F-score@5 cm against
   the complete outer surface, for the partial itself, pure symmetry, and the full prior.
2. The real Waymo partials: the paper's no-reference metrics and the distribution metrics
   of completed vs observed (like its Table 1), in the canonical frame.
3. Robustness (paper Table 3) on the Waymo partials and on vehicles cut from a dense
   synthetic garage scan (≥ 30 k points each).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from zvec_core.complete import get_completer
from zvec_core.config import CompleteConfig, PriorConfig
from zvec_core.io import read_cloud
from zvec_core.metrics import chamfer_l1_genpc, fscore, no_reference_metrics, reference_metrics
from zvec_core.normalize import normalize
from zvec_core.robustness import robustness
from zvec_core.synth import GarageConfig, make_garage, make_partial_vehicle

from ._util import markdown_table

VIEWS = ("aisle", "side", "front", "roof")


def synthetic(n: int) -> str:
    prior = get_completer()
    sym = get_completer(CompleteConfig(prior=PriorConfig(body=False)))
    rows, secs = [], []
    for seed in range(n):
        pv = make_partial_vehicle(seed, view=VIEWS[seed % 4], points=20000)
        can, t = normalize(pv.points)
        t0 = time.perf_counter()
        full = prior.complete(can)
        secs.append(time.perf_counter() - t0)
        s = sym.complete(can)
        out = []
        for pts in (pv.points, t.inverse(s.points), t.inverse(full.points)):
            out += [chamfer_l1_genpc(pts, pv.surface), fscore(pts, pv.surface, 0.05)["fscore"]]
        rows.append(out)
    r = np.asarray(rows)
    table = [[name, round(r[:, 2 * i].mean(), 4), round(r[:, 2 * i].mean() / r[:, 0].mean(), 2),
              round(r[:, 2 * i + 1].mean(), 3)] for i, name in enumerate(("partial", "symmetry only", "full prior"))]
    return (markdown_table(["input", "CD-L1 m", "ratio to partial", "F-score@5cm"], table)
            + f"\n\n{n} vehicles; prior completion {np.mean(secs):.2f} s mean, {np.max(secs):.2f} s max (20 k points)")


def waymo(folder: Path) -> tuple[str, list[np.ndarray]]:
    prior = get_completer()
    clouds = [read_cloud(p).xyz for p in sorted(folder.glob("*.ply"))]
    rows = []
    for pts in clouds:
        can, _ = normalize(pts)
        done = prior.complete(can).points
        rows.append({**no_reference_metrics(done), **reference_metrics(done, can)})
    keys = list(rows[0])
    table = [[k, f"{np.mean([r[k] for r in rows]):.3f} ± {np.std([r[k] for r in rows]):.3f}",
              f"{np.min([r[k] for r in rows]):.3f}", f"{np.max([r[k] for r in rows]):.3f}"] for k in keys]
    return markdown_table(["metric", "mean ± std", "min", "max"], table), clouds


def robustness_table(clouds) -> str:
    res = robustness(get_completer(), clouds)
    return markdown_table(["retained", "completed vs raw (down)", "completed vs raw (full)",
                           "completed vs completed (full)"],
                          [[f"{100 * r:g} %", round(v["vs_raw_down"], 4), round(v["vs_raw_full"], 4),
                            round(v["vs_completed_full"], 4)] for r, v in res.items()])


def garage_vehicles(k: int = 8) -> list[np.ndarray]:
    g = make_garage(GarageConfig(seed=3, points=12_000_000, surface_density=20))
    sizes = [(v["n_points"], v["id"]) for v in g.vehicles]
    ids = [i for n, i in sorted(sizes, reverse=True) if n >= 30_000][:k]
    return [g.cloud.xyz[g.label == i] for i in ids]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--waymo", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "waymo_car")
    args = ap.parse_args()
    print("### Synthetic partials vs their complete surfaces\n")
    print(synthetic(args.n))
    if args.waymo.is_dir():
        table, clouds = waymo(args.waymo)
        print(f"\n### Waymo partials ({len(clouds)}): completed point clouds (canonical frame)\n")
        print(table)
        print("\n### Robustness, Waymo partials (KL, ↓)\n")
        print(robustness_table(clouds))
    cars = garage_vehicles()
    print(f"\n### Robustness, {len(cars)} vehicles cut from a 12 M-point synthetic garage "
          f"(≥ 30 k points each; KL, ↓)\n")
    print(robustness_table(cars))


if __name__ == "__main__":
    main()
