"""End-to-end pipeline benchmark: the scan flow on 2 M and 10 M point garages.

    .venv/bin/python -m benchmarks.pipeline [--sizes 2e6 1e7]

Each size runs in its own process (peak RSS per size): a garage at the default scan
density (the level grows with the point count), then the ``scan`` flow twice against a
fresh store — the second run, into the same run directory, is all cache hits, and a third
into a new run directory (a nightly job) copies the run directory from the store. Prefect's temporary server start-up is
timed separately (a trivial flow before the first run). Targets: 10 M points end to end
≤ 90 s and ≤ 3 GB peak; rerun ≤ 10 % of the first run; rerun into a new OUT ≤ 15 %.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ._util import markdown_table, peak_rss_gb


def _one(n: int, tmp: Path) -> dict:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ["PREFECT_HOME"] = str(tmp / "prefect-home")
    from prefect import flow

    from flows.scan import scan_flow
    from zvec_core.synth import GarageConfig, make_garage, save_scan

    s = math.sqrt(n / 3_000_000)
    g = make_garage(GarageConfig(seed=11, size=(36.0 * s, 30.0 * s), cars=int(round(30 * s * s)),
                                 points=n, surface_density=20))
    scan = save_scan(g, tmp / "scan.laz")["scan"]
    del g

    @flow
    def warm_up():
        return 1

    t0 = time.perf_counter()
    warm_up()
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    m1 = scan_flow(str(scan), str(tmp / "run1"), None, str(tmp / "store"))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    m2 = scan_flow(str(scan), str(tmp / "run1"), None, str(tmp / "store"))  # rerun in place
    second = time.perf_counter() - t0
    t0 = time.perf_counter()
    scan_flow(str(scan), str(tmp / "run2"), None, str(tmp / "store"))  # rerun into a new OUT
    third = time.perf_counter() - t0
    st = m1["stages"]
    return {"points": m1["input"]["points"], "vehicles": m1["summary"]["completed"],
            "startup_s": startup, "first_s": first, "rerun_s": second, "rerun_new_s": third,
            "load_s": st["load"]["seconds"], "preprocess_s": st["preprocess"]["seconds"],
            "segment_s": st["segment"]["seconds"], "complete_cpu_s": st["complete"]["seconds"],
            "hits": m2["summary"]["cache_hits"], "peak_rss_gb": peak_rss_gb()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[2e6, 1e7])
    ap.add_argument("--child", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(_one(int(args.child), Path(tmp))))
        return
    rows = []
    for n in args.sizes:
        res = subprocess.run([sys.executable, "-m", "benchmarks.pipeline", "--child", str(n)],
                             capture_output=True, text=True)
        if res.returncode:
            print(res.stderr[-3000:], file=sys.stderr)
            raise SystemExit(res.returncode)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append([f"{r['points'] / 1e6:.1f} M", r["vehicles"], round(r["startup_s"], 1),
                     round(r["first_s"], 1), round(r["load_s"], 2), round(r["preprocess_s"], 2),
                     round(r["segment_s"], 2), round(r["complete_cpu_s"], 1),
                     round(r["rerun_s"], 1), f"{100 * r['rerun_s'] / r['first_s']:.0f} %",
                     round(r["rerun_new_s"], 1), f"{100 * r['rerun_new_s'] / r['first_s']:.0f} %",
                     r["hits"], round(r["peak_rss_gb"], 2)])
        print(f"done {n:g}", file=sys.stderr, flush=True)
    print(markdown_table(["points", "vehicles", "Prefect start s", "first run s", "load s",
                          "preprocess s", "segment s", "completion CPU s (sum)", "rerun s",
                          "rerun / first", "rerun new OUT s", "new OUT / first", "cache hits",
                          "peak RSS GB"], rows))


if __name__ == "__main__":
    main()
