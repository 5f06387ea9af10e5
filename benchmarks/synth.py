"""Synthetic garage generation speed: target ≤ 60 s for 36 m × 30 m, ~30 cars, 2–4 M points.

    .venv/bin/python -m benchmarks.synth [--points 3000000] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from zvec_core.synth import GarageConfig, make_garage, save_scan

from ._util import markdown_table, peak_rss_gb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3_000_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            t0 = time.perf_counter()
            scan = make_garage(GarageConfig(seed=seed, points=args.points))
            gen = time.perf_counter() - t0
            t0 = time.perf_counter()
            save_scan(scan, Path(tmp) / f"g{seed}.laz")
            write = time.perf_counter() - t0
            seen = np.median([v["seen_fraction"] for v in scan.vehicles])
            rows.append([seed, len(scan.cloud), len(scan.vehicles),
                         len({v["body_type"] for v in scan.vehicles}), round(seen, 2),
                         round(gen, 2), round(write, 2), round(gen + write, 2),
                         round((gen + write) / 60.0, 3)])
    print(markdown_table(["seed", "points", "vehicles", "types", "median seen", "generate s",
                          "write LAZ+truth s", "total s", "ratio to 60 s target"], rows))
    print(f"peak RSS {peak_rss_gb():.2f} GiB")


if __name__ == "__main__":
    main()
