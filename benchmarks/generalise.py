"""How the method does on worlds it was not tuned on: the second generator's frozen
``tune`` and ``report`` splits, and real car scans with known holes.

    .venv/bin/python -m benchmarks.generalise [--quick | --segmentation-only | --segmented]

1. Segmentation (default classical backend, the run's default settings) per split and per
   scene family: instance precision / recall / mean IoU at IoU ≥ 0.5, over the points that
   reached segmentation.
2. Completion (prior backend, the floor given as in the pipeline) of every vehicle of those
   scenes cut out by its true label, against its true surface, per split and per body
   family: CD-L1 of the completion ÷ CD-L1 of the scan (GenPC's CD-L1), F@5 cm, and the
   precision of the *generated* points (share within 5 cm of the true surface).
3. The real-scan hole-filling table (``benchmarks/holes.py``).
4. Robustness as accuracy (paper Table 3's inputs): garage vehicles of one standard scene
   per split, downsampled to 50/25/10/5/1 % and completed (floor given), F@5 cm and CD-L1
   against the true surface; the paper's KL rows beside them with the protocol's noise floor.

5. (``--segmented``) The vehicles as the pipeline completes them — segmented, not cut out
   by their labels — with the vehicle's own outlier pass on and off.

The report split is never used to choose a parameter. ``--quick``: one scene per family,
fewer bays and vehicles, five real scans (a few minutes).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from zvec_core.bev import rasterize
from zvec_core.complete import get_completer
from zvec_core.config import FilterConfig, SegmentConfig
from zvec_core.instances import lift_and_filter
from zvec_core.metrics import chamfer_l1_genpc, fscore, instance_scores
from zvec_core.normalize import normalize
from zvec_core.robustness import kl_noise_floor, robustness
from zvec_core.preprocess import above_band, preprocess
from zvec_core.segment import get_segmenter
from zvec_core.synth._level import make_level
from zvec_core.synth.splits import split_scenes

from . import holes
from ._util import background_heavy, markdown_table

TAU = 0.05


def segment_scene(g, keep: bool = False):
    """Instance scores of the default segmentation of level ``g``; with ``keep`` also the
    accepted instances, their scan rows and the ground plane."""
    cfg = SegmentConfig()
    cleaned, rec = preprocess(g.cloud)
    above = above_band(g.cloud, rec)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=cfg.resolution)
    inst = [i for i in lift_and_filter(cleaned.xyz, bev, get_segmenter(cfg).segment(bev), rec.ground, FilterConfig(),
                                       above=g.cloud.xyz[above], above_top=rec.roof_top) if i.accepted]
    segmented = np.concatenate([cleaned.index, above])  # (the rows the instances' indices are into)
    rows = [segmented[i.indices] for i in inst]
    scores = instance_scores(rows, g.label, domain=segmented)
    # the issue's two bounds on accepted instances: none narrower than 1.3 m (across: an
    # end view's footprint length), none with more than 5 % background
    scores["narrow"] = sum((i.stats.length if i.stats.view == "end" else i.stats.width) < 1.3 for i in inst)
    scores["background_heavy"] = background_heavy([g.label[r] for r in rows])
    return (scores, inst, rows, rec.ground) if keep else scores


def complete_segmented(g, configs: dict) -> dict:
    """The vehicles of level ``g`` as the pipeline completes them: preprocessed, segmented,
    each accepted instance matched to a true vehicle (IoU ≥ 0.5) completed from its own
    points (foreign points, missing parts and all) with the ground plane preprocessing
    found; one seen at one end only kept as measured (as the pipeline does). Per config
    name (a ``PriorConfig`` override), per vehicle: F@5 cm of the completed cloud against
    the true surface, and the generated points' precision."""
    from zvec_core.config import CompleteConfig, PriorConfig

    scores, inst, rows, ground = segment_scene(g, keep=True)
    family = {v["id"]: v["family"] for v in g.vehicles}
    completers = {name: get_completer(CompleteConfig(prior=PriorConfig(**over))) for name, over in configs.items()}
    out = {name: [] for name in configs}
    for pi, tid, _ in scores["matches"]:
        pts, truth = g.cloud.xyz[rows[pi]], g.surfaces[tid]
        for name, completer in completers.items():
            if inst[pi].stats.view == "end":
                full, gen = pts, pts[:0]
            else:
                full, gen = _completed(completer, pts, ground.normal, ground.d)
            out[name].append({"family": family[tid], "view": inst[pi].stats.view,
                              "f": fscore(full, truth, TAU)["fscore"],
                              "gen_precision": fscore(gen, truth, TAU)["precision"] if len(gen) else float("nan")})
    return out


