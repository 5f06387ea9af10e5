"""Pool fan-out overhead with real workers (issue 17's target: ≤ 1 s per vehicle).

    .venv/bin/python -m benchmarks.deployments [--points 1.3e6] [--settings genpc.json]

A real `prefect server start`, the two work pools and `prefect deploy --all` from
deployments/prefect.yaml, real process workers for both pools; then the same garage through
`prefect deployment run 'scan/zvec-scan' --watch` twice, each with its own empty store:
``fanout = "in-process"`` (threads on the cpu worker) and ``fanout = "gpu-pool"`` (a batch
on the gpu worker). Overhead per vehicle = (pool − in-process) / vehicles, in the same run.
A third run into a new OUT with the pool's store shows the nightly rerun's share.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

from flows.local_prefect import LocalPrefect


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=float, default=1.3e6)
    ap.add_argument("--settings", type=Path, default=None,
                    help="run settings (TOML/JSON/YAML) merged into every run's config, e.g. a "
                    "[complete] table choosing the genpc backend and its models")
    args = ap.parse_args()
    extra = {}
    if args.settings is not None:
        from zvec_core.config import read_config_file

        extra = read_config_file(args.settings)
    from zvec_core.synth import GarageConfig, make_garage, save_scan

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        n = int(args.points)
        s = math.sqrt(n / 3_000_000)
        g = make_garage(GarageConfig(seed=11, size=(36.0 * s, 30.0 * s), cars=int(round(30 * s * s)),
                                     points=n, surface_density=20))
        scan = save_scan(g, d / "scan.laz")["scan"]
        with LocalPrefect(d) as p:
            for cmd in (("prefect", "work-pool", "create", "cpu", "--type", "process"),
                        ("prefect", "work-pool", "create", "gpu", "--type", "process"),
                        ("prefect", "work-pool", "set-concurrency-limit", "gpu", "1"),
                        ("prefect", "--no-prompt", "deploy", "--all", "--prefect-file",
                         "deployments/prefect.yaml")):
                res = p.cli(*cmd)
                assert res.returncode == 0, res.stdout + res.stderr
            p.start("worker-cpu", "prefect", "worker", "start", "--pool", "cpu")
            p.start("worker-gpu", "prefect", "worker", "start", "--pool", "gpu", "--limit", "1")
            rows = {}
            for name, fanout, store, out in (("in-process", "in-process", "s1", "r1"),
                                             ("gpu-pool", "gpu-pool", "s2", "r2"),
                                             ("gpu-pool rerun, new OUT", "gpu-pool", "s2", "r3")):
                params = {"scan": str(scan), "out": str(d / out), "store": str(d / store),
                          "config": {**extra, "fanout": fanout}}
                t0 = time.perf_counter()
                res = p.cli("prefect", "deployment", "run", "scan/zvec-scan", "--params",
                            json.dumps(params), "--watch")
                rows[name] = time.perf_counter() - t0
                assert res.returncode == 0, res.stdout + res.stderr + p.tail()
            m = json.loads((d / "r2" / "manifest.json").read_text())
        vehicles = m["summary"]["completed"]
        failed = [(d["id"], d["reason"]) for d in m["instances"] if d["status"] == "failed"]
        if failed:
            print(f"{len(failed)} vehicles failed on the gpu pool, e.g. vehicle {failed[0][0]}: {failed[0][1]}")
        backend = m["config"]["complete"]["backend"]
        secs = [d["metrics"].get("stage_seconds") for d in m["instances"] if d["status"] == "completed"]
        if backend != "prior" and secs:
            print(f"{backend}: stage seconds of the first vehicle on the gpu worker {secs[0]}")
        over = (rows["gpu-pool"] - rows["in-process"]) / max(vehicles, 1)
        print(f"{n:,} points, {vehicles} vehicles (seconds from `prefect deployment run` to the "
              "end of --watch, worker poll and process start included)\n")
        print("| run | seconds |\n|---|---|")
        for k, v in rows.items():
            print(f"| {k} | {v:.1f} |")
        print(f"\noverhead of the pool path: {over:.2f} s per vehicle (target ≤ 1 s; ratio {over / 1.0:.2f})")
        print(f"nightly rerun into a new OUT: {rows['gpu-pool rerun, new OUT'] / rows['gpu-pool']:.0%} "
              "of the first pool run")


if __name__ == "__main__":
    main()
