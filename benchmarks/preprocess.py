"""Preprocessing benchmark: decoupled denoising vs Open3D on the full dense cloud.

    .venv/bin/python -m benchmarks.preprocess [--sizes 1e6 5e6 1e7] [--sparse]

For each size a synthetic garage is made at the default scan density (3 M returns per
36 m × 30 m level; the level grows with the point count, so density — what denoising
depends on — stays fixed), with 0.2 % injected outliers. In separate processes (so peak
RSS is per method):

* ours: ``denoise`` (voxel SOR + ROR, bulk map-back) on the full cloud, and the whole
  ``preprocess`` stage (planes, band, denoise) with its ground/ceiling plane error;
* Open3D 0.20: ``remove_statistical_outlier`` then ``remove_radius_outlier`` on the full
  dense cloud with the same parameters (k, std ratio; radius, min points).

Scored against the generator's outlier labels: precision, recall, F1, and the share of
vehicle points each wrongly removes. ``--sparse`` adds a 1 M-point scan of the full
36 m × 30 m level (a third of the density), the hard case for both.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ._util import markdown_table, peak_rss_gb


def _generate(n: int, out: Path, sparse: bool) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from zvec_core.io import write_cloud
    from zvec_core.synth import GarageConfig, make_garage

    s = 1.0 if sparse else math.sqrt(n / 3_000_000)
    cfg = GarageConfig(seed=n % 97, size=(36.0 * s, 30.0 * s), cars=int(round(30 * s * s)),
                       points=n, surface_density=20)
    g = make_garage(cfg)
    write_cloud(out / "scan.parquet", g.cloud)
    pq.write_table(pa.table({"label": g.label, "cls": g.cls}), out / "labels.parquet")
    (out / "truth.json").write_text(json.dumps({"planes": g.planes, "size": cfg.size}))


def _load(out: Path):
    import pyarrow.parquet as pq

    from zvec_core.io import read_cloud

    cloud = read_cloud(out / "scan.parquet")
    labels = pq.read_table(out / "labels.parquet")
    return cloud, labels.column("label").to_numpy(), labels.column("cls").to_numpy()


def _score(removed: np.ndarray, label: np.ndarray) -> dict:
    out = label == -2
    veh = label >= 0
    tp = int(np.count_nonzero(removed & out))
    p = tp / max(int(removed.sum()), 1)
    r = tp / max(int(out.sum()), 1)
    return {"precision": p, "recall": r, "f1": 2 * p * r / max(p + r, 1e-12),
            "vehicle_lost": float(np.count_nonzero(removed & veh) / max(int(veh.sum()), 1))}


def _ours(out: Path) -> dict:
    from zvec_core.config import PreprocessConfig
    from zvec_core.preprocess import denoise, preprocess

    cloud, label, cls = _load(out)
    cfg = PreprocessConfig()
    t0 = time.perf_counter()
    keep, _ = denoise(cloud.xyz, cfg.denoise)
    t_denoise = time.perf_counter() - t0
    res = {"n": len(cloud), "denoise_s": t_denoise, **_score(~keep, label)}
    t0 = time.perf_counter()
    cleaned, record = preprocess(cloud, cfg)
    res["preprocess_s"] = time.perf_counter() - t0
    truth = json.loads((out / "truth.json").read_text())
    floor = cloud.xyz[cls == 0]
    g_true = np.asarray(truth["planes"]["ground"]["normal"])
    g_fit = np.asarray(record.ground.normal)
    res["ground_err_cm"] = 100 * float(np.abs((floor @ g_fit - record.ground.d)
                                              - (floor @ g_true - truth["planes"]["ground"]["d"])).max())
    if record.ceiling is not None and "ceiling" in truth["planes"]:
        ceil = cloud.xyz[cls == 1]
        c = truth["planes"]["ceiling"]
        res["ceiling_err_cm"] = 100 * float(np.abs((ceil @ np.asarray(record.ceiling.normal) - record.ceiling.d)
                                                   - (ceil @ np.asarray(c["normal"]) - c["d"])).max())
    kept = np.zeros(len(cloud), dtype=bool)
    kept[cleaned.index] = True
    h_true = cloud.xyz @ g_true - truth["planes"]["ground"]["d"]
    in_band = (h_true > cfg.band.min_height) & (h_true <= cfg.band.max_height)
    veh = (label >= 0) & in_band
    res["pipeline_vehicle_lost"] = float(1 - kept[veh].mean())
    out_band = (label == -2) & in_band
    res["pipeline_outlier_recall"] = float(1 - kept[out_band].mean())
    res["peak_rss_gb"] = peak_rss_gb()
    return res


def _open3d(out: Path) -> dict:
    import open3d as o3d

    from zvec_core.config import DenoiseConfig

    cloud, label, _ = _load(out)
    cfg = DenoiseConfig()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    t0 = time.perf_counter()
    pcd2, ind_sor = pcd.remove_statistical_outlier(cfg.sor_neighbors, cfg.sor_std_ratio)
    _, ind_ror = pcd2.remove_radius_outlier(cfg.ror_min_points, cfg.ror_radius)
    seconds = time.perf_counter() - t0
    kept = np.asarray(ind_sor)[np.asarray(ind_ror)]
    removed = np.ones(len(cloud), dtype=bool)
    removed[kept] = False
    return {"n": len(cloud), "denoise_s": seconds, **_score(removed, label),
            "peak_rss_gb": peak_rss_gb()}


def _child(args: list[str]) -> dict:
    res = subprocess.run([sys.executable, "-m", "benchmarks.preprocess", *args],
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e6, 5e6, 1e7])
    ap.add_argument("--sparse", action="store_true", help="add a sparse 1 M 36×30 m scan")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--gen", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.gen:
        _generate(int(float(args.gen[0])), Path(args.gen[1]), args.gen[2] == "sparse")
        print("{}")
        return
    if args.child:
        fn = {"ours": _ours, "open3d": _open3d}[args.child[0]]
        print(json.dumps(fn(Path(args.child[1]))))
        return
    cases = [(int(n), "dense") for n in args.sizes] + ([(1_000_000, "sparse")] if args.sparse else [])
    rows_d, rows_p = [], []
    for n, kind in cases:
        with tempfile.TemporaryDirectory() as tmp:
            _child(["--gen", str(n), tmp, kind])
            ours = _child(["--child", "ours", tmp])
            o3d = _child(["--child", "open3d", tmp])
        label = f"{ours['n'] / 1e6:.1f} M" + (" sparse" if kind == "sparse" else "")
        rows_d.append([label, round(ours["denoise_s"], 2), round(o3d["denoise_s"], 1),
                       round(o3d["denoise_s"] / ours["denoise_s"], 1),
                       round(ours["f1"], 3), round(o3d["f1"], 3),
                       round(ours["f1"] - o3d["f1"], 3),
                       f"{ours['precision']:.3f}/{ours['recall']:.3f}",
                       f"{o3d['precision']:.3f}/{o3d['recall']:.3f}",
                       f"{100 * ours['vehicle_lost']:.2f} %", f"{100 * o3d['vehicle_lost']:.2f} %",
                       round(ours["peak_rss_gb"], 2), round(o3d["peak_rss_gb"], 2)])
        rows_p.append([label, round(ours["preprocess_s"], 2), round(ours["ground_err_cm"], 2),
                       round(ours.get("ceiling_err_cm", float("nan")), 2),
                       f"{100 * ours['pipeline_vehicle_lost']:.2f} %",
                       f"{ours['pipeline_outlier_recall']:.3f}", round(ours["peak_rss_gb"], 2)])
        print(f"done {label}", file=sys.stderr, flush=True)
    print("Denoising the full dense cloud (ours: voxel SOR+ROR + bulk map-back; Open3D: SOR then ROR):\n")
    print(markdown_table(
        ["points", "ours s", "Open3D s", "speed ratio", "F1 ours", "F1 Open3D", "ΔF1",
         "P/R ours", "P/R Open3D", "vehicle pts lost ours", "lost Open3D",
         "RSS ours GB", "RSS Open3D GB"], rows_d))
    print("\nWhole preprocessing stage (planes, 2 m band, denoise) — ours:\n")
    print(markdown_table(
        ["points", "seconds", "ground err cm", "ceiling err cm", "vehicle pts lost (band)",
         "outlier recall (band)", "peak RSS GB"], rows_p))


if __name__ == "__main__":
    main()