def segmented_table(per_split: dict) -> str:
    """Rows of :func:`complete_segmented` results: per split and config, medians and the
    per-vehicle change against the first config."""
    rows = []
    for split, res in per_split.items():
        names = list(res)
        base = res[names[0]]
        for name in names:
            cs = res[name]
            f = np.array([c["f"] for c in cs])
            gp = np.array([c["gen_precision"] for c in cs])
            bf = np.array([c["f"] for c in base])
            bgp = np.array([c["gen_precision"] for c in base])
            rows.append([split, name, len(cs), sum(c["view"] == "end" for c in cs),
                         f"{np.median(f):.3f}", f"{np.nanmedian(gp):.3f}",
                         f"{np.mean(f - bf):+.4f}", f"{np.nanmean(gp - bgp):+.4f}"])
    return markdown_table(["split", "completer", "vehicles", "of them end views (kept as measured)", "F@5cm median",
                           "generated P@5cm median", "F@5cm mean change", "generated P@5cm mean change"], rows)


def _completed(completer, pts: np.ndarray, normal, d: float) -> tuple[np.ndarray, np.ndarray]:
    """(completed points, the generated ones) of one vehicle in the scan's frame, completed
    in its canonical frame with the ground plane ``normal · p = d`` given, as the pipeline
    does."""
    can, t = normalize(pts)
    done = completer.complete(can, ground=t.ground_height(pts, normal, d))
    full = t.inverse(done.points)
    return full, full[done.generated]


def complete_vehicles(g, limit: int | None, min_points: int = 300) -> list[dict]:
    prior, out = get_completer(), []
    vehicles = [v for v in g.vehicles if v["n_points"] >= min_points][:limit]
    for v in vehicles:
        pts = g.cloud.xyz[g.label == v["id"]]
        truth = g.surfaces[v["id"]]
        full, gen = _completed(prior, pts, np.array([0.0, 0.0, 1.0]), 0.0)  # the level's floor z = 0
        base = chamfer_l1_genpc(pts, truth)
        out.append({"family": v["family"], "ratio": chamfer_l1_genpc(full, truth) / base,
                    "f": fscore(full, truth, TAU)["fscore"],
                    "gen_precision": fscore(gen, truth, TAU)["precision"] if len(gen) else float("nan"),
                    "seen": v["seen_fraction"], "length": v["length"]})
    return out


