"""Completion benchmark (issue targets: completed CD-L1 ≤ 0.4 × the partial's, F@5 cm ≥ 0.9).

    .venv/bin/python -m benchmarks.completion [--n 60] [--waymo ../shared/data/waymo_car]

1. Synthetic partial vehicles with ground truth (all body types; aisle, side, front and
   roof views, 20 k points): CD-L1 (GenPC's definition, metres), F-score@5 cm, precision
   and recall against the complete outer surface, for the partial itself, pure symmetry,
   the full prior with the ground plane known (as in the pipeline, which hands it over
   from preprocessing) and with the ground estimated; per view and overall. Each cloud
   is scored as it is (the completion keeps the observed points and adds points at the
   observed spacing) and, for the full prior, also as 16 384 even samples (GenPC's
   evaluation size), where no density difference between observed and generated
   points can weigh in.
2. Speed at 20 k and 50 k points.
3. The real Waymo partials: the paper's no-reference metrics and the distribution metrics
   of completed vs observed (like its Table 1), in the canonical frame.
4. Robustness (paper Table 3) on the Waymo partials and on vehicles cut from a dense
   synthetic garage scan (≥ 30 k points each), with the protocol's own noise floor: two
   disjoint random halves of the same raw vehicle, each resampled, compared the same way.
   For the garage vehicles also: the 1 % row with the floor given (as the pipeline
   completes), and the true surface against completed(full) (what an exactly right
   completion of the 1 % input would read).
5. The garage vehicles against their true surfaces (CD-L1, F@5 cm), as scanned and as
   completed with the floor known (as in the pipeline).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from zvec_core.complete import get_completer
from zvec_core.config import CompleteConfig, NormalizeConfig, PriorConfig
from zvec_core.io import read_cloud
from zvec_core.metrics import (chamfer_l1_genpc, fscore, kl_occupancy, no_reference_metrics,
                               reference_metrics, uniform_resample)
from zvec_core.normalize import normalize
from zvec_core.robustness import kl_noise_floor, robustness
from zvec_core.synth import GarageConfig, make_garage, make_partial_vehicle

from ._util import markdown_table

VIEWS = ("aisle", "side", "front", "roof")
TAU = 0.05
# The Waymo partials (GenPC's data/waymo/CAR) are Y-up with the long side along x or z:
# fitting the body with each signed short axis as up, +y always beats −y by far while
# neither sign of the other axis does consistently (README, "Completion numbers")
WAYMO_FRAME = NormalizeConfig(input_frame="y_up")


def _scores(points: np.ndarray, surface: np.ndarray) -> list[float]:
    f = fscore(points, surface, TAU)
    return [chamfer_l1_genpc(points, surface), f["fscore"], f["precision"], f["recall"]]


def synthetic(n: int) -> str:
    prior = get_completer()
    sym = get_completer(CompleteConfig(prior=PriorConfig(body=False)))
    names = ("partial", "symmetry only", "full prior", "full prior, ground estimated",
             "full prior, 16 384 even samples")
    rows: dict[str, list] = {v: [] for v in VIEWS}
    for seed in range(n):
        view = VIEWS[seed % 4]
        pv = make_partial_vehicle(seed, view=view, points=20000)
        can, t = normalize(pv.points)
        ground = float(t.forward(pv.center[None])[0, 1])  # the floor under the vehicle
        full = t.inverse(prior.complete(can, ground=ground).points)
        clouds = (pv.points, t.inverse(sym.complete(can, ground=ground).points), full,
                  t.inverse(prior.complete(can).points), uniform_resample(full))
        rows[view].append([x for c in clouds for x in _scores(c, pv.surface)])
    table = []
    for group in (*VIEWS, "all"):
        r = np.asarray(sum(rows.values(), []) if group == "all" else rows[group])
        base = r[:, 0].mean()
        for i, name in enumerate(names):
            m = r[:, 4 * i: 4 * i + 4].mean(axis=0)
            label = f"**{name}**" if group == "all" and i == 2 else name
            table.append([group if i == 0 else "", label, round(m[0], 4), round(m[0] / base, 2),
                          round(m[1], 3), round(m[2], 3), round(m[3], 3)])
    return (markdown_table(["view", "input", "CD-L1 m", "ratio to partial", "F@5cm", "precision",
                            "recall"], table)
            + f"\n\n{n} vehicles ({n // 4} per view), 20 k observed points each")


def speed() -> str:
    prior = get_completer()
    out = []
    for points in (20000, 50000):
        secs = []
        for seed in range(8):
            pv = make_partial_vehicle(seed, view=VIEWS[seed % 4], points=points)
            can, t = normalize(pv.points)
            t0 = time.perf_counter()
            prior.complete(can, ground=float(t.forward(pv.center[None])[0, 1]))
            secs.append(time.perf_counter() - t0)
        out.append(f"{points // 1000} k points: {np.mean(secs):.2f} s mean, {np.max(secs):.2f} s max")
    return "prior completion per vehicle (8 vehicles, 2 cores): " + "; ".join(out)


def waymo(folder: Path) -> tuple[str, list[np.ndarray]]:
    prior = get_completer()
    clouds = [read_cloud(p).xyz for p in sorted(folder.glob("*.ply"))]
    rows = []
    for pts in clouds:
        can, _ = normalize(pts, WAYMO_FRAME)
        done = prior.complete(can).points
        rows.append({**no_reference_metrics(done), **reference_metrics(done, can)})
    keys = list(rows[0])
    table = [[k, f"{np.mean([r[k] for r in rows]):.3f} ± {np.std([r[k] for r in rows]):.3f}",
              f"{np.min([r[k] for r in rows]):.3f}", f"{np.max([r[k] for r in rows]):.3f}"] for k in keys]
    return markdown_table(["metric", "mean ± std", "min", "max"], table), clouds


def robustness_table(clouds, frame: NormalizeConfig | None = None) -> str:
    res = robustness(get_completer(), clouds, normalize_config=frame)
    floor = kl_noise_floor(clouds, frame)
    return (markdown_table(["retained", "completed vs raw (down)", "completed vs raw (full)",
                            "completed vs completed (full)"],
                           [[f"{100 * r:g} %", round(v["vs_raw_down"], 4), round(v["vs_raw_full"], 4),
                             round(v["vs_completed_full"], 4)] for r, v in res.items()])
            + f"\n\nnoise floor of the protocol: two disjoint random halves of each raw input, "
              f"resampled like the completions, KL {floor:.3f} (mean)")


def garage_vehicles(k: int = 8) -> tuple[list[np.ndarray], list[np.ndarray], tuple]:
    """The k vehicles with most points (≥ 30 k) of a synthetic garage, their true outer
    surfaces (1 500 samples per m²) and the floor plane (normal, d), in the scan's frame."""
    g = make_garage(GarageConfig(seed=3, points=12_000_000, surface_density=1500))
    sizes = [(v["n_points"], v["id"]) for v in g.vehicles]
    ids = [i for n, i in sorted(sizes, reverse=True) if n >= 30_000][:k]
    floor = (np.asarray(g.planes["ground"]["normal"]), float(g.planes["ground"]["d"]))
    return [g.cloud.xyz[g.label == i] for i in ids], [g.surfaces[i] for i in ids], floor


