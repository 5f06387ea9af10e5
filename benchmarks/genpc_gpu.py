"""The GenPC backend on real car scans, beside the prior backend: seconds and GPU memory per
vehicle, the paper's metrics, and the real-scan hole-filling table.

    .venv/bin/python -m benchmarks.genpc_gpu [--data ../shared/data/waymo_car] [--limit N]
        [--config genpc.toml] [--no-holes]

For a GPU machine with the weights in place (`zvec models fetch genpc`: SDXL base, the
xinsir depth ControlNet, the fp16-fixed SDXL VAE, Shap-E). Where the backend cannot run
(no GPU, no weights) it says what is missing in one line and exits 2. ``--config`` reads
``[complete.genpc]`` settings (a TOML/JSON/YAML run-settings file), e.g. to point the
models at local folders or to set ``device = "cpu"``.

Per vehicle (the Waymo partials, Y-up, normalised as the pipeline does): seconds and peak
GPU memory of the genpc completion and its stages, points generated, and the paper's
metrics of each backend's completion — surface smoothness, density CV, voxel coverage on
16 384 even samples, and KL / CD-L1 against the partial (how far the completion strays
from what was measured). Then ``benchmarks.holes`` with none / prior / genpc.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ._util import markdown_table
from .holes import DATA, run as holes_run, table as holes_table


def _configs(settings: Path | None):
    from zvec_core.config import CompleteConfig, load_config, read_config_file

    genpc = {}
    if settings is not None:
        genpc = read_config_file(settings).get("complete", {}).get("genpc", {})
    return {"prior": CompleteConfig(backend="prior"),
            "genpc": load_config(CompleteConfig, {"backend": "genpc", "genpc": genpc})}


def _metrics(partial: np.ndarray, completed: np.ndarray) -> dict:
    from zvec_core.metrics import chamfer, kl_occupancy, no_reference_metrics, uniform_resample

    out = no_reference_metrics(uniform_resample(completed))
    out["kl_vs_partial"] = kl_occupancy(partial, completed)
    out["cd_l1_vs_partial"] = chamfer(completed, partial)[0]
    return out


def per_vehicle(files: list[Path], configs: dict) -> list[dict]:
    from zvec_core.complete import get_completer
    from zvec_core.config import NormalizeConfig
    from zvec_core.io import read_cloud
    from zvec_core.normalize import normalize

    rows = []
    for f in files:
        can, _ = normalize(read_cloud(f).world, NormalizeConfig(input_frame="y_up"))
        row = {"scan": f.stem, "points": len(can)}
        for name in ("prior", "genpc"):
            t0 = time.perf_counter()
            done = get_completer(configs[name]).complete(can)
            row[name] = {"seconds": time.perf_counter() - t0, "generated": done.n_generated,
                         "info": done.info, **_metrics(can, done.points)}
        rows.append(row)
        g = row["genpc"]
        print(f"  {f.stem}: genpc {g['seconds']:.1f} s, GPU {g['info'].get('gpu_peak_mb')} MB, "
              f"{g['generated']} generated; prior {row['prior']['seconds']:.2f} s", flush=True)
    return rows


def vehicle_table(rows: list[dict]) -> str:
    out = []
    for r in rows:
        g, p = r["genpc"], r["prior"]
        st = g["info"].get("stage_seconds", {})
        out.append([r["scan"], r["points"], round(g["seconds"], 2), g["info"].get("gpu_peak_mb") or "—",
                    " / ".join(f"{st.get(k, 0):.1f}" for k in ("depth_prompt", "depth_to_image", "image_to_3d", "fusion")),
                    g["generated"], p["generated"],
                    f"{g['cd_l1_vs_partial']:.4f} / {p['cd_l1_vs_partial']:.4f}",
                    f"{g['kl_vs_partial']:.3f} / {p['kl_vs_partial']:.3f}",
                    f"{g['surface_smoothness']:.4f} / {p['surface_smoothness']:.4f}",
                    f"{g['density_cv']:.3f} / {p['density_cv']:.3f}",
                    f"{g['voxel_coverage']:.3f} / {p['voxel_coverage']:.3f}"])
    return markdown_table(["scan", "points", "genpc s", "GPU MB (peak)", "s: prompt / image / 3D / fusion",
                           "generated genpc", "generated prior", "CD-L1 vs partial (genpc / prior)",
                           "KL vs partial", "smoothness", "density CV", "voxel coverage"], out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--limit", type=int, default=None, help="first N scans only")
    ap.add_argument("--config", type=Path, default=None, help="run settings with a [complete.genpc] table")
    ap.add_argument("--no-holes", action="store_true", help="skip the hole-filling table")
    args = ap.parse_args()

    from zvec_core.errors import ZvecError
    from zvec_core.preflight import genpc_ready

    try:
        configs = _configs(args.config)
        ready = genpc_ready(configs["genpc"].genpc)
    except ZvecError as exc:
        print(f"genpc_gpu: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    files = sorted(Path(args.data).glob("*.ply"))[: args.limit]
    if not files:
        raise SystemExit(f"no .ply scans in {args.data}")
    print("genpc: " + "; ".join(f"{r.name} {r.detail}" for r in ready))
    print(f"{len(files)} real car scans ({args.data})\n")
    rows = per_vehicle(files, configs)
    g = np.array([r["genpc"]["seconds"] for r in rows])
    mem = [m for m in (r["genpc"]["info"].get("gpu_peak_mb") for r in rows) if m is not None]
    where = f"peak GPU memory {max(mem):.0f} MB" if mem else "on the CPU (no GPU memory)"
    print(f"\ngenpc: {np.median(g):.1f} s per vehicle (median; max {g.max():.1f}), {where}\n")
    print(vehicle_table(rows))
    if not args.no_holes:
        print("\nReal-scan holes (benchmarks.holes; mean over scans; τ in % of the length)\n")
        res = holes_run(args.data, backends=("none", "prior", "genpc"), limit=args.limit, configs=configs)
        print(holes_table(res))


if __name__ == "__main__":
    main()
