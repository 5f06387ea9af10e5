"""The ``zvec`` command line (typer + rich).

Exit codes: 0 success; 1 some vehicles failed, or an internal error (one line naming the
stage and the log file with the full trace); 2 bad input or usage — one line on stderr
naming the file and the problem. No traceback ever reaches the terminal.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from .errors import ConfigError, StageError, ZvecError, first_line

# Without PREFECT_API_URL the scan flow runs against Prefect's temporary (ephemeral) server,
# which Prefect gives 20 s to start; on a busy 2-core machine it took longer (the full suite
# once: `zvec run` ended with exit 1 before its first stage). Set before Prefect is imported
# (its settings are read then); a user's own setting wins.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

app = typer.Typer(
    name="zvec",
    help=(
        "ZVeC: find every parked vehicle in a LiDAR scan of a parking garage, complete its "
        "missing geometry, and put it back into the scene.\n\n"
        "Point clouds: LAS/LAZ 1.1–1.4, PLY (ascii/binary), PCD, Parquet. "
        "Exit codes: 0 ok, 1 vehicles failed or an internal error (the log file is named), "
        "2 bad input or usage."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
)
console = Console(soft_wrap=True)
err_console = Console(stderr=True, highlight=False, soft_wrap=True)
# 0 --quiet (errors and the report's path only), 1 normal, 2 --verbose (log lines too)
_VERBOSITY = {"level": 1}
_GLOBAL_FLAGS = ("--quiet", "-q", "--verbose")


@app.callback()
def _options(
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print only errors and, after a run, the report's path."),
    verbose: bool = typer.Option(False, "--verbose", help="Also print the run's log lines (stderr) and the table of every vehicle."),
) -> None:
    """Options of every command; they may also follow the command (zvec run scan.laz -o out --quiet)."""
    if quiet and verbose:
        raise ConfigError("--quiet and --verbose exclude each other")
    _VERBOSITY["level"] = 0 if quiet else 2 if verbose else 1
    console.quiet = quiet


def _parse_floats(text: str, sep: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.lower().split(sep))
    except ValueError:
        values = ()
    if len(values) != n:
        raise ConfigError(f"{what} must be {n} numbers separated by '{sep}', got {text!r}")
    return values


@app.command()
def info(
    file: Path = typer.Argument(..., help="Point-cloud file (.las .laz .ply .pcd .parquet)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of tables."),
) -> None:
    """Points, bounds, attributes and (for LAS/LAZ) version, point format, scale, offset.

    Example: zvec info scan.laz
    """
    from .io import read_cloud

    t0 = time.perf_counter()
    cloud = read_cloud(file)
    seconds = time.perf_counter() - t0
    world = cloud.world
    lo, hi = world.min(axis=0), world.max(axis=0)
    attrs = {
        name: {
            "dtype": str(values.dtype) + (f"×{values.shape[1]}" if values.ndim == 2 else ""),
            "min": _num(np.min(values)),
            "max": _num(np.max(values)),
        }
        for name, values in cloud.attributes.items()
    }
    las = cloud.meta.get("las")
    from .io import crs_label
    from .report import fmt

    crs = crs_label(cloud.meta)
    summary = {
        "file": str(file),
        "format": cloud.meta.get("format"),
        "points": len(cloud),
        "bounds": {"min": lo.tolist(), "max": hi.tolist()},
        "extent": (hi - lo).tolist(),
        "origin": cloud.origin.tolist(),
        "attributes": attrs,
        "crs": cloud.meta.get("crs"),
        "read_seconds": round(seconds, 3),
        "dropped_non_finite": int(cloud.meta.get("dropped_non_finite", 0)),
    }
    if las:
        summary["las"] = {k: v for k, v in las.items() if k not in ("vlrs", "evlrs")}
        summary["las"]["vlrs"] = [_record_doc(r) for r in las.get("vlrs", ())]
        summary["las"]["evlrs"] = [_record_doc(r) for r in las.get("evlrs", ())]
    if as_json:
        typer.echo(json.dumps(summary, indent=1))
        return
    head = Table(title=f"{file}", show_header=False, title_justify="left")
    head.add_row("format", str(summary["format"]))
    head.add_row("points", f"{len(cloud):,}")
    if summary["dropped_non_finite"]:
        head.add_row("dropped", f"{summary['dropped_non_finite']:,} with NaN or infinite coordinates")
    for axis, a, b in zip("xyz", lo, hi):
        head.add_row(f"{axis} range", f"{a:.3f} … {b:.3f}  ({b - a:.3f} m)")
    head.add_row("local origin", ", ".join(f"{v:.3f}" for v in cloud.origin))
    head.add_row("CRS", crs or "none recorded")
    if las:
        head.add_row("LAS version / point format", f"{las['version']} / {las['point_format']}")
        head.add_row("scale", ", ".join(f"{v:g}" for v in las["scales"]))
        head.add_row("offset", ", ".join(f"{v:.3f}" for v in las["offsets"]))
        if las.get("extra_dims"):
            head.add_row("extra dimensions", ", ".join(f"{n} ({t})" for n, t in las["extra_dims"].items()))
        for key, label in (("vlrs", "VLRs"), ("evlrs", "EVLRs")):
            if las.get(key):
                head.add_row(label, ", ".join(
                    f"{r['user_id']}/{r['record_id']}" + (f" {r['description']!r}" if r["description"] else "")
                    for r in las[key]))
    head.add_row("read in", f"{seconds:.2f} s")
    console.print(head)
    if attrs:
        table = Table(title="attributes", title_justify="left")
        for col in ("name", "dtype", "min", "max"):
            table.add_column(col, justify="left" if col in ("name", "dtype") else "right")
        for name, a in attrs.items():
            table.add_row(name, a["dtype"], fmt(a["min"], 6), fmt(a["max"], 6))
        console.print(table)


def _record_doc(rec: dict) -> dict:
    """A VLR as ``zvec info --json`` shows it: ids, description and size, not the bytes."""
    import base64

    return {"user_id": rec["user_id"], "record_id": rec["record_id"],
            "description": rec["description"], "bytes": len(base64.b64decode(rec["data"]))}


def _num(v):
    v = v.item() if hasattr(v, "item") else v
    return v if isinstance(v, (int, float)) else float(v)


@app.command()
def synth(
    out: Path = typer.Argument(..., help="Scan to write; format from the extension (.laz, .las, .ply, .pcd, .parquet)."),
    seed: int = typer.Option(0, help="Random seed: the same seed gives the same scan."),
    cars: int = typer.Option(30, help="Vehicles to park (capped by the number of bays)."),
    size: str = typer.Option("36x30", help="Level size WxL in metres (x along the aisles)."),
    points: int = typer.Option(3_000_000, help="Scanner returns before outliers (sets the density)."),
    noise: float = typer.Option(0.01, help="Range noise σ along each ray, m."),
    outliers: float = typer.Option(0.002, help="Injected outliers as a fraction of the returns."),
    ramp_slope: float = typer.Option(0.0, help="Slope of the level along y (rise/run, 0.03 = 3 %)."),
    tilt: float = typer.Option(0.0, help="Tilt of the whole scan about a random horizontal axis, degrees."),
    ceiling: bool = typer.Option(True, "--ceiling/--no-ceiling", help="Scan with or without a ceiling."),
    ceiling_height: float = typer.Option(2.7, help="Floor-to-ceiling height, m."),
    clutter: int = typer.Option(12, help="Bins, cones and boxes to scatter."),
    offset: str = typer.Option("537000,4813000,110", help="World origin X,Y,Z (UTM-like), m."),
) -> None:
    """Synthesise a garage scan and its ground-truth sidecar next to it.

    Writes OUT plus OUT-stem.truth.json (vehicles, poses, boxes, planes),
    .truth-labels.parquet (per-point label) and .truth-surfaces.parquet (complete
    vehicle surfaces).

    Example: zvec synth garage.laz --seed 3
    """
    from .io import format_of
    from .synth import GarageConfig, make_garage, save_scan

    format_of(out)
    w, length = _parse_floats(size, "x", 2, "--size")
    try:
        cfg = GarageConfig(
            seed=seed, cars=cars, size=(w, length), points=points, noise=noise,
            outliers=outliers, ramp_slope=ramp_slope, tilt_deg=tilt, ceiling=ceiling,
            ceiling_height=ceiling_height, clutter=clutter,
            offset=_parse_floats(offset, ",", 3, "--offset"),
        )
    except ValueError as exc:
        raise ConfigError(_first_error(exc)) from None
    t0 = time.perf_counter()
    with console.status("[bold]building and scanning the garage…", spinner="dots"):
        scan = make_garage(cfg)
    with console.status(f"[bold]writing {out}…", spinner="dots"):
        paths = save_scan(scan, out)
    seconds = time.perf_counter() - t0
    types: dict[str, int] = {}
    for v in scan.vehicles:
        types[v["body_type"]] = types.get(v["body_type"], 0) + 1
    n_out = int(np.count_nonzero(scan.label == -2))
    seen = [v["seen_fraction"] for v in scan.vehicles]
    console.print(
        f"[green]wrote[/] {paths['scan']}: {len(scan.cloud):,} points, "
        f"{len(scan.vehicles)} vehicles ({', '.join(f'{n} {t}' for t, n in sorted(types.items()))}), "
        f"{n_out:,} outliers, in {seconds:.1f} s"
    )
    if seen:
        console.print(
            f"vehicle surface seen: median {np.median(seen):.0%} (min {min(seen):.0%}, "
            f"max {max(seen):.0%})"
        )
    console.print(f"ground truth: {paths['json']} (+ {paths['labels'].name}, {paths['surfaces'].name})")


@app.command("synth-vehicle")
def synth_vehicle(
    out: Path = typer.Argument(..., help="Partial scan to write (.ply, .laz, ...)."),
    seed: int = typer.Option(0, help="Random seed."),
    view: str = typer.Option("random", help="aisle, side, front, roof, orbit or random."),
    body_type: Optional[str] = typer.Option(None, help="sedan, hatchback, suv, van, pickup (random if unset)."),
    points: int = typer.Option(20000, help="Observed points wanted."),
    noise: float = typer.Option(0.005, help="Range noise σ, m."),
) -> None:
    """Synthesise one vehicle's partial scan and its complete surface (OUT-stem.complete.ply).

    Example: zvec synth-vehicle car.ply --view side --points 20000
    """
    from .cloud import PointCloud
    from .io import format_of, write_cloud
    from .synth import make_partial_vehicle

    format_of(out)
    pv = make_partial_vehicle(seed, body_type=body_type, view=view, points=points, noise=noise)
    complete = out.with_name(out.with_suffix("").name + ".complete.ply")
    write_cloud(complete, PointCloud(pv.surface))
    write_cloud(out, PointCloud(pv.points))
    console.print(
        f"[green]wrote[/] {out}: {len(pv.points):,} points of a {pv.body_type} "
        f"({pv.length:.2f}×{pv.width:.2f}×{pv.height:.2f} m, view {pv.view}, "
        f"{pv.seen_fraction:.0%} of its surface seen); complete surface: {complete}"
    )


@app.command()
def preprocess(
    scan: Path = typer.Argument(..., help="Scan to clean (.las .laz .ply .pcd .parquet)."),
    out: Path = typer.Option(..., "--out", "-o", help="Cleaned cloud to write; format from the extension (LAS in, LAS/LAZ out keeps scale/offset and every attribute)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML/JSON settings; its [preprocess] table (planes, band, denoise) is used."),
    record: Optional[Path] = typer.Option(None, "--record", help="Also write the stage record (planes, counts, seconds) as JSON here."),
) -> None:
    """Remove floor, ceiling and everything above 2 m, then outliers (paper §Data Preprocessing).

    Fits the ground (and ceiling, if any) plane, keeps the height band above the ground
    (ramps and tilted scans included) and removes outliers by SOR + ROR on a voxel copy,
    mapped back to the dense points. Original indices and attributes are kept.

    Example: zvec preprocess scan.laz -o band.laz
    """
    from .config import PreprocessConfig, stage_config
    from .io import atomic_write, format_of, read_cloud, write_cloud
    from .preprocess import preprocess as run_preprocess

    format_of(out)
    cfg = stage_config(PreprocessConfig, config, "preprocess")
    cloud = read_cloud(scan)
    with console.status(f"[bold]preprocessing {len(cloud):,} points…", spinner="dots"):
        cleaned, rec = run_preprocess(cloud, cfg)
    if len(cleaned) == 0:
        raise ConfigError(f"{scan}: nothing left after preprocessing (is the height band right?)")
    write_cloud(out, cleaned)
    if record is not None:
        with atomic_write(record) as f:
            f.write(rec.model_dump_json(indent=1).encode())
    c = rec.counts
    table = Table(title=f"{scan} → {out}", show_header=False, title_justify="left")
    g = rec.ground
    table.add_row("ground", f"normal ({g.normal[0]:+.4f}, {g.normal[1]:+.4f}, {g.normal[2]:+.4f}), "
                  f"tilt {rec.tilt_deg:.2f}°, rmse {100 * g.rmse:.2f} cm")
    table.add_row("ceiling", "none found" if rec.ceiling is None else f"{rec.ceiling_height:.3f} m above ground")
    table.add_row("input", f"{c['input']:,}")
    table.add_row("floor and below", f"-{c['ground_and_below']:,}")
    table.add_row(f"above {cfg.band.max_height:g} m", f"-{c['above_band']:,} ({c.get('above_band_for_roofs', 0):,} up to "
                  f"{rec.roof_top:.2f} m kept aside for tall vehicles' roofs: zvec segment, zvec run)")
    table.add_row("outliers (denoise)", f"-{c['denoise_removed']:,} ({c['outlier_voxels']:,} of {c['voxels']:,} voxels)")
    table.add_row("output", f"{c['output']:,}")
    table.add_row("seconds", f"{rec.seconds['total']:.2f}")
    console.print(table)


@app.command()
def segment(
    scan: Path = typer.Argument(..., help="Scan to segment (.las .laz .ply .pcd .parquet)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for segments.json, bev.png, bev_instances.png and instances/<id>/partial.ply."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML/JSON settings: [preprocess], [segment], [filter] tables."),
    segmenter: Optional[str] = typer.Option(None, help="classical (default, CPU) or sam3 (GPU, gated weights)."),
) -> None:
    """Find the vehicles: preprocess, BEV rasterise, segment, filter (paper Eq. 2).

    Accepted vehicles are written as PLY (double xyz, all attributes, point_index into the
    scan); rejected candidates are listed with their reason. Look at bev_instances.png.

    Example: zvec segment scan.laz -o segments/
    """
    from .bev import rasterize
    from .config import FilterConfig, PreprocessConfig, SegmentConfig, read_config_file, load_config
    from .figures import save_bev, save_bev_instances
    from .instances import lift_and_filter
    from .io import file_sha256, format_of, read_cloud
    from .preprocess import above_band
    from .preprocess import preprocess as run_preprocess
    from .rundir import SEGMENTS_SCHEMA, write_instance_partial, write_json
    from .segment import get_segmenter

    data = read_config_file(config) if config else {}
    seg_data = dict(data.get("segment", {}))
    if segmenter:
        seg_data["backend"] = segmenter
    p_cfg = load_config(PreprocessConfig, data.get("preprocess", {}))
    s_cfg = load_config(SegmentConfig, seg_data)
    f_cfg = load_config(FilterConfig, data.get("filter", {}))
    fmt = format_of(scan)
    cloud = read_cloud(scan)
    seg_impl = get_segmenter(s_cfg)
    if s_cfg.backend == "sam3":
        seg_impl.load()  # fail before any work if the weights are absent
    out.mkdir(parents=True, exist_ok=True)
    stages = {}
    with console.status(f"[bold]preprocessing {len(cloud):,} points…", spinner="dots"):
        cleaned, rec = run_preprocess(cloud, p_cfg)
    stages["preprocess"] = json.loads(rec.model_dump_json())
    with console.status("[bold]segmenting the bird's-eye view…", spinner="dots"):
        t0 = time.perf_counter()
        bev = rasterize(cleaned.xyz, rec.ground, resolution=s_cfg.resolution,
                        band=(p_cfg.band.min_height, p_cfg.band.max_height))
        masks = seg_impl.segment(bev)
        above = above_band(cloud, rec, p_cfg.band)  # (tall vehicles' roofs)
        instances = lift_and_filter(cleaned.xyz, bev, masks, rec.ground, f_cfg, above=cloud.xyz[above],
                                    above_top=rec.roof_top)
        # the cloud the instances' indices are into: the band's kept points, then those above
        segmented = cloud.subset(np.concatenate([np.searchsorted(cloud.index, cleaned.index), above]))
        stages["segment"] = {"seconds": round(time.perf_counter() - t0, 3), "backend": s_cfg.backend,
                             "masks": len(masks), "image_px": list(bev.shape)}
    records = []
    for inst in instances:
        files = {}
        if inst.accepted:
            files["partial"] = write_instance_partial(out, inst.id, segmented, inst.indices)
        records.append({"id": inst.id, "status": "accepted" if inst.accepted else "rejected",
                        "reason": inst.reason, "n_points": len(inst.indices),
                        "score": round(inst.score, 4), "confidence": inst.confidence,
                        "stats": inst.stats.model_dump(),
                        "files": files})
    save_bev(out / "bev.png", bev)
    save_bev_instances(out / "bev_instances.png", bev, instances)
    n_acc = sum(r["status"] == "accepted" for r in records)
    write_json(out / "segments.json", {
        "schema": SEGMENTS_SCHEMA,
        "input": {"path": str(scan), "sha256": file_sha256(scan), "points": len(cloud), "format": fmt},
        "config": {"preprocess": p_cfg.model_dump(), "segment": s_cfg.model_dump(),
                   "filter": f_cfg.model_dump()},
        "stages": stages,
        "instances": records,
        "summary": {"accepted": n_acc, "rejected": len(records) - n_acc},
    })
    console.print(f"[green]{n_acc} vehicles[/] found, {len(records) - n_acc} candidates rejected "
                  f"({stages['segment']['seconds']:.2f} s segmenting); see {out / 'bev_instances.png'}")


@app.command("eval")
def evaluate(
    run: Path = typer.Argument(..., help="Run or segmentation folder (manifest.json or segments.json)."),
    truth: Path = typer.Option(..., "--truth", help="Ground truth: the scan's .truth.json (or the scan itself)."),
    iou: float = typer.Option(0.5, help="IoU at which a found vehicle matches a true one."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Score found vehicles against ground truth: instance precision, recall, mean IoU.

    Scored over the scan points segmentation sees (heights above the true ground plane):
    the height band, and above it up to the ceiling's clearance, where the vehicles taller
    than the band take their roofs back from; IoU ≥ 0.5 matches are unique.

    Example: zvec eval demo_out/run --truth demo_out/garage.laz
    """
    from .metrics import instance_scores
    from .rundir import instance_point_indices, read_instances
    from .synth import load_truth

    doc, insts = read_instances(run)
    gt = load_truth(truth)
    if doc.get("input", {}).get("points") not in (None, len(gt.label)):
        raise ConfigError(f"{truth}: truth has {len(gt.label)} points but the run's input had "
                          f"{doc['input']['points']}")
    found = [instance_point_indices(run, i) for i in insts if i.get("status") != "rejected"]
    conf = doc.get("config", {})
    band = conf.get("preprocess", {}).get("band", {})
    lo, hi = band.get("min_height", 0.05), band.get("max_height", 2.0)
    if conf.get("filter", {}).get("roof_voxel", 0.1) > 0:  # the roofs above the band, taken back
        hi = doc.get("stages", {}).get("preprocess", {}).get("roof_top", hi)
    from .io import read_cloud

    scan = read_cloud(doc["input"]["path"]) if Path(doc["input"]["path"]).is_file() else None
    domain = None
    if scan is not None:
        g = gt.planes["ground"]
        h = (scan.world - gt.origin) @ np.asarray(g["normal"]) - g["d"]
        domain = np.flatnonzero((h > lo) & (h <= hi))
    s = instance_scores(found, gt.label, domain=domain, iou_threshold=iou)
    if as_json:
        typer.echo(json.dumps({k: v for k, v in s.items() if k != "matches"}, indent=1))
        return
    table = Table(title=f"{run} vs {truth}", show_header=False, title_justify="left")
    table.add_row("vehicles (truth)", str(s["n_truth"]))
    table.add_row("found", str(s["n_predicted"]))
    table.add_row("matched (IoU ≥ %.2f)" % iou, str(s["tp"]))
    table.add_row("precision", f"{s['precision']:.3f}")
    table.add_row("recall", f"{s['recall']:.3f}")
    table.add_row("mean IoU of matches", f"{s['mean_iou']:.3f}")
    console.print(table)


