"""Pictures a person checks by looking: the BEV pseudo-colour image and the instances."""

from __future__ import annotations

import os

import cv2
import numpy as np

from .bev import BEVImage
from .io import atomic_write


def _write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"cannot encode {path}")
    with atomic_write(path) as f:
        f.write(buf.tobytes())


def bev_picture(bev: BEVImage) -> np.ndarray:
    """The paper's pseudo-colour image, +y up (RGB uint8)."""
    return np.ascontiguousarray(bev.rgb[::-1])


def save_bev(path: str | os.PathLike, bev: BEVImage) -> None:
    _write_png(path, bev_picture(bev))


def _palette(k: int) -> np.ndarray:
    if k == 0:  # a scan with no candidate at all: nothing to colour (cv2 refuses empty input)
        return np.zeros((0, 3), np.uint8)
    rng = np.random.default_rng(12345)
    hues = (np.arange(k) * 0.61803398875 % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hues, np.full(k, 200, np.uint8), np.full(k, 255, np.uint8)], 1)
    rgb = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]
    return rgb[rng.permutation(k)]


def instances_picture(bev: BEVImage, instances) -> np.ndarray:
    """BEV in grey with accepted instances filled in colour and labelled with their id,
    rejected ones outlined in red with an "x" and their id (RGB uint8, +y up)."""
    grey = cv2.cvtColor(bev.rgb, cv2.COLOR_RGB2GRAY)
    img = np.stack([grey // 2] * 3, axis=-1)
    colours = _palette(len(instances))
    rows_cols = []
    for inst, colour in zip(instances, colours):
        band = inst.indices[inst.indices < len(bev.pixel_of)]  # (its roof above the band is over them)
        pix = np.unique(bev.pixel_of[band])
        r, c = np.divmod(pix, bev.shape[1])
        mask = np.zeros(bev.shape, np.uint8)
        mask[r, c] = 1
        if inst.accepted:
            img[mask.astype(bool)] = (0.35 * img[mask.astype(bool)] + 0.65 * colour).astype(np.uint8)
        rows_cols.append((inst, mask, r, c))
    img = np.ascontiguousarray(img[::-1])
    h = bev.shape[0]
    scale = max(0.4, min(1.2, bev.shape[1] / 1400))
    for inst, mask, r, c in rows_cols:
        if len(r) == 0:
            continue
        flipped = np.ascontiguousarray(mask[::-1])
        cy, cx = int(h - 1 - np.median(r)), int(np.median(c))
        if not inst.accepted:
            contours, _ = cv2.findContours(flipped, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(img, contours, -1, (255, 40, 40), 2)
            cv2.putText(img, f"x{inst.id}", (cx - 12, cy + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale,
                        (255, 40, 40), 1, cv2.LINE_AA)
        else:
            cv2.putText(img, str(inst.id), (cx - 8, cy + 6), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale,
                        (255, 255, 255), 2, cv2.LINE_AA)
    return img


def save_bev_instances(path: str | os.PathLike, bev: BEVImage, instances) -> None:
    _write_png(path, instances_picture(bev, instances))


# generated points: from pale (confidence 0) to deep orange (confidence 1)
_GEN_LOW, _GEN_HIGH = np.array([250, 222, 190]), np.array([215, 85, 0])
MEASURED = np.array([20, 150, 60])

# The views of a canonical vehicle (Y up, X along its length, the longest side spanning
# [-0.5, 0.5]): (horizontal axis, vertical axis, viewing axis — the nearest point is the
# one largest on it).
VIEWS = {"side": (0, 1, 2), "top": (0, 2, 1), "end": (2, 1, 0)}
PX_PER_UNIT = 400  # a 4.5 m car: 360 px long, about 8 px per 10 cm
_LABEL_W, _TITLE_H, _GAP = 92, 26, 8


def point_colours(generated: np.ndarray, confidence: np.ndarray | None = None) -> np.ndarray:
    """Measured points green; generated orange, pale to deep by ``confidence`` (RGB)."""
    generated = np.asarray(generated, bool)
    conf = np.ones(len(generated)) if confidence is None else np.clip(np.asarray(confidence, float), 0, 1)
    colours = np.empty((len(generated), 3))
    colours[~generated] = MEASURED
    colours[generated] = _GEN_LOW + (_GEN_HIGH - _GEN_LOW) * conf[generated, None]
    return colours


def spans(points: np.ndarray, pad: float = 0.04) -> np.ndarray:
    """Per canonical axis, the (low, high) a figure shows: the points' range with a margin,
    at least the unit box's length and 0.3 across (a vehicle seen at one end is short)."""
    points = np.asarray(points, float).reshape(-1, 3)
    lo, hi = (points.min(0), points.max(0)) if len(points) else (np.zeros(3), np.zeros(3))
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2 + pad, [0.5 + pad, 0.15, 0.15])
    return np.stack([mid - half, mid + half], 1)


def panel_size(view: str, span: np.ndarray) -> tuple[int, int]:
    """(height, width) in pixels of one view's panel."""
    a, b, _ = VIEWS[view]
    return (int(np.ceil((span[b, 1] - span[b, 0]) * PX_PER_UNIT)),
            int(np.ceil((span[a, 1] - span[a, 0]) * PX_PER_UNIT)))


def panel_pixel(view: str, points: np.ndarray, span: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of canonical ``points`` in ``view``'s panel (may lie outside it)."""
    a, b, _ = VIEWS[view]
    points = np.atleast_2d(points)
    col = np.floor((points[:, a] - span[a, 0]) * PX_PER_UNIT).astype(int)
    row = np.floor((span[b, 1] - points[:, b]) * PX_PER_UNIT).astype(int)
    return row, col


def render_view(points: np.ndarray, colours: np.ndarray, view: str, span: np.ndarray,
                radius: int = 1) -> np.ndarray:
    """One view of canonical ``points`` (RGB uint8 on white): each point a (2·radius+1)²
    square, the nearest point winning each pixel (a z-buffer, not drawing order), shaded
    by depth (the farthest at 60 % brightness) so that the shape reads."""
    h, w = panel_size(view, span)
    img = np.full((h, w, 3), 255, np.uint8)
    if len(points) == 0:
        return img
    depth = points[:, VIEWS[view][2]]
    near = np.argsort(-depth, kind="stable")  # the nearest point first
    row, col = panel_pixel(view, points[near], span)
    lo, hi = depth.min(), depth.max()
    shade = 0.6 + 0.4 * (depth[near] - lo) / (hi - lo) if hi - lo > 1e-9 else np.ones(len(near))
    shaded = np.rint(np.clip(colours[near] * shade[:, None], 0, 255)).astype(np.uint8)
    off = np.arange(-radius, radius + 1)
    dr, dc = (g.ravel() for g in np.meshgrid(off, off, indexing="ij"))
    r = (row[:, None] + dr).ravel()  # point-major: a nearer point's pixels come first
    c = (col[:, None] + dc).ravel()
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    pix = r[ok] * w + c[ok]
    src = np.flatnonzero(ok) // len(dr)
    # np.unique's first occurrence of each pixel (a stable sort): the nearest point there
    pix, first = np.unique(pix, return_index=True)
    img.reshape(-1, 3)[pix] = shaded[src[first]]
    return img


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.55) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (60, 60, 60), 1, cv2.LINE_AA)


def vehicle_figure(canonical: np.ndarray, generated: np.ndarray,
                   confidence: np.ndarray | None = None) -> np.ndarray:
    """Before/after of a canonical vehicle from three viewpoints (side, top, end): the top
    row its measured points, the bottom row measured and generated together — measured
    green, generated orange from pale to deep by ``confidence`` (RGB uint8)."""
    canonical = np.asarray(canonical, float)
    generated = np.asarray(generated, bool)
    colours = point_colours(generated, confidence)
    span = spans(canonical)
    rows = []
    for label, keep in (("measured", ~generated), ("completed", np.ones(len(canonical), bool))):
        panels = [render_view(canonical[keep], colours[keep], v, span) for v in VIEWS]
        h = max(p.shape[0] for p in panels)
        cells = [np.full((h, _LABEL_W, 3), 255, np.uint8)]
        _text(cells[0], label, (6, h // 2 + 5))
        for p in panels:
            framed = np.full((h, p.shape[1], 3), 255, np.uint8)
            framed[:p.shape[0]] = p
            framed[[0, -1], :] = 210  # a light frame: where the panel ends
            framed[:, [0, -1]] = 210
            cells += [framed, np.full((h, _GAP, 3), 255, np.uint8)]
        rows.append(np.concatenate(cells[:-1], axis=1))
    title = np.full((_TITLE_H, rows[0].shape[1], 3), 255, np.uint8)
    x = _LABEL_W
    for v in VIEWS:
        _text(title, f"{v} view", (x + 4, _TITLE_H - 8))
        x += panel_size(v, span)[1] + _GAP
    gap = np.full((_GAP, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate([title, rows[0], gap, rows[1]], axis=0)


def save_vehicle(path: str | os.PathLike, canonical: np.ndarray, generated: np.ndarray,
                 confidence: np.ndarray | None = None) -> None:
    _write_png(path, vehicle_figure(canonical, generated, confidence))
