"""What a person looks at: ``OUT/report.html``, and the same summary as markdown (the
Prefect UI's artifact) and as rows for the terminal.

The page is rendered from ``templates/report.html.j2`` (Jinja2, autoescaped) and works
offline: its pictures lie in ``figures/``, the 3D viewer's data in ``viewer/`` with
plotly.js copied there from the plotly package (:mod:`zvec_core.viewer`), and the little
JavaScript of its own (sorting the table, loading a cloud into the viewer) is in the page.
Nothing is fetched from a network.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from .io import atomic_write
from .viewer import PLOTLY_JS, ensure_plotly

ROBUSTNESS = "robustness.json"  # written beside the manifest by `zvec robustness --report OUT`
STAGE_ORDER = ("load", "preprocess", "segment", "normalize", "complete")

# the per-vehicle metrics drawn as histograms (paper Figure 3: no-reference metrics left,
# full-reference metrics right), with the direction that is better
HISTOGRAMS = {
    "no-reference (the completed vehicle alone)": (
        ("surface_smoothness", "surface smoothness", "lower is smoother"),
        ("density_cv", "density CV", "lower is more even"),
        ("voxel_coverage", "voxel coverage", "higher is fuller")),
    "completed vs measured (full-reference)": (
        ("chamfer_l1_vs_partial", "CD-L1 vs partial", "canonical units"),
        ("kl_vs_partial", "KL vs partial", "occupancy, 32³ bins"),
        ("n_generated", "points generated", "per vehicle")),
    "segmentation": (("confidence", "vehicle confidence", "how well the instance fits a vehicle"),),
}


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]


def _num(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def fmt(v, digits: int = 4) -> str:
    """A cell's text: numbers to ``digits`` significant figures, thousands separated."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:,.0f}" if abs(v) >= 10 ** digits else f"{v:.{digits}g}"
    return str(v)


def _histogram(values: list[float], bins: int = 12) -> dict | None:
    vals = np.asarray([v for v in values if v is not None], float)
    if len(vals) == 0:
        return None
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-3), hi + 0.5 * max(abs(hi), 1e-3)
    counts, edges = np.histogram(vals, bins=bins, range=(lo, hi))
    return {"counts": counts.tolist(), "lo": lo, "hi": hi, "max": int(counts.max()), "n": len(vals),
            "median": float(np.median(vals)), "edges": edges.tolist()}


def _stages(manifest: dict) -> list[dict]:
    stages = manifest.get("stages", {})
    rows = []
    for name in [*STAGE_ORDER, *(k for k in stages if k not in STAGE_ORDER)]:
        doc = stages.get(name)
        if not isinstance(doc, dict):
            continue
        wall = _num(doc.get("wall_seconds"))
        seconds = _num(doc.get("seconds"))
        steps = doc.get("seconds_by_step") or {}
        rows.append({"name": name, "wall": wall, "seconds": seconds, "cache": doc.get("cache"),
                     "steps": {k: v for k, v in steps.items() if _num(v) is not None and k != "total"}})
    longest = max([r["wall"] if r["wall"] is not None else (r["seconds"] or 0) for r in rows] + [1e-9])
    for r in rows:
        shown = r["wall"] if r["wall"] is not None else (r["seconds"] or 0)
        r["share"] = 100.0 * shown / longest
    return rows


def _vehicle_rows(manifest: dict) -> list[dict]:
    rows = []
    for inst in manifest["instances"]:
        m, st, files = inst.get("metrics") or {}, inst.get("stats") or {}, inst.get("files") or {}
        rows.append({
            "id": inst["id"], "status": inst["status"], "reason": inst.get("reason"),
            "confidence": _num(inst.get("confidence")), "points": inst.get("n_points"),
            "generated": m.get("n_generated"), "view": st.get("view"),
            "length": _num(st.get("length")), "width": _num(st.get("width")),
            # the vehicle's top: its roof's above the band where it took one back, else the band's H
            "height": _num(max(st.get("height") or 0.0, st["roof_height"]) if st.get("roof_height") else st.get("height")),
            "cd": _num(m.get("chamfer_l1_vs_partial")), "kl": _num(m.get("kl_vs_partial")),
            "smoothness": _num(m.get("surface_smoothness")), "coverage": _num(m.get("voxel_coverage")),
            "seconds": _num(m.get("seconds")), "cache": inst.get("cache"),
            "picture": files.get("picture"), "view3d": files.get("view3d"),
            "links": {k: files[k] for k in ("partial", "completed") if k in files},
        })
    return rows