def truth_floor(clouds, truths) -> float:
    """KL of completed(full) against the vehicle's true surface, both resampled like the
    completions: what a completion of the sparse input that were exactly right would read
    in the last column."""
    prior, kls = get_completer(), []
    for pts, truth in zip(clouds, truths):
        can, t = normalize(pts)
        full = uniform_resample(prior.complete(can).points)
        kls.append(kl_occupancy(full, uniform_resample(t.forward(truth))))
    return float(np.mean(kls))


def garage_scores(clouds, truths, floor) -> str:
    """The garage vehicles (the product's case: one end seen from the aisle, the floor
    known) against their true surfaces, as scanned and completed."""
    prior, rows = get_completer(), []
    for pts, truth in zip(clouds, truths):
        can, t = normalize(pts)
        done = t.inverse(prior.complete(can, ground=t.ground_height(pts, *floor)).points)
        rows.append([_scores(pts, truth), _scores(done, truth)])
    r = np.asarray(rows).mean(axis=0)
    return markdown_table(["input", "CD-L1 m", "F@5cm", "precision", "recall"],
                          [[name, *(round(float(v), 4 if i == 0 else 3) for i, v in enumerate(r[j]))]
                           for j, name in enumerate(("scan", "full prior, floor given"))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--waymo", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "waymo_car")
    args = ap.parse_args()
    print("### Synthetic partials vs their complete surfaces\n")
    print(synthetic(args.n))
    print("\n" + speed())
    if args.waymo.is_dir():
        table, clouds = waymo(args.waymo)
        print(f"\n### Waymo partials ({len(clouds)}): completed point clouds (canonical frame)\n")
        print(table)
        print("\n### Robustness, Waymo partials (KL, ↓)\n")
        print(robustness_table(clouds, WAYMO_FRAME))
    cars, truths, floor = garage_vehicles()
    print(f"\n### Robustness, {len(cars)} vehicles cut from a 12 M-point synthetic garage "
          f"(≥ 30 k points each; KL, ↓)\n")
    print(robustness_table(cars))
    given = robustness(get_completer(), cars, ratios=(0.01,), floors=[floor] * len(cars))[0.01]
    print(f"\nwith the floor under each vehicle given, as the pipeline completes: 1 %, completed vs "
          f"completed (full) KL {given['vs_completed_full']:.3f} (mean)")
    print(f"\nthe true surface against completed(full), resampled alike: KL {truth_floor(cars, truths):.3f} "
          f"(mean; what a completion of the 1 % input that were exactly right would read)")
    print(f"\n### The same {len(cars)} garage vehicles against their true surfaces (mean)\n")
    print(garage_scores(cars, truths, floor))


if __name__ == "__main__":
    main()