def robustness_rows(split: str, bays: int, min_points: int = 2000) -> tuple[list, float, int]:
    """(table rows, KL noise floor, vehicles) of the robustness protocol scored against the
    truth on the garage vehicles of ``split``'s first standard scene."""
    scene = next(s for s in split_scenes(split, 1, bays=bays) if s.family == "standard")
    g = make_level(scene.config)
    vs = [v for v in g.vehicles if v["n_points"] >= min_points]
    clouds = [g.cloud.xyz[g.label == v["id"]] for v in vs]
    floor = (np.array([0.0, 0.0, 1.0]), 0.0)  # the level's floor is z = 0
    res = robustness(get_completer(), clouds, floors=[floor] * len(clouds),
                     truths=[g.surfaces[v["id"]] for v in vs], tau=TAU)
    rows = [["100 %", "—", "—", "—", f"{res['full']['f_score']:.3f}", f"{res['full']['cd_l1']:.4f}"]]
    rows += [[f"{100 * r:g} %", f"{v['vs_raw_down']:.3f}", f"{v['vs_raw_full']:.3f}",
              f"{v['vs_completed_full']:.3f}", f"{v['f_score']:.3f}", f"{v['cd_l1']:.4f}"]
             for r, v in res.items() if r != "full"]
    return rows, kl_noise_floor(clouds), len(clouds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--per-family", type=int, default=None)
    ap.add_argument("--segmented", action="store_true",
                    help="only the completion of the segmented vehicles (one scene per family and "
                    "split), the vehicle's own outlier pass on and off: ~15 min")
    ap.add_argument("--segmentation-only", action="store_true",
                    help="the segmentation rows only (completion is scored on true labels, so "
                    "a segmentation change leaves its rows as they were): ~2 min")
    args = ap.parse_args()
    per_family = args.per_family or (1 if args.quick else 2)
    bays = 5 if args.quick else 8
    if args.segmented:
        configs = {"prior, outlier pass off": {"clean": False}, "prior (default)": {}}
        per_split = {}
        for split in ("tune", "report"):
            res = {name: [] for name in configs}
            for scene in split_scenes(split, args.per_family or 1, bays=bays):
                for name, cs in complete_segmented(make_level(scene.config), configs).items():
                    res[name] += cs
            per_split[split] = res
        print("### Completion of the segmented vehicles against their true surfaces\n")
        print(segmented_table(per_split))
        return
    limit = 4 if args.quick else None
    seg = defaultdict(list)
    comp = defaultdict(list)
    t0 = time.perf_counter()
    for split in ("tune", "report"):
        for scene in split_scenes(split, per_family, bays=bays):
            g = make_level(scene.config)
            s = segment_scene(g)
            seg[(split, scene.family)].append(s)
            seg[(split, "all")].append(s)
            for c in ([] if args.segmentation_only else complete_vehicles(g, limit)):
                comp[(split, c["family"])].append(c)
                comp[(split, "all")].append(c)
    print(f"second generator: {per_family} scene(s) per family and split, {bays} bays per row "
          f"({time.perf_counter() - t0:.0f} s)\n")
    print("### Segmentation (classical, defaults)\n")
    rows = []
    families = sorted({f for _, f in seg if f != "all"}) + ["all"]
    for fam in families:
        row = [fam]
        for split in ("tune", "report"):
            ss = seg[(split, fam)]
            tp, npred, ntruth = (sum(s[k] for s in ss) for k in ("tp", "n_predicted", "n_truth"))
            ious = [m[2] for s in ss for m in s["matches"]]
            row += [f"{tp / max(npred, 1):.3f} / {tp / max(ntruth, 1):.3f}",
                    f"{np.mean(ious):.3f}" if ious else "—", f"{ntruth}",
                    f"{sum(s['narrow'] for s in ss)} / {sum(s['background_heavy'] for s in ss)} of {npred}"]
        rows.append(row)
    print(markdown_table(["scene family", "tune P / R", "tune mIoU", "tune vehicles",
                          "tune accepted < 1.3 m wide / > 5 % background",
                          "report P / R", "report mIoU", "report vehicles",
                          "report accepted < 1.3 m wide / > 5 % background"], rows))
    if args.segmentation_only:
        return
    print("\n### Completion (prior, floor given) against the true surface, medians\n")
    rows = []
    bodies = sorted({f for _, f in comp if f != "all"}) + ["all"]
    for fam in bodies:
        row = [fam]
        for split in ("tune", "report"):
            cs = comp.get((split, fam), [])
            if not cs:
                row += ["—"] * 4
                continue
            med = lambda k: float(np.nanmedian([c[k] for c in cs]))  # noqa: E731
            row += [f"{med('ratio'):.2f}×", f"{med('f'):.3f}", f"{med('gen_precision'):.3f}", len(cs)]
        rows.append(row)
    print(markdown_table(["body family", "tune CD-L1 ratio", "tune F@5cm", "tune generated P@5cm", "tune n",
                          "report CD-L1 ratio", "report F@5cm", "report generated P@5cm", "report n"], rows))
    print("\n### Robustness as accuracy: completion of downsampled garage vehicles against the truth\n")
    for split in ("tune", "report"):
        rows, floor, n = robustness_rows(split, bays)
        print(f"{split}: {n} vehicles (≥ 2 000 points) of the first standard scene, floor given; "
              f"means; KL protocol noise floor (two disjoint halves of each scan) {floor:.3f}\n")
        print(markdown_table(["retained", "KL vs raw (down)", "KL vs raw (full)", "KL vs completed (full)",
                              "F@5cm vs truth", "CD-L1 vs truth (m)"], rows) + "\n")
    print("\n### Real scans: hole filling (benchmarks/holes.py)\n")
    if holes.DATA.is_dir():
        res = holes.run(limit=5 if args.quick else None)
        print(f"{res['scans']} real car scans, mean over scans\n")
        print(holes.table(res))
    else:
        print(f"(no real scans at {holes.DATA})")


if __name__ == "__main__":
    main()
