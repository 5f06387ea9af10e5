"""Why segmentation misses: each true vehicle and each accepted instance of the second
generator's scenes, classified (issue 15's failure modes).

    .venv/bin/python -m benchmarks.segdiag [--split tune] [--per-family 1] [--bays 8] [--tight] [--four-rows]
                                           [--low-scanner]

Per true vehicle (≥ 100 points in the cleaned cloud): ``ok`` (matched at IoU ≥ 0.5);
``split`` (its points spread over ≥ 2 instances, none with half of them); ``merged`` (an
instance holds it and another vehicle); ``with-background`` (its instance is more than
half background); ``rejected: REASON`` (its best instance was refused by the filter);
``lost`` (no instance holds a tenth of it). Per accepted instance that matches nothing:
its kind (``background``, ``two vehicles``, ``part of one``). Use on ``tune``: the
``report`` split is for reporting, not for choosing what to change.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from zvec_core.bev import rasterize
from zvec_core.config import FilterConfig, SegmentConfig
from zvec_core.instances import lift_and_filter
from zvec_core.preprocess import preprocess
from zvec_core.segment import get_segmenter
from zvec_core.synth._level import LEVEL_CLASSES, make_level
from zvec_core.synth.splits import split_scenes

from ._util import background_heavy


_CLASS_NAMES = {v: k for k, v in LEVEL_CLASSES.items()}


def diagnose(g, settings: dict | None = None) -> tuple[list[dict], list[dict], dict]:
    settings = dict(settings or {})
    filt = FilterConfig.model_validate({k[len("filter."):]: settings.pop(k) for k in list(settings)
                                        if k.startswith("filter.")})
    cfg = SegmentConfig.model_validate({"classical": settings})
    cleaned, rec = preprocess(g.cloud)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=cfg.resolution)
    inst = lift_and_filter(cleaned.xyz, bev, get_segmenter(cfg).segment(bev), rec.ground, filt)
    label = g.label[cleaned.index]
    specs = {v["id"]: v for v in g.vehicles}
    vehicles, extras = [], []
    share = []  # per instance: {vehicle id: points}, background points
    for i in inst:
        lab = label[i.indices]
        ids, counts = np.unique(lab[lab >= 0], return_counts=True)
        share.append((dict(zip(ids.tolist(), counts.tolist())), int(np.count_nonzero(lab < 0))))
    for vid in np.unique(label[label >= 0]):
        n = int(np.count_nonzero(label == vid))
        if n < 100:
            continue
        rows = []
        for k, (ids, bg) in enumerate(share):
            if vid in ids:
                size = sum(ids.values()) + bg
                rows.append((ids[vid], k, ids[vid] / (n + size - ids[vid])))
        rows.sort(reverse=True)
        v = specs.get(int(vid), {})
        doc = {"id": int(vid), "family": v.get("family"), "length": v.get("length"),
               "width": v.get("width"), "seen": round(v.get("seen_fraction") or 0, 2), "roof_seen": round(v.get("roof_seen") or 0, 2), "points": n}
        if not rows or rows[0][0] < 0.1 * n:
            doc["why"] = "lost"
        else:
            held, k, iou = rows[0]
            ids, bg = share[k]
            if inst[k].accepted and iou >= 0.5:
                doc["why"] = "ok"
            elif not inst[k].accepted and held >= 0.5 * n:
                doc["why"] = f"rejected: {inst[k].reason.split(' (')[0].split(' >')[0].split(' <')[0]}"
                doc["reason"] = inst[k].reason
            elif held < 0.5 * n:
                doc["why"] = f"split in {sum(1 for r in rows if r[0] >= 0.1 * n)}"
            elif len([x for x, c in ids.items() if c >= 100]) >= 2:
                doc["why"] = "merged with a vehicle"
            elif bg > held:
                doc["why"] = "with background"
            else:
                doc["why"] = "other"
            doc["instance"] = {"accepted": inst[k].accepted, "length": inst[k].stats.length,
                               "width": inst[k].stats.width, "iou": round(iou, 3)}
        vehicles.append(doc)
    for k, i in enumerate(inst):
        if not i.accepted:
            continue
        ids, bg = share[k]
        big = [x for x, c in ids.items() if c >= 100]
        size = sum(ids.values()) + bg
        best = max(ids.items(), key=lambda t: t[1]) if ids else (None, 0)
        n_best = int(np.count_nonzero(label == best[0])) if best[0] is not None else 0
        iou = best[1] / (n_best + size - best[1]) if best[0] is not None else 0.0
        if iou >= 0.5:
            continue
        kind = ("background" if best[1] < 0.5 * size and len(big) < 2 else
                "two vehicles" if len(big) >= 2 else "part of one")
        lab_cls = g.cls[cleaned.index[i.indices]]
        cls_ids, cls_n = np.unique(lab_cls, return_counts=True)
        extras.append({"kind": kind, "classes": {_CLASS_NAMES.get(int(c), int(c)): int(n)
                                                 for c, n in zip(cls_ids, cls_n)},
                       "xy": [round(float(x), 1) for x in i.stats.center_xy], "length": round(i.stats.length, 2), "width": round(i.stats.width, 2),
                       "height": round(i.stats.height, 2), "background_points": bg, "points": size})
    accepted = [i for i in inst if i.accepted]
    counts = {"accepted": len(accepted),
              "background_heavy": background_heavy([label[i.indices] for i in accepted])}
    return vehicles, extras, counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="tune")
    ap.add_argument("--per-family", type=int, default=1)
    ap.add_argument("--bays", type=int, default=8)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--tight", action="store_true",
                    help="the tune scenes with other seeds and the issue's tight gaps (neighbours "
                    "0.15–0.2 m apart, noses 0–0.05 m from the wall): a development set")
    ap.add_argument("--four-rows", action="store_true",
                    help="the tune scenes with other seeds in the four-row layout (a middle double row "
                    "either side of a 1 m wall); with --tight, and its gaps too: development sets")
    ap.add_argument("--low-scanner", action="store_true",
                    help="the tune scenes with other seeds and a scanner carried at 1.3–1.5 m (it never "
                    "sees a roof: cars are rings and U's); with --four-rows, in that layout: development sets")
    ap.add_argument("--noisy", action="store_true",
                    help="the tune scenes with other seeds, 2 cm range noise and a quarter of the scan's "
                    "rays returning ghosts (tune has 0.8 cm, a tenth): a development set; combines with the others")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="classical segmenter settings to try, e.g. close_radius=0.1; filter.KEY=VALUE for "
                    "the filter's (FilterConfig), e.g. filter.end_view_min_depth=0.5")
    args = ap.parse_args()
    why, kinds = Counter(), Counter()
    heavy, accepted = 0, 0
    for scene in split_scenes(args.split, args.per_family, bays=args.bays):
        config = scene.config
        seed = config.seed + (60_000 if args.low_scanner and args.four_rows else 50_000 if args.low_scanner
                              else 40_000 if args.tight and args.four_rows else 30_000 if args.four_rows
                              else 20_000 if args.tight else 0)
        config = config.model_copy(update={"seed": seed + (5_000 if args.noisy else 0)})
        if args.noisy:
            config = config.model_copy(update={"noise": 0.02, "ghost_rate": 0.25})
        if args.low_scanner:
            config = config.model_copy(update={"scanner_height": (1.3, 1.5)})
        if args.tight:
            config = config.model_copy(update={"side_gap": (0.15, 0.2), "wall_gap": (0.0, 0.05)})
        if args.four_rows:
            config = config.model_copy(update={"layout": "four_rows"})
        g = make_level(config)
        vehicles, extras, counts = diagnose(g, {k: float(v) for k, v in (a.split("=") for a in args.set)})
        heavy += counts["background_heavy"]
        accepted += counts["accepted"]
        c = Counter(v["why"] for v in vehicles)
        why.update(c)
        kinds.update(e["kind"] for e in extras)
        print(f"{scene.family:14s} {dict(c)}  false: {dict(Counter(e['kind'] for e in extras))}")
        if args.verbose:
            for v in vehicles:
                if v["why"] != "ok":
                    print("   ", v)
            for e in extras:
                print("    FP", e)
    print("all vehicles:", dict(why))
    print("accepted instances matching nothing:", dict(kinds))
    print(f"accepted instances with more than 5 % background (label -1): {heavy} of {accepted}")


if __name__ == "__main__":
    main()
