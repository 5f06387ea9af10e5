"""Where the completion's F@5 cm is lost, region by region.

    .venv/bin/python -m benchmarks.gaps [--split tune|report] [--per-family N]

Every garage vehicle of ``--per-family`` scenes per family of a split of the second generator
(≥ 300 points), cut out by its true label and completed as ``benchmarks.generalise`` completes
it (prior backend, the floor given). Its true surface is split into regions of the vehicle's
own frame (x along, y across, z up; L, W, H its length, width, height):

* **under**: below 0.3 H, within 0.8 of the half-width, between the ends (|x| < 0.42 L): the
  tyres' inner faces, arch liners, sills' undersides — no scanner in an aisle sees them (until
  2026-12-24 also the arches' roofs across the whole width, which the truth no longer holds:
  :func:`zvec_core.synth._fleet.outer_surface`; this region fell from 0.093 to 0.039 of tune's truth);
* **low side**: below 0.3 H, beyond 0.8 of the half-width (tyres, sills, lower doors);
* **low end**: below 0.3 H at the ends (bumpers, valances);
* **end**: the ends above 0.3 H; **roof**: above 0.85 H; **side**: the rest.

Each true point is *seen* (an observed point within 5 cm), *rebuilt* (not seen, a generated
point within 5 cm) or *missed*; the table gives each region's share of the truth and of it
these three (as shares of the whole truth, so that they add up to the recall the F@5 cm is
made of), how much of the missed lies farther than 20 cm from any point, and the generated
points that fall in the region with their precision@5 cm. Nothing here chooses a parameter.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from zvec_core.complete import get_completer
from zvec_core.synth._level import make_level
from zvec_core.synth.splits import split_scenes

from ._util import markdown_table
from .generalise import TAU, _completed

REGIONS = ("under", "low side", "low end", "end", "roof", "side")
FAR = 0.2  # m: a missed true point this far from every point was not attempted


def regions(local: np.ndarray, length: float, width: float, height: float) -> np.ndarray:
    """(N,) region index (into :data:`REGIONS`) of points in a vehicle's own frame."""
    ax = np.abs(local[:, 0]) / (length / 2)
    ay = np.abs(local[:, 1]) / (width / 2)
    z = local[:, 2] / height
    low, at_end = z < 0.3, ax >= 0.84
    out = np.full(len(local), REGIONS.index("side"))
    out[z > 0.85] = REGIONS.index("roof")
    out[at_end] = REGIONS.index("end")
    out[low & ~at_end & (ay <= 0.8)] = REGIONS.index("under")
    out[low & ~at_end & (ay > 0.8)] = REGIONS.index("low side")
    out[low & at_end] = REGIONS.index("low end")
    return out


def decompose(truth: np.ndarray, observed: np.ndarray, generated: np.ndarray, to_local,
              size: tuple[float, float, float], tau: float = TAU) -> dict:
    """Counts for one vehicle: per region, the true points, seen, rebuilt, missed, missed
    beyond :data:`FAR`, generated points and those within ``tau`` of the truth.
    ``to_local``: maps scan coordinates to the vehicle's own frame."""
    def nearest(points: np.ndarray, to: np.ndarray) -> np.ndarray:
        return cKDTree(to).query(points, k=1)[0] if len(to) else np.full(len(points), np.inf)

    d_obs, d_gen = nearest(truth, observed), nearest(truth, generated)
    seen = d_obs <= tau
    rebuilt = ~seen & (d_gen <= tau)
    missed = ~seen & ~rebuilt
    far = missed & (np.minimum(d_obs, d_gen) > FAR)
    r_truth = regions(to_local(truth), *size)
    r_gen = regions(to_local(generated), *size) if len(generated) else np.zeros(0, int)
    good = nearest(generated, truth) <= tau if len(generated) else np.zeros(0, bool)
    k = len(REGIONS)
    count = lambda r, m: np.bincount(r[m], minlength=k)  # noqa: E731
    every = np.ones(len(truth), bool)
    return {"truth": count(r_truth, every), "seen": count(r_truth, seen), "rebuilt": count(r_truth, rebuilt),
            "missed": count(r_truth, missed), "far": count(r_truth, far),
            "generated": count(r_gen, np.ones(len(r_gen), bool)), "good": count(r_gen, good)}


def run(split: str, per_family: int = 1, bays: int = 8) -> tuple[dict, int]:
    """Summed :func:`decompose` counts over the split's vehicles, and how many."""
    completer = get_completer()
    total: dict = {}
    n = 0
    for scene in split_scenes(split, per_family, bays=bays):
        g = make_level(scene.config)
        for v in g.vehicles:
            if v["n_points"] < 300:
                continue
            pts = g.cloud.xyz[g.label == v["id"]]
            full, gen = _completed(completer, pts, np.array([0.0, 0.0, 1.0]), 0.0)
            r, t = np.array(v["rotation"]), np.array(v["translation"])
            counts = decompose(g.surfaces[v["id"]], pts, gen, lambda p: (p - t) @ r,
                               (v["length"], v["width"], v["height"]))
            for key, c in counts.items():
                total[key] = total.get(key, 0) + c
            n += 1
    return total, n


def table(total: dict) -> str:
    t = total["truth"].sum()
    rows = []
    for i, name in enumerate(REGIONS + ("all",)):
        pick = (lambda a: a.sum()) if name == "all" else (lambda a: a[i])  # noqa: E731
        gen = pick(total["generated"])
        rows.append([name, f"{pick(total['truth']) / t:.3f}", f"{pick(total['seen']) / t:.3f}",
                     f"{pick(total['rebuilt']) / t:.3f}", f"{pick(total['missed']) / t:.3f}",
                     f"{pick(total['far']) / t:.3f}", f"{gen}",
                     f"{pick(total['good']) / gen:.3f}" if gen else "—"])
    return markdown_table(["region", "share of the truth", "seen", "rebuilt", "missed",
                           f"missed > {FAR * 100:.0f} cm from any point", "generated points",
                           "generated P@5cm"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("tune", "report"), default="tune")
    ap.add_argument("--per-family", type=int, default=1)
    args = ap.parse_args()
    t0 = time.perf_counter()
    total, n = run(args.split, args.per_family)
    print(f"{n} garage vehicles of the {args.split} split ({args.per_family} scene(s) per family), "
          f"label-cut, prior completer, floor given; shares of all their true points "
          f"({time.perf_counter() - t0:.0f} s)\n")
    print(table(total))


if __name__ == "__main__":
    main()