@app.command()
def ablation(
    instances: int = typer.Option(20, "--instances", "-n", help="Synthetic near-complete vehicles to test."),
    completer: str = typer.Option("prior", help="Completer to run under each normalisation variant: prior, genpc (GPU) or none."),
    seed: int = typer.Option(0, help="Random seed of vehicles and cuts."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """The normalisation ablation (paper Table 2): complete cut-away vehicles under four
    normalisation variants and score them against the full reference.

    Variants: none (scene coordinates), center, orient (centre + heading), full (Z→Y,
    centre, heading, bbox recentring, unit scale). Distances are divided by each
    reference's largest extent.

    Example: zvec ablation --instances 10
    """
    from .ablation import METRICS, ablation_cases, run_ablation

    impl = _completer(completer)
    if instances < 1:
        raise ConfigError("--instances must be ≥ 1")
    with console.status(f"[bold]completing {instances} vehicles × 4 variants…", spinner="dots"):
        table = run_ablation(impl, ablation_cases(instances, seed=seed))
    if as_json:
        typer.echo(json.dumps(table, indent=1))
        return
    t = Table(title=f"Normalisation ablation ({impl.name} completer, {instances} vehicles; mean ± std, ↓)",
              title_justify="left")
    t.add_column("variant")
    for m in METRICS:
        t.add_column(m, justify="right")
    for variant, row in table.items():
        t.add_row(variant, *[f"{row[m][0]:.4f} ± {row[m][1]:.4f}" for m in METRICS])
    console.print(t)


def _completer(name: str):
    """The completer called ``name``; genpc is refused at once (one line, exit 2) where it
    cannot run — no GPU or no weights — rather than after the input is read."""
    from .complete import get_completer
    from .config import CompleteConfig, load_config

    cfg = load_config(CompleteConfig, {"backend": name})
    if cfg.backend == "genpc":
        from .preflight import genpc_ready

        genpc_ready(cfg.genpc)
    return get_completer(cfg)


def _overrides(segmenter: Optional[str], completer: Optional[str]) -> dict:
    out = {}
    if segmenter:
        out["segment"] = {"backend": segmenter}
    if completer:
        out["complete"] = {"backend": completer}
    return out


def _default_store() -> str:
    from .store import default_store

    return default_store()


@app.command()
def check(
    scan: Path = typer.Argument(..., help="Scan a run would read (.las .laz .ply .pcd .parquet)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run directory a run would write."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML/JSON/YAML run settings."),
    segmenter: Optional[str] = typer.Option(None, help="classical (default) or sam3."),
    completer: Optional[str] = typer.Option(None, help="prior (default; CPU), genpc (GPU and weights: `zvec models status`) or none."),
    store: Optional[str] = typer.Option(None, help="Artifact store: folder or fsspec URL (default $ZVEC_STORE or ~/.cache/zvec/store)."),
) -> None:
    """Preflight only: check in seconds what a run would need, and write nothing.

    The settings (unknown keys and wrong types named), the scan's header (format, points),
    memory, the output folder (writable, not a file, not in use), the store (driver,
    reachable, writable), the model weights on this machine and the device. Exit 0 when a
    run would start; otherwise exit 2 with one line saying what to do.

    Example: zvec check scan.laz --out runs/level2 --config settings.toml
    """
    from .preflight import preflight

    t0 = time.perf_counter()
    _, rows = preflight(scan, out, config, store or _default_store(),
                        overrides=_overrides(segmenter, completer))
    table = Table(title=f"zvec check {scan}", title_justify="left")
    for col in ("check", "verified", "s"):
        table.add_column(col, justify="right" if col == "s" else "left")
    for r in rows:
        table.add_row(r.name, r.detail, f"{r.seconds:.2f}")
    console.print(table)
    console.print(f"[green]ready[/]: a run would start ({time.perf_counter() - t0:.1f} s)")


config_app = typer.Typer(help="The run settings: every key with its default, unit and meaning.",
                         no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("show")
def config_show(
    config: Optional[Path] = typer.Option(None, "--config", help="TOML/JSON/YAML settings to apply over the defaults."),
    as_json: bool = typer.Option(False, "--json", help="Print the effective settings as JSON."),
) -> None:
    """The effective settings (defaults, or a file over them), key by key with units.

    Example: zvec config show --config settings.toml
    """
    from .preflight import check_config

    cfg, where = check_config(config)
    if as_json:
        typer.echo(cfg.model_dump_json(indent=1))
        return
    table = Table(title=f"settings: {where}", title_justify="left")
    table.add_column("key", no_wrap=True)  # whole, to be found and copied
    table.add_column("value", max_width=28, overflow="fold")
    table.add_column("unit", no_wrap=True)
    table.add_column("meaning")
    for key, value, text in _settings_rows(cfg):
        table.add_row(key, json.dumps(value), *_unit(text))
    console.print(table)


def _unit(description: str) -> tuple[str, str]:
    """(unit, meaning) of a setting's description, written "UNIT; meaning" (e.g. "m; RANSAC
    inlier distance"); no unit for a count, a share or a switch."""
    unit, sep, rest = description.partition("; ")
    return (unit, rest) if sep and len(unit) <= 20 else ("", description)


def _settings_rows(model, prefix: str = ""):
    from pydantic import BaseModel

    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        key = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            yield from _settings_rows(value, key + ".")
        else:
            yield key, value, field.description or ""


models_app = typer.Typer(help="Model weights on this machine: where they are, and fetching them "
                         "(the only command that downloads; runs never do).", no_args_is_help=True)
app.add_typer(models_app, name="models")

def _model_table() -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """Each backend's models: [(model id, config files)] (the defaults of the settings)."""
    from .config import GenPCConfig
    from .preflight import genpc_models

    return {"sam3": [("facebook/sam3", ("config.json", "processor_config.json"))],
            "genpc": [(model, configs) for _, model, configs in genpc_models(GenPCConfig())]}



@models_app.command("status")
def models_status() -> None:
    """Which model weights are on this machine (looked up offline).

    Example: zvec models status
    """
    from .preflight import hf_cache_dir, local_weights

    table = Table(title=f"models (Hugging Face cache: {hf_cache_dir()})", title_justify="left")
    for col in ("name", "model id", "on this machine"):
        table.add_column(col)
    for name, models in _model_table().items():
        for model_id, configs in models:
            table.add_row(name, model_id, local_weights(model_id, configs) or "no")
    console.print(table)


@models_app.command("fetch")
def models_fetch(
    name: str = typer.Argument(..., help="sam3 or genpc (SDXL, its depth ControlNet and VAE, Shap-E: ~25 GB)."),
    model: Optional[str] = typer.Option(None, help="Model id to fetch instead of the default (sam3 only)."),
) -> None:
    """Download a backend's weights into the Hugging Face cache (needs internet; SAM 3 is
    gated: accept its licence on huggingface.co and `hf auth login` first).

    Example: zvec models fetch genpc
    """
    table = _model_table()
    if name not in table:
        raise ConfigError(f"unknown model {name!r}; known: {', '.join(table)}")
    if model and name != "sam3":
        raise ConfigError("--model names one model: only for sam3 (set the complete.genpc model settings instead)")
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        raise ConfigError(f"fetching {name} needs huggingface_hub: pip install 'zvec[{name}]'") from None
    for model_id, configs in ([(model, ())] if model else table[name]):
        # a diffusers pipeline keeps its models' weights in subfolders; a model repository
        # at its top (some also hold single-file checkpoints and .bin copies: not fetched)
        kw = {} if name == "sam3" else {"allow_patterns": ["*.json", "*.txt"] + (
            ["*/*.safetensors"] if "model_index.json" in configs else ["*.safetensors"]),
            "ignore_patterns": ["*.fp16.safetensors"]}
        with console.status(f"[bold]downloading {model_id}…", spinner="dots"):
            try:
                path = snapshot_download(model_id, **kw)
            except Exception as exc:  # network, gating, a wrong id: one line
                first = first_line(exc)
                raise ConfigError(f"cannot fetch {model_id}: {type(exc).__name__}: {first[:200]}") from None
        console.print(f"[green]fetched[/] {model_id} → {path}")


@app.command()
def run(
    scan: Path = typer.Argument(..., help="Scan to process (.las .laz .ply .pcd .parquet)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to write (manifest.json, scene_completed.*, instances/, report.html)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML/JSON/YAML run settings ([preprocess], [segment], [filter], [normalize], [complete], fanout)."),
    segmenter: Optional[str] = typer.Option(None, help="classical (default) or sam3."),
    completer: Optional[str] = typer.Option(None, help="prior (default; CPU), genpc (GPU and weights: `zvec models status`) or none."),
    store: Optional[str] = typer.Option(None, help="Artifact store: folder or fsspec URL (default $ZVEC_STORE or ~/.cache/zvec/store)."),
) -> None:
    """Run the whole pipeline on one scan as the Prefect 'scan' flow.

    First the preflight of `zvec check` (seconds; a problem is one line, exit 2, nothing
    written). Uses the Prefect server in PREFECT_API_URL if set, else a temporary local one. Every
    stage is cached by content hash in the store: a rerun skips what is done, and after a
    failure redoes only the failed vehicles. Exit code 1 if some vehicles failed (listed).

    Example: zvec run scan.laz --out runs/level2 --config settings.toml
    """
    from .interrupt import armed
    from .preflight import preflight

    with armed("preflight"):  # Ctrl-C / SIGTERM: one line, children stopped, exit 130 / 143
        # everything that can be known before the first stage, in seconds, before any server
        store = store or _default_store()
        cfg, _ = preflight(scan, out, config, store, overrides=_overrides(segmenter, completer))
        _scan_flow(scan, out, cfg.model_dump(), store, "run", f"running the scan flow on {scan}")


def _scan_flow(scan: Path, out: Path, conf: dict, store: str, command: str, words: str,
               redo: list[int] | None = None) -> None:
    """The scan flow in this process with a status line; Prefect's console logging goes to
    the log file. Exit 1 (the failed vehicles listed) if some vehicles failed."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    from flows.scan import VehiclesFailed, scan_flow

    from .logfile import quiet_console

    from . import interrupt

    quiet_console(command)
    interrupt.set_stage("startup")  # of the Prefect flow run (and a temporary server)
    t0 = time.perf_counter()
    try:
        with _RunProgress(scan, words) as display:
            interrupt.set_status(display)
            manifest = scan_flow(str(scan), str(out), conf, store, redo)
    except VehiclesFailed as exc:
        _print_run(exc.manifest, out, time.perf_counter() - t0)
        err_console.print(f"zvec: {exc}", markup=False)
        raise typer.Exit(1)
    _print_run(manifest, out, time.perf_counter() - t0)


_STAGE_WORDS = {"load": "reading the scan", "preprocess": "preprocessing", "segment": "segmenting",
                "normalize": "normalising the vehicles", "complete": "completing the vehicles",
                "write": "writing the run directory"}
_BAR_WORDS = {"read": "points read", "preprocess": "preprocessing steps", "complete": "vehicles completed"}


class _RunProgress(logging.Handler):
    """The scan flow's progress on the terminal: the stage running (from its "stage NAME"
    log record) and bars for reading, preprocessing and the completion fan-out (records of
    :mod:`zvec_core.progress`). On a terminal a rich display; otherwise (a CI log, a pipe)
    plain lines, a bar's at each quarter; nothing with --quiet; every log line on stderr
    with --verbose."""

    def __init__(self, scan: Path, words: str):
        super().__init__(logging.INFO)
        self.scan, self.words, self.t0 = scan, words, time.perf_counter()
        self.level = _VERBOSITY["level"]
        self.live = self.level > 0 and console.is_terminal
        self.bars: dict[str, int] = {}
        self.printed: dict[str, int] = {}
        self.progress = None
        self.loggers = [logging.getLogger("prefect.flow_runs"), logging.getLogger("zvec.progress")]
        if self.level >= 2:  # --verbose: every record of the run's loggers, on stderr
            self.echo = logging.StreamHandler(sys.stderr)
            self.echo.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
            self.loggers += [logging.getLogger("prefect.task_runs")]
        else:
            self.echo = None

    def __enter__(self):
        if self.live:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn,
                                       TextColumn, TimeElapsedColumn)

            self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                     MofNCompleteColumn(), TimeElapsedColumn(), console=console)
            self.progress.start()
            self.stage_task = self.progress.add_task(f"[bold]{self.words}", total=None)
        elif self.level > 0:
            console.print(f"{self.words}…", highlight=False)
        for lg in self.loggers:
            lg.addHandler(self)
            if self.echo is not None:
                lg.addHandler(self.echo)
        return self

    def __exit__(self, *exc) -> None:
        for lg in self.loggers:
            lg.removeHandler(self)
            if self.echo is not None:
                lg.removeHandler(self.echo)
        self.stop()

    def stop(self) -> None:  # also what zvec_core.interrupt calls before its line
        if self.progress is not None:
            self.progress.stop()
            self.progress = None

    def emit(self, record: logging.LogRecord) -> None:
        try:
            bar = getattr(record, "zvec_progress", None)
            if bar is not None:
                self._bar(*bar)
            elif record.getMessage().startswith("stage "):
                self._stage(record.getMessage()[6:].strip())
        except Exception:  # noqa: BLE001 - a display problem never stops the run
            pass

    def _stage(self, name: str) -> None:
        words = _STAGE_WORDS.get(name, name)
        elapsed = time.perf_counter() - self.t0
        if self.progress is not None:
            self.progress.update(self.stage_task, description=f"[bold]{self.scan.name}: {words}")
        elif self.level > 0:
            console.print(f"[{elapsed:6.1f} s] {self.scan.name}: {words}", markup=False, highlight=False)

    def _bar(self, name: str, done: int, total: int) -> None:
        words = _BAR_WORDS.get(name, name)
        if self.progress is not None:
            if name not in self.bars:
                self.bars[name] = self.progress.add_task(f"  {words}", total=max(total, 1))
            self.progress.update(self.bars[name], completed=done, total=max(total, 1))
            return
        if self.level == 0 or total <= 0:
            return
        quarter = 4 * done // total  # plain lines: at each quarter done
        if quarter > self.printed.get(name, -1 if done == 0 else 0):
            self.printed[name] = quarter
            console.print(f"           {words}: {done:,} of {total:,}", markup=False, highlight=False)


@app.command()
def retry(
    rundir: Path = typer.Argument(..., help="Run directory of an earlier `zvec run` (its manifest.json)."),
    vehicle: Optional[list[int]] = typer.Option(None, "--vehicle", "-v", help="Vehicle id to recompute (repeat for several); default: the failed ones."),
    store: Optional[str] = typer.Option(None, help="Artifact store (default: the one the run used)."),
) -> None:
    """Redo the failed (or the named) vehicles of a run, and nothing else.

    Reads the run's manifest (input, settings, store), recomputes only those vehicles'
    completions — every other stage and vehicle comes from the store — and rewrites the
    scene, manifest and report. Exit 1 if a vehicle still fails.

    Example: zvec retry runs/level2 --vehicle 12 --vehicle 17
    """
    manifest_path = rundir / "manifest.json"
    try:
        doc = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{rundir}: not a ZVeC run directory (no manifest.json)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{manifest_path}: cannot read ({exc})") from None
    known = {d["id"]: d["status"] for d in doc.get("instances", []) if d.get("status") != "rejected"}
    if vehicle:
        unknown = sorted(set(vehicle) - set(known))
        if unknown:
            raise ConfigError(f"{rundir}: no vehicle {', '.join(map(str, unknown))} in this run "
                              f"(vehicles: {', '.join(map(str, sorted(known))) or 'none'})")
        redo = sorted(set(vehicle))
    else:
        redo = sorted(i for i, st in known.items() if st == "failed")
        if not redo:
            console.print(f"nothing to retry: all {len(known)} vehicles of {rundir} completed "
                          "(name some with --vehicle to recompute them)")
            return
    scan = Path(doc["input"]["path"])
    store = store or doc.get("store") or _default_store()
    from .preflight import preflight

    from .interrupt import armed

    with armed("preflight"):
        cfg, _ = preflight(scan, rundir, doc.get("config") or {}, store)
        console.print(f"retrying vehicle{'s' if len(redo) > 1 else ''} {', '.join(map(str, redo))} of {rundir}")
        _scan_flow(scan, rundir, cfg.model_dump(), store, "retry", f"retrying on {scan}", redo)


def _print_run(manifest: dict, out: Path, seconds: float) -> None:
    """The run's summary (as in the report): stages, vehicles, failures; the per-vehicle
    table with --verbose; the last line is the report's path (printed with --quiet too)."""
    from .report import fmt, report_context

    c = report_context(out, manifest)
    s = c["summary"]
    if _VERBOSITY["level"] > 0:
        t = Table(title=f"{c['name']}: {c['input']['points']:,} points, config {c['config_hash']}",
                  title_justify="left")
        for col, just in (("stage", "left"), ("seconds", "right"), ("cache", "left"), ("when computed, s", "right")):
            t.add_column(col, justify=just)
        for r in c["stages"]:
            t.add_row(r["name"], fmt(r["wall"], 3), r["cache"] or "—", fmt(r["seconds"], 3))
        console.print(t)
        rows = [v for v in c["vehicles"] if v["status"] != "rejected"]
        if _VERBOSITY["level"] >= 2 or c["failed"]:
            v_t = Table(title="vehicles" if _VERBOSITY["level"] >= 2 else "failed vehicles", title_justify="left")
            # narrow enough for an 80-column terminal: the reason wraps, nothing else does
            for col in ("id", "status", "conf.", "points", "gen.", "L×W×H m", "CD-L1", "reason"):
                v_t.add_column(col, justify="left" if col in ("status", "reason") else "right",
                               no_wrap=col != "reason")
            for v in rows if _VERBOSITY["level"] >= 2 else c["failed"]:
                style = {"failed": "red", "completed": "green"}.get(v["status"])
                v_t.add_row(str(v["id"]), f"[{style}]{v['status']}[/]" if style else v["status"],
                            fmt(v["confidence"], 2), fmt(v["points"]), fmt(v["generated"]),
                            "×".join(fmt(v[k], 3) for k in ("length", "width", "height")),
                            fmt(v["cd"], 2), v["reason"] or "")
            console.print(v_t)
        console.print(f"[green]{s['completed']} vehicles completed[/], {s['failed']} failed, "
                      f"{s['rejected']} candidates rejected; {s['generated_points']:,} points generated; "
                      f"{s['cache_hits']} vehicles from cache; {seconds:.1f} s")
        console.print(f"scene: {out / manifest['files']['scene']}", highlight=False)
    typer.echo(f"report: {out / 'report.html'}")


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="Folder for the sample scan and its run."),
    seed: int = typer.Option(0, help="Seed of the sample garage."),
) -> None:
    """Synthesise the sample garage (36 m × 30 m, 30 vehicles), run it, print the report path.

    Example: zvec demo --out demo_out
    """
    from .synth import GarageConfig, make_garage, save_scan

    out.mkdir(parents=True, exist_ok=True)
    scan_path = out / "garage.laz"
    if not scan_path.is_file():
        with console.status("[bold]synthesising the sample garage…", spinner="dots"):
            save_scan(make_garage(GarageConfig(seed=seed)), scan_path)
    console.print(f"sample scan: {scan_path} (ground truth: {scan_path.with_suffix('')}.truth.json)")
    run(scan_path, out / "run", None, None, None, str(out / "store"))
    evaluate(out / "run", scan_path, 0.5, False)  # the sample has ground truth: score it


@app.command()
def complete(
    partial: Path = typer.Argument(..., help="One vehicle's partial cloud (.ply .las .laz .pcd .parquet)."),
    out: Path = typer.Option(..., "--out", "-o", help="Completed cloud to write; attribute 'completed' marks generated points."),
    up: str = typer.Option("z", help="Up axis of the input: z (scans) or y."),
    completer: str = typer.Option("prior", help="prior (default; CPU), genpc (GPU and weights) or none."),
    canonical: Optional[Path] = typer.Option(None, help="Also write the canonical completed cloud here."),
    ground: Optional[float] = typer.Option(
        None, help="Height of the ground under the vehicle on the up axis, in the file's (world) "
        "coordinates. Estimated from the points when left out (a view from above never sees it)."),
) -> None:
    """Complete one vehicle: normalise, complete, restore to the input frame.

    Observed points keep their coordinates and attributes; generated points get
    completed = 1 (intensity and gps_time from the vehicle's median).

    Example: zvec complete car.ply --out car_completed.ply --up y
    """
    from .cloud import PointCloud
    from .config import NormalizeConfig
    from .io import format_of, read_cloud, write_cloud
    from .normalize import normalize
    from .recompose import generated_attributes

    format_of(out)
    _check_up(up)
    impl = _completer(completer)
    cloud = read_cloud(partial)
    t0 = time.perf_counter()
    canon, t = normalize(cloud.xyz, NormalizeConfig(input_frame=f"{up}_up"))
    ground_y = None
    if ground is not None:
        ground_y = t.ground_height(cloud.xyz, *_floor_plane(cloud, up, ground))
    done = impl.complete(canon, ground=ground_y)
    gen = t.inverse(done.points[done.generated])
    rows = np.arange(len(cloud))
    attrs = {k: np.concatenate([v, generated_attributes(cloud, rows, len(gen))[k]])
             for k, v in cloud.attributes.items()}
    attrs["completed"] = np.r_[np.zeros(len(cloud), np.uint8), np.ones(len(gen), np.uint8)]
    result = PointCloud(np.concatenate([cloud.xyz, gen]), origin=cloud.origin,
                        index=np.r_[cloud.index, np.full(len(gen), -1)], attributes=attrs,
                        meta=cloud.meta)
    write_cloud(out, result)
    if canonical is not None:
        write_cloud(canonical, PointCloud(done.points, attributes={"completed": done.generated.astype(np.uint8)}))
    console.print(f"[green]wrote[/] {out}: {len(cloud):,} observed + {len(gen):,} generated points "
                  f"({impl.name}, {time.perf_counter() - t0:.2f} s)")
    info = done.info
    if "length" in info:  # what the prior read: the numbers a user would check first
        width_from = {"end faces": "one side and the end faces seen"}.get(
            info.get("symmetry"), "prior: one side seen" if "symmetry" in info else "both sides")
        length_from = {"far wheel": "from the far wheel", "width": "guessed from the width",
                       "observed": "seen"}.get(info.get("length_from"), "")
        console.print(f"  body: {info['length'] * t.scale:.2f} m long ({length_from}), "
                      f"{2 * info['half_width'] * t.scale:.2f} m wide ({width_from})")


@app.command("robustness")
def robustness_cmd(
    inputs: list[Path] = typer.Argument(..., help="Partial vehicle clouds (e.g. ../shared/data/waymo_car/*.ply)."),
    up: str = typer.Option("z", help="Up axis of the inputs: z (scans) or y (the Waymo partials of GenPC)."),
    completer: str = typer.Option("prior", help="prior, genpc (GPU and weights) or none."),
    seed: int = typer.Option(0, help="Downsampling seed."),
    ground: Optional[float] = typer.Option(
        None, help="Height of the floor under the vehicles on the up axis, in the files' (world) "
        "coordinates, e.g. for vehicles cut from one scan. Every completion then keeps to it, as in "
        "the pipeline; estimated from each input's points when left out."),
    truth: Optional[list[Path]] = typer.Option(
        None, "--truth", help="A true (complete) surface of each input, in the same order and frame "
        "(repeat the option): each completion is then scored against it, F-score at --tau and CD-L1."),
    tau: float = typer.Option(0.05, help="F-score threshold in the files' units (metres for scans)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
    report: Optional[Path] = typer.Option(
        None, "--report", help="A run directory whose report gets this table (written to its "
        "robustness.json, and its report.html rendered again), e.g. for that run's own vehicles."),
) -> None:
    """Paper Table 3: downsample inputs to 50/25/10/5/1 %, complete, report KL divergences
    of completed(down) vs raw(down), raw(full) and completed(full), with the protocol's noise
    floor (two disjoint halves of each input); with --truth, also the accuracy of every
    completion against the true surface (KL measures agreement, not accuracy).

    Example: zvec robustness car.ply --truth car_surface.ply --up z"""
    if report is not None and not (report / "manifest.json").is_file():
        raise ConfigError(f"{report}: not a ZVeC run directory (no manifest.json) for --report")
    from .config import NormalizeConfig
    from .io import read_cloud
    from .robustness import kl_noise_floor, robustness

    _check_up(up)
    if truth and len(truth) != len(inputs):
        raise ConfigError(f"--truth given {len(truth)} times for {len(inputs)} inputs: one per input, in order")
    impl = _completer(completer)
    read = [read_cloud(p) for p in inputs]
    clouds = [c.xyz for c in read]
    # a truth file in the inputs' frame: the same origin as its input (local coordinates)
    truths = [read_cloud(p).world - c.origin for p, c in zip(truth, read)] if truth else None
    floors = None if ground is None else [_floor_plane(c, up, ground) for c in read]
    frame = NormalizeConfig(input_frame=f"{up}_up")
    with console.status(f"[bold]completing {len(clouds)} inputs at 5 sparsity levels…", spinner="dots"):
        res = robustness(impl, clouds, seed=seed, normalize_config=frame, floors=floors, truths=truths, tau=tau)
        floor = kl_noise_floor(clouds, frame, seed)
    if report is not None:
        _robustness_into_report(report, res, floor, inputs, impl.name, seed, tau, bool(truths))
    if as_json:
        typer.echo(json.dumps({**{str(k): v for k, v in res.items()}, "kl_noise_floor": floor}, indent=1))
        return
    t = Table(title=f"Completion under downsampling ({impl.name}, {len(clouds)} inputs; KL ↓)", title_justify="left")
    for col in ("retained", "KL vs raw (down)", "KL vs raw (full)", "KL vs completed (full)"):
        t.add_column(col, justify="right")
    if truths:
        t.add_column(f"F@{tau:g} vs truth ↑", justify="right")
        t.add_column("CD-L1 vs truth ↓", justify="right")
        t.add_row("100 %", "—", "—", "—", f"{res['full']['f_score']:.3f}", f"{res['full']['cd_l1']:.4f}")
    for r, row in res.items():
        if r == "full":
            continue
        cells = [f"{100 * r:g} %", f"{row['vs_raw_down']:.4f}", f"{row['vs_raw_full']:.4f}",
                 f"{row['vs_completed_full']:.4f}"]
        t.add_row(*cells, *((f"{row['f_score']:.3f}", f"{row['cd_l1']:.4f}") if truths else ()))
    console.print(t)
    console.print(f"KL noise floor of the protocol (two disjoint random halves of each input, "
                  f"resampled alike): {floor:.4f}")


def _robustness_into_report(run: Path, res: dict, floor: float, inputs: list[Path], completer: str,
                            seed: int, tau: float, truths: bool) -> None:
    """``RUN/robustness.json`` (the table as the report shows it) and the report again."""
    from .report import ROBUSTNESS, write_report
    from .rundir import write_json

    columns = ["KL vs raw (down)", "KL vs raw (full)", "KL vs completed (full)"]
    keys = ["vs_raw_down", "vs_raw_full", "vs_completed_full"]
    if truths:
        columns += [f"F@{tau:g} vs truth", "CD-L1 vs truth"]
        keys += ["f_score", "cd_l1"]
    rows = [["100 %", None, None, None, *((res["full"]["f_score"], res["full"]["cd_l1"]) if truths else ())]] \
        if truths else []
    rows += [[f"{100 * r:g} %", *(row.get(k) for k in keys)] for r, row in res.items() if r != "full"]
    protocol = ("Each input randomly downsampled (seed %d) to 50/25/10/5/1 %% of its points and completed "
                "(%s); KL of 3-D occupancy histograms, 32³ bins over the common box, on 16 384 even "
                "samples of each cloud (paper Table 3)%s." % (
                    seed, completer, f"; F-score at {tau:g} and CD-L1 against the true surface" if truths else ""))
    write_json(run / ROBUSTNESS, {"protocol": protocol, "columns": columns, "rows": rows,
                                  "kl_noise_floor": floor, "inputs": [str(p) for p in inputs],
                                  "completer": completer, "seed": seed, "tau": tau})
    write_report(run, json.loads((run / "manifest.json").read_text()))
    err_console.print(f"robustness table added to {run / 'report.html'}")  # stdout: the table or JSON


def _check_up(up: str) -> None:
    if up not in ("z", "y"):
        raise ConfigError(f"--up must be z or y, got {up!r}")


def _floor_plane(cloud, up: str, ground: float) -> tuple:
    """(normal, d) of a level floor at world height ``ground`` on the ``up`` axis, in the
    cloud's local coordinates (those of ``cloud.xyz``)."""
    axis = 2 if up == "z" else 1
    return np.eye(3)[axis], ground - cloud.origin[axis]


def _first_error(exc: Exception) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        e = errors()[0]
        where = ".".join(str(p) for p in e.get("loc", ()))
        return f"bad setting {where}: {e.get('msg')}"
    return str(exc)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: ZVeC errors become one line on stderr and exit code 2; an
    unexpected error one line naming the stage (or command) and the log file that holds
    its traceback, exit code 1."""
    from .logfile import log_exception

    args = sys.argv[1:] if argv is None else list(argv)
    # --quiet / --verbose anywhere on the line (no command has options of those names)
    args = [a for a in args if a in _GLOBAL_FLAGS] + [a for a in args if a not in _GLOBAL_FLAGS]
    command = next((a for a in args if not a.startswith("-")), "zvec")
    try:
        app(args=args, prog_name="zvec", standalone_mode=True)
    except ZvecError as exc:
        err_console.print(f"zvec: error: {exc}", markup=False)
        sys.exit(exc.exit_code)
    except StageError as exc:
        log = log_exception(exc.stage, exc.cause)
        err_console.print(f"zvec: internal error in stage {exc.stage}: {exc} (full trace in {log})",
                          markup=False)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        err_console.print("zvec: interrupted", markup=False)
        sys.exit(130)
    except Exception as exc:  # a bug: one line here, the trace in the log file
        log = log_exception(command, exc)
        err_console.print(f"zvec: internal error in {command}: {StageError(command, exc)} "
                          f"(full trace in {log})", markup=False)
        sys.exit(1)


if __name__ == "__main__":
    main()
