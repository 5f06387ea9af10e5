"""Segmentation benchmark: classical BEV backend on synthetic garages (target P, R ≥ 0.97).

    .venv/bin/python -m benchmarks.segment [--seeds 0 1 2 3 4 5] [--set classical.close_radius=0.1]
                                           [--set filter.ghost_voxel=0]
    .venv/bin/python -m benchmarks.segment --stage [--repeats 5]

Each garage is the default 36 m × 30 m level with 30 vehicles (perpendicular rows
nose-in/nose-out, one row of 60° angled bays, neighbours down to 0.4 m apart); odd seeds
are ramps (3 % slope, no ceiling on seed 3), seed 4 is tilted 3°. Scored over the points
that reached segmentation (after preprocessing), IoU ≥ 0.5 matches. Also times the
rasteriser on a 10 M-point cloud (target ≤ 2 s).

``--stage``: only the segment stage's timed part (BEV + segmenter + filter with the roofs
above the band, as ``tasks.stages.segment_scan`` times it; the filter without them
alternated beside it) on ``benchmarks.pipeline``'s 10 M-point garage
(seed 11, preprocessed), best of ``--repeats`` against issue 15's 2 s per 10 M points. The
machine's speed drifts by ±25 % within an hour: compare code by alternating runs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from zvec_core.bev import rasterize
from zvec_core.config import FilterConfig, SegmentConfig, load_config
from zvec_core.instances import lift_and_filter
from zvec_core.metrics import instance_scores
from zvec_core.preprocess import Plane, above_band, preprocess
from zvec_core.segment import get_segmenter
from zvec_core.synth import GarageConfig, make_garage

from ._util import markdown_table

SCENES = {0: {}, 1: {"ramp_slope": 0.03}, 2: {}, 3: {"ramp_slope": -0.03, "ceiling": False},
          4: {"tilt_deg": 3.0}, 5: {"ramp_slope": 0.03}}


def _settings(pairs: list[str]) -> dict:
    out: dict = {}
    for pair in pairs:
        key, value = pair.split("=", 1)
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = float(value) if value.replace(".", "", 1).lstrip("-").isdigit() else value
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SCENES))
    ap.add_argument("--set", nargs="*", default=[],
                    help="config overrides key=value: segment config, or filter.KEY for the filter's")
    ap.add_argument("--no-raster-timing", action="store_true")
    ap.add_argument("--stage", action="store_true", help="time the segment stage on the 10 M-point garage only")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    if args.stage:
        stage_timing(args.repeats)
        return
    seg_cfg = load_config(SegmentConfig, _settings([p for p in args.set if not p.startswith("filter.")]))
    filt_cfg = FilterConfig.model_validate(_settings([p[len("filter."):] for p in args.set if p.startswith("filter.")]))
    segmenter = get_segmenter(seg_cfg)
    rows, totals = [], []
    for seed in args.seeds:
        opts = SCENES.get(seed % len(SCENES), {})
        g = make_garage(GarageConfig(seed=seed, surface_density=20, **opts))
        cleaned, rec = preprocess(g.cloud)
        above = above_band(g.cloud, rec)
        t0 = time.perf_counter()
        bev = rasterize(cleaned.xyz, rec.ground, resolution=seg_cfg.resolution)
        masks = segmenter.segment(bev)
        inst = lift_and_filter(cleaned.xyz, bev, masks, rec.ground, filt_cfg, above=g.cloud.xyz[above],
                               above_top=rec.roof_top)
        seconds = time.perf_counter() - t0
        segmented = np.concatenate([cleaned.index, above])  # (the rows the instances' indices are into)
        accepted = [segmented[i.indices] for i in inst if i.accepted]
        s = instance_scores(accepted, g.label, domain=segmented)
        totals.append(s)
        desc = ", ".join(f"{k}={v}" for k, v in opts.items()) or "flat"
        rows.append([seed, desc, len(g.cloud), s["n_truth"], s["n_predicted"], s["tp"],
                     round(s["precision"], 3), round(s["recall"], 3), round(s["mean_iou"], 3),
                     len(inst) - len(accepted), round(seconds, 2)])
    tp = sum(s["tp"] for s in totals)
    npred = sum(s["n_predicted"] for s in totals)
    ntruth = sum(s["n_truth"] for s in totals)
    miou = np.mean([m[2] for s in totals for m in s["matches"]])
    rows.append(["all", "", "", ntruth, npred, tp, round(tp / npred, 3), round(tp / ntruth, 3),
                 round(float(miou), 3), "", ""])
    print(markdown_table(["seed", "scene", "points", "vehicles", "predicted", "matched",
                          "precision", "recall", "mean IoU", "rejected", "BEV+segment+filter s"],
                         rows))
    if not args.no_raster_timing:
        rng = np.random.default_rng(0)
        xyz = rng.random((10_000_000, 3)) * [60.0, 50.0, 2.0]
        times = []
        for _ in range(3):  # this machine's single timings vary by 10–50 %: the best of three
            t0 = time.perf_counter()
            rasterize(xyz, Plane(normal=(0.0, 0.0, 1.0), d=0.0))
            times.append(time.perf_counter() - t0)
        t = min(times)
        print(f"\nrasterise 10 M points at 5 cm: {t:.2f} s, best of 3 (target 2 s, ratio {t / 2:.2f}; "
              f"all: {', '.join(f'{x:.2f}' for x in times)})")


def stage_timing(repeats: int, n: int = 10_000_000) -> dict:
    """Best-of-``repeats`` seconds of rasterise, segment and filter (and their sum per run) on
    the preprocessed garage of ``n`` points that ``benchmarks.pipeline`` scans."""
    from .pipeline import garage

    g = garage(n)
    cleaned, rec = preprocess(g.cloud)
    above = g.cloud.xyz[above_band(g.cloud, rec)]
    del g
    cfg = SegmentConfig()
    segmenter = get_segmenter(cfg)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        bev = rasterize(cleaned.xyz, rec.ground, resolution=cfg.resolution)
        t1 = time.perf_counter()
        masks = segmenter.segment(bev)
        t2 = time.perf_counter()
        inst = lift_and_filter(cleaned.xyz, bev, masks, rec.ground, FilterConfig(), above=above,
                               above_top=rec.roof_top)
        t3 = time.perf_counter()
        lift_and_filter(cleaned.xyz, bev, masks, rec.ground, FilterConfig())  # (the roofs' cost: without)
        t4 = time.perf_counter()
        runs.append((t1 - t0, t2 - t1, t3 - t2, t3 - t0, t4 - t3))
    best = np.min(np.array(runs), axis=0)
    print(f"segment stage on {len(cleaned):,} preprocessed points of a {n / 1e6:g} M-point garage "
          f"and {len(above):,} above the band ({sum(i.accepted for i in inst)} accepted of {len(inst)} "
          f"instances): best of {repeats} — "
          f"rasterise {best[0]:.2f} s, segment {best[1]:.2f} s, filter {best[2]:.2f} s "
          f"({best[4]:.2f} s without the roofs above the band, alternated); "
          f"total {best[3]:.2f} s (target 2 s, ratio {best[3] / 2:.2f}; all: "
          f"{', '.join(f'{r[3]:.2f}' for r in runs)})")
    return {"rasterise": best[0], "segment": best[1], "filter": best[2], "total": best[3]}


if __name__ == "__main__":
    main()
