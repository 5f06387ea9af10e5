"""Real-scan hole filling: cut a known part from each real car scan, complete the rest,
and see how much of the cut the completion puts back.

    .venv/bin/python -m benchmarks.holes [--data ../shared/data/waymo_car] [--per-scan] [--world-axes]
    .venv/bin/python -m benchmarks.holes --split tune|report [--per-scan] [--thin N]

``--split``: the same cuts on the second generator's garage vehicles instead (every vehicle
of 2 000 points or more of each family's first scene, 8 bays per row, scaled to unit length
as the real partials are): ``tune`` to choose on, ``report`` to judge with the real scans.
``--thin N``: what each cut leaves is thinned to at most N points (at random, the same every
run) before it is completed: the real halves hold 200–3 500 points, the garage vehicles'
halves 1 000–30 000, and thinned to 400–800 a few of tune's show the real halves' failure (a
mirror plane found inside the half, where no roof shows at the cut). ``--per-scan``: a line
per scan (or vehicle) and cut.

The real partials (Waymo, via GenPC; Y-up, largest side scaled to 1) are the only benchmark
with real car shapes and no generator behind it. Their long axis lies near x or z, but not
on it: five of the 20 cars stand 6–11° off (the lines of their sills and roof edges in a
top view; :func:`car_frame`). Each cut is made in the car's own frame — the heading of the
*whole* scan, which the completer never sees (``--world-axes``: along x / z as before
2026-12-24, which cut those five obliquely: a "side" that took one end's near side and
the other end's far side) — and the cut scan is completed in the scan's own frame, so
the completer finds its heading itself. From each scan, three cuts: one **end** (the last
25 % of the length along the long axis, the end with more points), a **ball** (radius
0.15 of the length around an observed point), one **side** (everything beyond the
mid-plane across the width, the side with more points).
Each backend completes what is left. Scored at τ = 1 % and 2 % of the length:

- recall: share of the cut points within τ of the completion, against the same share for
  the cut input alone (``none``);
- precision: of the generated points nearest to the cut (their nearest point of the
  uncut scan is a cut point), the share within τ of a real point.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ._util import markdown_table

CUTS = ("end", "ball", "side")
TAUS = (0.01, 0.02)
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "waymo_car"


def axes(points: np.ndarray) -> tuple[int, int]:
    """(long axis, width axis) of a Y-up scan: the longer and the shorter horizontal axis."""
    ext = np.ptp(points, axis=0)
    long_ax = 0 if ext[0] >= ext[2] else 2
    return long_ax, 2 - long_ax


def car_frame(points: np.ndarray) -> np.ndarray:
    """A Y-up scan of a whole car turned about Y into the car's own frame (long axis along
    x; also centred, which no cut depends on): the heading the canonical
    normalisation finds — the direction along and across which the car's sides and end
    faces project sharpest (:mod:`zvec_core.normalize`) — on the *whole* scan. It is the
    scan's frame, not one the completer is given: it completes the cut scan as measured."""
    from zvec_core.config import NormalizeConfig
    from zvec_core.normalize import normalize

    return normalize(points, NormalizeConfig(input_frame="y_up", scale=False))[0]


