"""The report's interactive 3D views: point data a browser draws with plotly.js, offline.

Why plotly: it is installed with the project (the ``plotly`` package carries its own
``plotly.min.js``, 4.6 MB), its ``scatter3d`` trace draws a few hundred thousand points
with WebGL and can be rotated, zoomed and hovered without any code of ours, and the file
is copied into the run directory, so the report opens without a network (three.js or
Open3D's WebRTC viewer would need our own viewer code or a server).

Each cloud is one small script, ``viewer/<name>.js``, that registers its data with
``ZVEC_DATA``: the report loads it with a ``<script>`` tag when it is first shown (pages
opened from disk may not ``fetch`` files beside them). Coordinates are int16 multiples of
``step`` metres (1 mm for a vehicle) from the cloud's centre, base64-encoded; ``kind`` is 0 background, 1 measured
vehicle, 2 generated; ``conf`` is the confidence of each generated point × 255;
``centre`` is in the scan's (world) coordinates.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from .io import atomic_write

PLOTLY_JS = "viewer/plotly.min.js"
# what a browser rotates smoothly (plotly scatter3d on a laptop's integrated GPU)
SCENE_POINTS = 150_000
VEHICLE_POINTS = 20_000
BACKGROUND, MEASURED, GENERATED = 0, 1, 2


def _plotly_source() -> Path:
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def ensure_plotly(out: str | os.PathLike) -> Path:
    """``OUT/viewer/plotly.min.js``, copied from the plotly package unless already there
    with the same bytes (checked by size and hash: a damaged copy is replaced)."""
    src, dst = _plotly_source(), Path(out) / PLOTLY_JS
    if dst.is_file() and dst.stat().st_size == src.stat().st_size and _sha(dst) == _sha(src):
        return dst
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(dst) as f, open(src, "rb") as s:
        shutil.copyfileobj(s, f)
    return dst


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def decimate(n: int, limit: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``limit`` of ``n`` items, drawn evenly at random."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, limit, replace=False))


def cloud_data(xyz: np.ndarray, kind: np.ndarray, confidence: np.ndarray | None = None,
               limit: int = VEHICLE_POINTS, title: str = "") -> dict:
    """The viewer's data for one cloud (``xyz`` in world coordinates): at most ``limit``
    points (generated points keep their share), stored relative to the centre of their box."""
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    kind = np.asarray(kind, np.uint8)
    keep = decimate(len(xyz), limit)
    xyz, kind = xyz[keep], kind[keep]
    conf = np.zeros(len(keep)) if confidence is None else np.asarray(confidence, float)[keep]
    centre = (xyz.min(0) + xyz.max(0)) / 2 if len(xyz) else np.zeros(3)
    half = float(np.abs(xyz - centre).max()) if len(xyz) else 0.0
    step = max(half / 32_000, 1e-3)  # int16 steps: 1 mm for a vehicle, 3 mm across 200 m
    local = np.rint((xyz - centre) / step).astype("<i2")
    return {"title": title, "n": int(len(keep)), "centre": centre.tolist(), "step": step,
            "xyz": base64.b64encode(local.tobytes()).decode(),
            "kind": base64.b64encode(kind.tobytes()).decode(),
            "conf": base64.b64encode(np.rint(np.clip(conf, 0, 1) * 255).astype(np.uint8).tobytes()).decode()}


def write_data(out: str | os.PathLike, name: str, data: dict) -> str:
    """Write ``viewer/<name>.js`` (atomically); returns its path relative to OUT."""
    rel = f"viewer/{name}.js"
    path = Path(out) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        f.write(f"(window.ZVEC_DATA = window.ZVEC_DATA || {{}})[{json.dumps(name)}] = "
                f"{json.dumps(data, separators=(',', ':'))};\n".encode())
    return rel


def read_data(path: str | os.PathLike) -> dict:
    """A viewer data file decoded back to arrays (for tests and tools)."""
    text = Path(path).read_text()
    doc = json.loads(text[text.index("=", text.index("]")) + 1:].strip().rstrip(";"))
    n = doc["n"]
    xyz = np.frombuffer(base64.b64decode(doc["xyz"]), "<i2").reshape(n, 3) * doc["step"] + np.asarray(doc["centre"])
    kind = np.frombuffer(base64.b64decode(doc["kind"]), np.uint8)
    conf = np.frombuffer(base64.b64decode(doc["conf"]), np.uint8) / 255.0
    return {**doc, "xyz": xyz, "kind": kind, "conf": conf}
