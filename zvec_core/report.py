"""report.html: what a person looks at first (summary, BEV pictures, the vehicle table)."""

from __future__ import annotations

import html
from pathlib import Path

from .io import atomic_write


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def write_report(out: Path, manifest: dict) -> Path:
    s = manifest["summary"]
    inp = manifest["input"]
    rows = []
    for i in manifest["instances"]:
        m = i.get("metrics") or {}
        st = i.get("stats") or {}
        colour = {"completed": "#1a7f37", "failed": "#cf222e", "rejected": "#888"}[i["status"]]
        rows.append(
            f"<tr><td>{i['id']}</td><td style='color:{colour}'><b>{i['status']}</b></td>"
            f"<td>{_fmt(i.get('reason'))}</td><td>{_fmt(i.get('confidence'))}</td><td>{i['n_points']:,}</td>"
            f"<td>{_fmt(m.get('n_generated'))}</td><td>{_fmt(st.get('length'))}</td>"
            f"<td>{_fmt(st.get('width'))}</td><td>{_fmt(st.get('height'))}</td>"
            f"<td>{_fmt(m.get('kl_vs_partial'))}</td><td>{_fmt(m.get('chamfer_l1_vs_partial'))}</td>"
            f"<td>{_fmt(i.get('cache'))}</td>"
            + "".join(f"<td><a href='{html.escape(p)}'>{k}</a></td>" for k, p in (i.get('files') or {}).items()
                      if k in ("partial", "completed"))
            + (f"<td><img src='{html.escape(i['files']['picture'])}' width=240></td>"
               if (i.get('files') or {}).get('picture') else "")
            + "</tr>")
    stages = "".join(f"<tr><td>{html.escape(k)}</td><td>{_fmt(v.get('seconds') if isinstance(v, dict) else v)}</td></tr>"
                     for k, v in manifest["stages"].items())
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>ZVeC run — {html.escape(Path(inp['path']).name)}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ddd;padding:3px 8px;text-align:right}}th{{background:#f4f4f4}}img{{max-width:100%;border:1px solid #ccc}}</style></head><body>
<h1>ZVeC run</h1>
<p>Input <code>{html.escape(inp['path'])}</code> ({inp['points']:,} points, {html.escape(inp['format'])}, sha256 {inp['sha256'][:12]}…).
Scene: <a href="{html.escape(manifest['files']['scene'])}">{html.escape(manifest['files']['scene'])}</a>
({s['scene_points']:,} points, {s['generated_points']:,} generated).</p>
<p><b>{s['completed']}</b> vehicles completed, <b>{s['failed']}</b> failed, {s['rejected']} candidates rejected;
{s['cache_hits']} vehicles from cache.</p>
<h2>Bird's-eye view</h2><p>Pseudo-colour (R = height, B = 1 − height) and the instances found (red: rejected).</p>
<img src="figures/bev.png" alt="BEV"><img src="figures/bev_instances.png" alt="instances">
<h2>Vehicles</h2><table><tr><th>id</th><th>status</th><th>reason</th><th title="how well the instance fits a vehicle's size (0–1)">confidence</th><th>points</th><th>generated</th>
<th>length m</th><th>width m</th><th>height m</th><th>KL vs partial</th><th>CD-L1 vs partial</th><th>cache</th><th colspan=2>files</th>
<th>side and top view (green measured; generated orange, pale to deep by confidence)</th></tr>
{''.join(rows)}</table>
<h2>Stages</h2><table><tr><th>stage</th><th>seconds</th></tr>{stages}</table>
<p>Details: <a href="manifest.json">manifest.json</a></p></body></html>"""
    path = out / "report.html"
    with atomic_write(path) as f:
        f.write(doc.encode())
    return path
