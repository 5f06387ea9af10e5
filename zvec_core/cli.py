"""The ``zvec`` command line (typer + rich).

Exit codes: 0 success; 2 bad input or usage — one line on stderr naming the file and the
problem, no traceback.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from .errors import ConfigError, ZvecError

app = typer.Typer(
    name="zvec",
    help=(
        "ZVeC: find every parked vehicle in a LiDAR scan of a parking garage, complete its "
        "missing geometry, and put it back into the scene.\n\n"
        "Point clouds: LAS/LAZ 1.2–1.4, PLY (ascii/binary), PCD, Parquet. "
        "Exit codes: 0 ok, 2 bad input or usage."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
console = Console(soft_wrap=True)
err_console = Console(stderr=True, highlight=False, soft_wrap=True)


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
    """Points, bounds, attributes and (for LAS/LAZ) version, point format, scale, offset."""
    from .io import read_cloud

    t0 = time.perf_counter()
    cloud = read_cloud(file)
    seconds = time.perf_counter() - t0
    world = cloud.world
    lo, hi = world.min(axis=0), world.max(axis=0)
    attrs = {
        name: {
            "dtype": str(values.dtype),
            "min": _num(np.min(values)),
            "max": _num(np.max(values)),
        }
        for name, values in cloud.attributes.items()
    }
    las = cloud.meta.get("las")
    summary = {
        "file": str(file),
        "format": cloud.meta.get("format"),
        "points": len(cloud),
        "bounds": {"min": lo.tolist(), "max": hi.tolist()},
        "extent": (hi - lo).tolist(),
        "origin": cloud.origin.tolist(),
        "attributes": attrs,
        "read_seconds": round(seconds, 3),
    }
    if las:
        summary["las"] = las
    if as_json:
        typer.echo(json.dumps(summary, indent=1))
        return
    head = Table(title=f"{file}", show_header=False, title_justify="left")
    head.add_row("format", str(summary["format"]))
    head.add_row("points", f"{len(cloud):,}")
    for axis, a, b in zip("xyz", lo, hi):
        head.add_row(f"{axis} range", f"{a:.3f} … {b:.3f}  ({b - a:.3f} m)")
    head.add_row("local origin", ", ".join(f"{v:.3f}" for v in cloud.origin))
    if las:
        head.add_row("LAS version / point format", f"{las['version']} / {las['point_format']}")
        head.add_row("scale", ", ".join(f"{v:g}" for v in las["scales"]))
        head.add_row("offset", ", ".join(f"{v:.3f}" for v in las["offsets"]))
        if las.get("extra_dims"):
            head.add_row("extra dimensions", ", ".join(las["extra_dims"]))
    head.add_row("read in", f"{seconds:.2f} s")
    console.print(head)
    if attrs:
        table = Table(title="attributes", title_justify="left")
        for col in ("name", "dtype", "min", "max"):
            table.add_column(col, justify="left" if col in ("name", "dtype") else "right")
        for name, a in attrs.items():
            table.add_row(name, a["dtype"], _fmt(a["min"]), _fmt(a["max"]))
        console.print(table)


def _num(v):
    v = v.item() if hasattr(v, "item") else v
    return v if isinstance(v, (int, float)) else float(v)


def _fmt(v) -> str:
    return f"{v:,}" if isinstance(v, int) else f"{v:.6g}"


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
    """Synthesise one vehicle's partial scan and its complete surface (OUT-stem.complete.ply)."""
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
    table.add_row(f"above {cfg.band.max_height:g} m", f"-{c['above_band']:,}")
    table.add_row("outliers (denoise)", f"-{c['denoise_removed']:,} ({c['outlier_voxels']:,} of {c['voxels']:,} voxels)")
    table.add_row("output", f"{c['output']:,}")
    table.add_row("seconds", f"{rec.seconds['total']:.2f}")
    console.print(table)


def _first_error(exc: Exception) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        e = errors()[0]
        where = ".".join(str(p) for p in e.get("loc", ()))
        return f"bad setting {where}: {e.get('msg')}"
    return str(exc)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: ZVeC errors become one line on stderr and exit code 2."""
    try:
        app(args=argv, prog_name="zvec")
    except ZvecError as exc:
        err_console.print(f"zvec: error: {exc}", markup=False)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        err_console.print("zvec: interrupted", markup=False)
        sys.exit(130)


if __name__ == "__main__":
    main()
