"""End-to-end pipeline benchmark: the scan flow on 2 M and 10 M point garages.

    .venv/bin/python -m benchmarks.pipeline [--sizes 2e6 1e7]

Each size runs in its own process (peak RSS per size): a garage at the default scan
density (the level grows with the point count), then the ``scan`` flow twice against a
fresh store — the second run, into the same run directory, is all cache hits, and a third
into a new run directory (a nightly job) copies the run directory from the store. Prefect's temporary server start-up is
timed separately (a trivial flow before the first run). Targets: 10 M points end to end
≤ 90 s and ≤ 3 GB peak; rerun ≤ 10 % of the first run; rerun into a new OUT ≤ 15 %.

The first run's resident memory is sampled every 50 ms with the stage then running
(``zvec_core.interrupt.stage``, which the flow sets as each stage starts): the peak per
stage, and which stage peaks. With both 1e7 and 3e7 among the sizes, the 30 M run's time
is printed as a ratio of the 10 M run's in the same benchmark run (issue 20: ≤ 3.3×, peak
RSS ≤ 8 GB):

    .venv/bin/python -m benchmarks.pipeline --sizes 1e7 3e7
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


class _StageMemory:
    """Resident memory sampled every ``every`` s in a thread, by the stage then running."""

    def __init__(self, every: float = 0.05):
        import threading

        self.every, self.peaks, self.seconds, self._stop = every, {}, {}, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _rss_gb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30

    def _run(self):
        from zvec_core import interrupt

        last = time.perf_counter()
        while not self._stop.wait(self.every):
            name = getattr(interrupt, "stage", None) or "start"
            self.peaks[name] = max(self.peaks.get(name, 0.0), self._rss_gb())
            now = time.perf_counter()  # wall time by stage, to the sampling interval
            self.seconds[name] = self.seconds.get(name, 0.0) + (now - last)
            last = now

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def garage(n: int):
    """The synthetic garage of ``n`` points these runs scan (seed 11; the 36 m × 30 m,
    30-vehicle level of 3 M points scaled in area with ``n``)."""
    from zvec_core.synth import GarageConfig, make_garage

    s = math.sqrt(n / 3_000_000)
    return make_garage(GarageConfig(seed=11, size=(36.0 * s, 30.0 * s), cars=int(round(30 * s * s)),
                                    points=n, surface_density=20))


def _one(n: int, tmp: Path) -> dict:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ["PREFECT_HOME"] = str(tmp / "prefect-home")
    from prefect import flow

    from flows.scan import scan_flow
    from zvec_core.synth import save_scan

    g = garage(n)
    scan = save_scan(g, tmp / "scan.laz")["scan"]
    del g

    @flow
    def warm_up():
        return 1

    t0 = time.perf_counter()
    warm_up()
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    with _StageMemory() as memory:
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
            "write_s": st.get("write", {}).get("seconds"),
            "hits": m2["summary"]["cache_hits"], "peak_rss_gb": peak_rss_gb(),
            "stage_rss_gb": memory.peaks, "stage_s": memory.seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[2e6, 1e7])
    ap.add_argument("--child", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(_one(int(args.child), Path(tmp))))
        return
    rows, results = [], {}
    for n in args.sizes:
        res = subprocess.run([sys.executable, "-m", "benchmarks.pipeline", "--child", str(n)],
                             capture_output=True, text=True)
        if res.returncode:
            print(res.stderr[-3000:], file=sys.stderr)
            raise SystemExit(res.returncode)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        results[n] = r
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
    stages = ["load", "preprocess", "segment", "normalize", "complete", "write"]
    print("\nThe first run by stage: wall seconds / peak resident memory (GiB):\n")
    mem_rows = []
    for n, r in results.items():
        peaks, secs = r["stage_rss_gb"], r["stage_s"]
        top = max(peaks, key=peaks.get) if peaks else "—"
        mem_rows.append([f"{r['points'] / 1e6:.1f} M",
                         *[f"{secs.get(s_, float('nan')):.1f} s / {peaks.get(s_, float('nan')):.2f}" for s_ in stages],
                         top])
    print(markdown_table(["points", *stages, "peaks in"], mem_rows))
    if 1e7 in results and 3e7 in results:
        a, b = results[1e7], results[3e7]
        ratio = b["first_s"] / a["first_s"]
        print(f"\n30 M vs 10 M, measured in this run: first run {b['first_s']:.0f} s / {a['first_s']:.0f} s = "
              f"{ratio:.2f}× (target ≤ 3.3×); peak RSS {b['peak_rss_gb']:.2f} GB (target ≤ 8 GB), "
              f"in stage {max(b['stage_rss_gb'], key=b['stage_rss_gb'].get)}")


if __name__ == "__main__":
    main()