def cut(points: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Mask of the points cut away (``kind`` in :data:`CUTS`)."""
    long_ax, width_ax = axes(points)
    length = float(np.ptp(points[:, long_ax]))
    if kind == "end":
        u = points[:, long_ax]
        lo, hi = u.min() + 0.25 * length, u.max() - 0.25 * length
        rear, front = u < lo, u > hi
        return front if front.sum() >= rear.sum() else rear
    if kind == "ball":
        centre = points[rng.integers(len(points))]
        return np.linalg.norm(points - centre, axis=1) < 0.15 * length
    if kind == "side":
        w = points[:, width_ax]
        mid = 0.5 * (np.percentile(w, 1) + np.percentile(w, 99))
        left, right = w > mid, w < mid
        return left if left.sum() >= right.sum() else right
    raise ValueError(kind)


def complete_y_up(points: np.ndarray, backend: str, config=None, info: dict | None = None,
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(completed points, generated mask) in the scan's own frame; ``config``: the
    ``CompleteConfig`` to use (default: the backend's defaults); ``info``: filled with the
    completer's own account (its symmetry plane's source, the ends seen, ...)."""
    from zvec_core.complete import get_completer
    from zvec_core.config import CompleteConfig, NormalizeConfig
    from zvec_core.normalize import normalize

    impl = get_completer(config or CompleteConfig(backend=backend))
    can, t = normalize(points, NormalizeConfig(input_frame="y_up"))
    done = impl.complete(can)
    if info is not None:
        info.update(done.info)
    return t.inverse(done.points), done.generated


def score(full: np.ndarray, removed: np.ndarray, completed: np.ndarray, generated: np.ndarray,
          tau: float) -> tuple[float, float]:
    """(recall of the cut points by ``completed``, precision of the generated points near
    the cut); precision is NaN when nothing was generated near it."""
    cut_pts = full[removed]
    d, _ = cKDTree(completed).query(cut_pts)
    recall = float(np.mean(d <= tau))
    gen = completed[generated]
    if len(gen) == 0:
        return recall, float("nan")
    _, nearest = cKDTree(full).query(gen)
    near_cut = removed[nearest]
    if not near_cut.any():
        return recall, float("nan")
    dg, _ = cKDTree(full).query(gen[near_cut])
    return recall, float(np.mean(dg <= tau))


def run(folder: Path = DATA, backends=("none", "prior"), seed: int = 0, limit: int | None = None,
        configs: dict | None = None, world_axes: bool = False, per_scan: list | None = None,
        thin: int | None = None) -> dict:
    """{(cut, backend): {"recall@τ": [...], "precision@τ": [...]}} over the scans;
    ``configs``: a ``CompleteConfig`` per backend where not the defaults; ``world_axes``:
    cut along the scans' x / z axes instead of each car's own (:func:`car_frame`);
    ``per_scan``: filled with one row per scan, cut and backend (:func:`per_scan_table`);
    ``thin``: each cut scan thinned to at most this many points (:func:`_cut_and_score`)."""
    from zvec_core.io import read_cloud

    files = sorted(Path(folder).glob("*.ply"))[:limit]
    if not files:
        raise SystemExit(f"no .ply scans in {folder}")
    rng = np.random.default_rng(seed)
    out: dict = {}
    for f in files:
        pts = read_cloud(f).world
        frame = pts if world_axes else car_frame(pts)
        length = float(np.ptp(frame[:, axes(frame)[0]]))
        _cut_and_score(pts, length, backends, rng, configs, out, frame=frame, per_scan=per_scan, name=f.stem,
                       thin=thin)
    return {"scans": len(files), "rows": out}


def _cut_and_score(pts: np.ndarray, length: float, backends, rng, configs: dict | None, out: dict,
                   min_kept: int = 0, frame: np.ndarray | None = None, per_scan: list | None = None,
                   name: str = "", thin: int | None = None) -> None:
    """Each cut of one partial ``pts`` (of ``length``), completed by each backend and scored
    into ``out`` (:func:`run`'s rows); a cut leaving fewer than ``min_kept`` points is skipped.
    ``frame``: the same points in the frame to cut in (default ``pts``); ``per_scan``: one
    row per cut and completing backend appended (``name`` the scan's); ``thin``: what is
    left is thinned to at most this many points at random before it is completed (scored
    against the whole scan as before)."""
    for kind in CUTS:
        removed = cut(pts if frame is None else frame, kind, rng)
        kept = pts[~removed]
        if len(kept) < min_kept:
            continue
        if thin is not None and len(kept) > thin:
            kept = kept[np.sort(np.random.default_rng(len(kept)).choice(len(kept), thin, replace=False))]
        for backend in backends:
            info: dict = {}
            done, gen = complete_y_up(kept, backend, (configs or {}).get(backend), info=info)
            row = out.setdefault((kind, backend), {})
            scores = {}
            for tau in TAUS:
                r, p = score(pts, removed, done, gen, tau * length)
                row.setdefault(f"recall@{tau:.0%}", []).append(r)
                row.setdefault(f"precision@{tau:.0%}", []).append(p)
                scores[tau] = (r, p)
            if per_scan is not None and backend != "none":
                per_scan.append({"scan": name, "cut": kind, "backend": backend, "kept": int(len(kept)),
                                 "recall@1%": scores[0.01][0], "precision@1%": scores[0.01][1],
                                 "symmetry": info.get("symmetry", "mirror search" if "z0" in info else "—"),
                                 "ends_seen": info.get("ends_seen"), "length_from": info.get("length_from")})


def run_garage(split: str, backends=("none", "prior"), seed: int = 0, configs: dict | None = None,
               per_scan: list | None = None, thin: int | None = None) -> dict:
    """:func:`run`'s cuts and scores on the garage vehicles of a split of the second
    generator (see the module's text); ``per_scan`` and ``thin`` as :func:`run`'s, a vehicle
    named by its scene and id."""
    from zvec_core.normalize import normalize
    from zvec_core.synth._level import make_level
    from zvec_core.synth.splits import split_scenes

    rng = np.random.default_rng(seed)
    out: dict = {}
    n = 0
    for scene in split_scenes(split, 1, bays=8):
        g = make_level(scene.config)
        for v in g.vehicles:
            if v["n_points"] < 2000:
                continue
            pts, _ = normalize(g.cloud.xyz[g.label == v["id"]])
            pts = pts / np.ptp(pts[:, 0])  # unit length, Y-up, as the real partials
            n += 1
            _cut_and_score(pts, 1.0, backends, rng, configs, out, min_kept=50, per_scan=per_scan,
                           name=f"{scene.name}/{v['id']}", thin=thin)
    return {"scans": n, "rows": out}


def per_scan_table(rows: list) -> str:
    """One line per scan, cut and completing backend (:func:`run`'s ``per_scan``): what the completer
    chose (its symmetry plane's source, the ends it saw, where the length of an unseen end
    came from) beside the recall and precision at 1 %."""
    def f(v):
        return "—" if v is None or (isinstance(v, float) and np.isnan(v)) else round(v, 3) if isinstance(v, float) else v

    def short(name):  # CAR_<segment>_<timestamp>_<object>: the timestamp's end and the object
        parts = name.split("_")
        return f"…{parts[-2][-6:]}_{parts[-1]}" if name.startswith("CAR_") and len(parts) >= 4 else name

    return markdown_table(["scan", "cut", "backend", "points kept", "recall@1 %", "precision@1 %", "symmetry plane",
                           "ends seen", "length from"],
                          [[short(r["scan"]), r["cut"], r["backend"], r["kept"], f(r["recall@1%"]), f(r["precision@1%"]),
                            r["symmetry"],
                            "/".join("yes" if e else "no" for e in r["ends_seen"]) if r["ends_seen"] else "—",
                            f(r["length_from"])] for r in rows])


def table(result: dict) -> str:
    rows = []
    for (kind, backend), r in result["rows"].items():
        def m(key):
            v = np.asarray(r[key], dtype=float)
            return "—" if np.all(np.isnan(v)) else round(float(np.nanmean(v)), 3)

        rows.append([kind, backend, m("recall@1%"), m("recall@2%"), m("precision@1%"), m("precision@2%")])
    return markdown_table(["cut", "backend", "recall@1 %", "recall@2 %", "precision@1 % (generated near the cut)",
                           "precision@2 %"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--limit", type=int, default=None, help="first N scans only")
    ap.add_argument("--split", choices=("tune", "report"), default=None,
                    help="the same cuts on this split's garage vehicles instead of the real scans")
    ap.add_argument("--per-scan", action="store_true",
                    help="also a line per scan (or garage vehicle) and cut: recall, precision and what the completer chose")
    ap.add_argument("--thin", type=int, default=None, metavar="N",
                    help="thin what each cut leaves to at most N points before completing it (a sparse view: "
                         "the garage vehicles' halves at 400-800 points show the real halves' failures)")
    ap.add_argument("--world-axes", action="store_true",
                    help="cut the real scans along their x / z axes, not each car's own (as before 2026-12-24)")
    args = ap.parse_args()
    rows: list | None = [] if args.per_scan else None
    if args.split:
        res = run_garage(args.split, per_scan=rows, thin=args.thin)
        print(f"{res['scans']} garage vehicles of the {args.split} split, mean over vehicles; τ in % of the length\n")
    else:
        res = run(args.data, limit=args.limit, world_axes=args.world_axes, per_scan=rows, thin=args.thin)
        frame = "their x / z axes" if args.world_axes else "each car's own frame"
        print(f"{res['scans']} real car scans ({args.data}), cut in {frame}, mean over scans; τ in % of the "
              "length\n")
    print(table(res))
    if args.per_scan:
        print("\n" + per_scan_table(rows))


if __name__ == "__main__":
    main()
