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
        pix = np.unique(bev.pixel_of[inst.indices])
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


def vehicle_picture(canonical: np.ndarray, generated: np.ndarray, size: int = 240,
                    confidence: np.ndarray | None = None) -> np.ndarray:
    """Side (x–y) and top (x–z) views of a canonical vehicle: measured points green,
    generated points orange — shaded from pale to deep by their ``confidence`` when given
    (the most confident drawn last, on top) — (RGB uint8, two panels side by side)."""
    generated = np.asarray(generated, bool)
    conf = np.ones(len(canonical)) if confidence is None else np.clip(np.asarray(confidence, float), 0, 1)
    gen = np.flatnonzero(generated)
    gen = gen[np.argsort(conf[gen], kind="stable")]
    colours = np.zeros((len(canonical), 3), np.uint8)
    colours[gen] = np.rint(_GEN_LOW + (_GEN_HIGH - _GEN_LOW) * conf[gen, None]).astype(np.uint8)
    colours[~generated] = (20, 150, 60)
    order = np.r_[gen, np.flatnonzero(~generated)]  # measured points over generated ones
    panels = []
    for a, b in ((0, 1), (0, 2)):
        img = np.full((size // 2, size, 3), 255, np.uint8)
        p = canonical[order]
        u = ((p[:, a] + 0.55) / 1.1 * (size - 1)).astype(int)
        v = ((0.5 - p[:, b] / 1.1) * (size // 2 - 1)).astype(int)
        ok = (u >= 0) & (u < size) & (v >= 0) & (v < size // 2)
        img[v[ok], u[ok]] = colours[order[ok]]  # later rows win where pixels repeat
        panels.append(img)
    sep = np.full((size // 2, 4, 3), 200, np.uint8)
    return np.concatenate([panels[0], sep, panels[1]], axis=1)


def save_vehicle(path: str | os.PathLike, canonical: np.ndarray, generated: np.ndarray,
                 confidence: np.ndarray | None = None) -> None:
    _write_png(path, vehicle_picture(canonical, generated, confidence=confidence))