def report_context(out: Path, manifest: dict) -> dict:
    """Everything the page, the markdown and the terminal summary show."""
    s, inp = manifest["summary"], manifest["input"]
    vehicles = _vehicle_rows(manifest)
    completed = [i for i in manifest["instances"] if i["status"] == "completed"]
    hist_groups = []
    for group, metrics in HISTOGRAMS.items():
        items = []
        for key, label, note in metrics:
            if key == "confidence":
                values = [_num(i.get("confidence")) for i in manifest["instances"] if i["status"] != "rejected"]
            else:
                values = [_num((i.get("metrics") or {}).get(key)) for i in completed]
            h = _histogram(values)
            if h is not None:
                items.append({"key": key, "label": label, "note": note, **h})
        if items:
            hist_groups.append({"title": group, "items": items})
    robustness = None
    try:
        robustness = json.loads((out / ROBUSTNESS).read_text())
    except (OSError, json.JSONDecodeError):
        pass
    views = {"scene": {"src": manifest.get("files", {}).get("viewer"), "title": "whole scene"}}
    views.update({f"vehicle_{v['id']}": {"src": v["view3d"], "title": f"vehicle {v['id']}"}
                  for v in vehicles if v["view3d"]})
    views = {k: v for k, v in views.items() if v["src"]}
    software = manifest.get("software") or {}
    return {
        "name": Path(inp["path"]).name, "input": inp, "summary": s, "config_hash": config_hash(manifest["config"]),
        "software": software, "store": manifest.get("store"), "files": manifest.get("files", {}),
        "stages": _stages(manifest), "vehicles": vehicles,
        "rejected": [v for v in vehicles if v["status"] == "rejected"],
        "failed": [v for v in vehicles if v["status"] == "failed"],
        "histograms": hist_groups, "robustness": robustness, "views": views, "plotly": PLOTLY_JS,
        "mean_confidence": _mean([v["confidence"] for v in vehicles if v["status"] == "completed"]),
    }


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _environment():
    from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape

    env = Environment(loader=PackageLoader("zvec_core", "templates"), autoescape=select_autoescape(["html", "j2"]),
                      undefined=StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["fmt"] = fmt
    return env


def render_report(out: Path, manifest: dict) -> str:
    ctx = report_context(Path(out), manifest)
    return _environment().get_template("report.html.j2").render(**ctx)


def write_report(out: Path, manifest: dict) -> Path:
    """Write ``OUT/report.html`` (atomically) and the plotly.js it loads."""
    out = Path(out)
    if (manifest.get("files") or {}).get("viewer"):
        ensure_plotly(out)
    path = out / "report.html"
    with atomic_write(path) as f:
        f.write(render_report(out, manifest).encode())
    return path


def summary_markdown(out: Path, manifest: dict, max_rows: int = 60) -> str:
    """The report's summary as markdown (the Prefect UI's ``zvec-summary`` artifact)."""
    c = report_context(Path(out), manifest)
    s, inp = c["summary"], c["input"]
    lines = [f"# {c['name']}", "",
             f"**{s['completed']}** vehicles completed, **{s['failed']}** failed, {s['rejected']} "
             f"candidates rejected; {s['generated_points']:,} points generated; "
             f"{s['cache_hits']} vehicles from cache.", "",
             f"Input `{inp['path']}`: {inp['points']:,} points ({inp['format']}"
             + (f", {s['area_m2']:,.0f} m²" if _num(s.get("area_m2")) else "")
             + f"), sha256 `{inp['sha256'][:12]}`; config `{c['config_hash']}`"
             + (f"; code `{c['software'].get('code')}`" if c["software"].get("code") else "") + ".", "",
             "| stage | seconds (this run) | cache | seconds when computed |", "|---|---:|---|---:|"]
    for r in c["stages"]:
        lines.append(f"| {r['name']} | {fmt(r['wall'], 3)} | {r['cache'] or '—'} | {fmt(r['seconds'], 3)} |")
    lines += ["", "| id | status | confidence | points | generated | L × W × H m | CD-L1 vs partial | reason |",
              "|---:|---|---:|---:|---:|---|---:|---|"]
    order = {"failed": 0, "completed": 1, "rejected": 2}
    shown = sorted(c["vehicles"], key=lambda v: order.get(v["status"], 3))
    for v in shown[:max_rows]:
        size = " × ".join(fmt(v[k], 3) for k in ("length", "width", "height"))
        reason = (v["reason"] or "").replace("|", "/")
        lines.append(f"| {v['id']} | {v['status']} | {fmt(v['confidence'], 3)} | {fmt(v['points'])} | "
                     f"{fmt(v['generated'])} | {size} | {fmt(v['cd'], 3)} | {reason} |")
    if len(shown) > max_rows:
        lines.append(f"\n… and {len(shown) - max_rows} more in the report.")
    lines += ["", f"Report: `{Path(out) / 'report.html'}`"]
    return "\n".join(lines)
