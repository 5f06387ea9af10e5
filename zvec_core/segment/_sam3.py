"""SAM 3 backend: text-prompted ("car") instance segmentation of the BEV pseudo-colour image.

Uses Hugging Face transformers (``Sam3Model``, ``Sam3Processor``; model id
``facebook/sam3``, gated, ~840 M parameters; NOTES.md). A garage BEV at 5 cm is larger
than one model input (1008²), so the image is cut into tiles of ``tile`` px with
``overlap`` px overlap, run in batches, and the masks are placed back into the full
image. transformers' ``post_process_instance_segmentation`` does no NMS and returns
masks in query order, so masks are merged here: two masks whose IoU ≥ ``merge_iou``, or
one of which lies ≥ 80 % inside the other (a car cut by a tile edge), become their union
with the higher score.

On CPU the full model takes minutes per tile (NOTES.md: 126–190 s per 1008² forward);
GPU workers are the intended place. Without the ``sam3`` extra or without the weights,
:class:`~zvec_core.errors.ModelUnavailableError` says how to get them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bev import BEVImage
from ..config import ClassicalSegmenterConfig, Sam3SegmenterConfig
from ..errors import ModelUnavailableError, first_line
from . import InstanceMask

_HOW_TO_GET = (
    "SAM 3 weights are gated: accept the licence at https://huggingface.co/facebook/sam3, "
    "log in (`hf auth login`) and run `zvec models fetch sam3` on a machine with internet "
    "(or copy the folder here), then set segment.sam3.model to that folder or keep "
    "'facebook/sam3' with the Hugging Face cache in place"
)


@dataclass
class _TileMask:
    r0: int
    c0: int
    mask: np.ndarray  # bool, cropped to its bounding box
    score: float

    @property
    def area(self) -> int:
        return int(self.mask.sum())


def tile_origins(size: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles of ``tile`` px with ``overlap`` px covering ``size`` px."""
    if size <= tile:
        return [0]
    step = tile - overlap
    starts = list(range(0, size - tile, step)) + [size - tile]
    return sorted(set(starts))


def _crop(mask: np.ndarray, r0: int, c0: int, score: float) -> _TileMask | None:
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    sub = mask[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    return _TileMask(r0 + int(rows[0]), c0 + int(cols[0]), sub.copy(), score)


def _overlap(a: _TileMask, b: _TileMask) -> tuple[int, int]:
    """(intersection, union) of two cropped masks in image coordinates."""
    r0, c0 = max(a.r0, b.r0), max(a.c0, b.c0)
    r1 = min(a.r0 + a.mask.shape[0], b.r0 + b.mask.shape[0])
    c1 = min(a.c0 + a.mask.shape[1], b.c0 + b.mask.shape[1])
    if r1 <= r0 or c1 <= c0:
        return 0, a.area + b.area
    sa = a.mask[r0 - a.r0 : r1 - a.r0, c0 - a.c0 : c1 - a.c0]
    sb = b.mask[r0 - b.r0 : r1 - b.r0, c0 - b.c0 : c1 - b.c0]
    inter = int(np.count_nonzero(sa & sb))
    return inter, a.area + b.area - inter


def _union(a: _TileMask, b: _TileMask) -> _TileMask:
    r0, c0 = min(a.r0, b.r0), min(a.c0, b.c0)
    r1 = max(a.r0 + a.mask.shape[0], b.r0 + b.mask.shape[0])
    c1 = max(a.c0 + a.mask.shape[1], b.c0 + b.mask.shape[1])
    out = np.zeros((r1 - r0, c1 - c0), bool)
    for m in (a, b):
        out[m.r0 - r0 : m.r0 - r0 + m.mask.shape[0], m.c0 - c0 : m.c0 - c0 + m.mask.shape[1]] |= m.mask
    return _TileMask(r0, c0, out, max(a.score, b.score))


def merge_masks(masks: list[_TileMask], iou: float, containment: float = 0.8) -> list[_TileMask]:
    """Greedy merge, highest score first: a mask joins the first kept mask it overlaps by
    IoU ≥ ``iou`` or by intersection ≥ ``containment`` × the smaller area; repeated until
    nothing merges (two pieces of one object seen by different tiles need not overlap each
    other, only the whole that a third tile saw)."""
    while True:
        merged = _merge_pass(masks, iou, containment)
        if len(merged) == len(masks):
            return merged
        masks = merged


def _merge_pass(masks: list[_TileMask], iou: float, containment: float) -> list[_TileMask]:
    kept: list[_TileMask] = []
    for m in sorted(masks, key=lambda t: -t.score):
        for i, k in enumerate(kept):
            inter, union = _overlap(m, k)
            if inter and (inter / union >= iou or inter / min(m.area, k.area) >= containment):
                kept[i] = _union(k, m)
                break
        else:
            kept.append(m)
    return kept


class Sam3Segmenter:
    """SAM 3 over BEV tiles. ``model``/``processor`` may be passed in (tests build tiny
    random ones from configs); otherwise they load lazily from ``config.model``. ``refine``:
    the classical backend's settings, whose merge of split pieces and reassignment of strays
    the masks then go through (shared code: tile seams and split masks handled alike);
    ``None`` keeps the masks as the model gave them."""

    name = "sam3"

    def __init__(self, config: Sam3SegmenterConfig | None = None, *, model=None, processor=None,
                 refine: ClassicalSegmenterConfig | None = None):
        self.config = config or Sam3SegmenterConfig()
        self.refine = refine
        self._model, self._processor = model, processor
        self._device = None

    # ------------------------------------------------------------------ loading
    def _torch(self):
        try:
            import torch
            from transformers import Sam3Model, Sam3Processor  # noqa: F401  (availability check)
        except ImportError as exc:
            raise ModelUnavailableError(
                f"the sam3 segmenter needs transformers ≥ 5 with SAM 3 ({exc}); "
                "install the extra: pip install 'zvec[sam3]'"
            ) from None
        return torch

    def device_and_dtype(self):
        """(torch.device, torch.dtype): 'auto' is cuda (bfloat16) when torch sees a GPU, else
        the CPU (float32)."""
        from ..devices import resolve

        return resolve(self._torch(), self.config.device, self.config.dtype, key="segment.sam3.device",
                       gpu_dtype="bfloat16")

    def load(self):
        """Load (once) and return ``(model, processor)`` on the chosen device and dtype."""
        torch = self._torch()
        from transformers import Sam3Model, Sam3Processor

        device, dtype = self.device_and_dtype()
        if self._model is None or self._processor is None:
            try:
                # offline unless downloads are asked for: a run never hangs on Hub retries
                offline = not self.config.download
                self._processor = Sam3Processor.from_pretrained(self.config.model,
                                                                local_files_only=offline)
                self._model = Sam3Model.from_pretrained(self.config.model, dtype=dtype,
                                                        local_files_only=offline)
            except (OSError, ValueError) as exc:
                first = first_line(exc)
                raise ModelUnavailableError(
                    f"cannot load SAM 3 from {self.config.model!r} ({first[:160]}). {_HOW_TO_GET}"
                ) from None
        if self._device != device:
            self._model = self._model.to(device=device, dtype=dtype).eval()
            self._device = device
        del torch
        return self._model, self._processor

    # ------------------------------------------------------------------ inference
    def segment(self, bev: BEVImage) -> list[InstanceMask]:
        torch = self._torch()
        model, processor = self.load()
        cfg = self.config
        device, dtype = self.device_and_dtype()
        image = bev.rgb
        h, w = image.shape[:2]
        tiles = [(r, c) for r in tile_origins(h, cfg.tile, cfg.overlap)
                 for c in tile_origins(w, cfg.tile, cfg.overlap)]
        found: list[_TileMask] = []
        for s in range(0, len(tiles), cfg.batch_size):
            batch = tiles[s : s + cfg.batch_size]
            crops, sizes = [], []
            for r, c in batch:
                crop = image[r : r + cfg.tile, c : c + cfg.tile]
                sizes.append(crop.shape[:2])
                padded = np.zeros((cfg.tile, cfg.tile, 3), np.uint8)  # edge tiles: pad black
                padded[: crop.shape[0], : crop.shape[1]] = crop
                crops.append(padded)
            inputs = processor(images=crops, text=[cfg.prompt] * len(crops), return_tensors="pt")
            inputs = {k: v.to(device) for k, v in inputs.items() if hasattr(v, "to")}
            inputs["pixel_values"] = inputs["pixel_values"].to(dtype)
            inputs.pop("original_sizes", None)
            with torch.inference_mode():
                outputs = model(**inputs)
            results = processor.post_process_instance_segmentation(
                outputs, threshold=cfg.score_threshold, mask_threshold=cfg.mask_threshold,
                target_sizes=[(cfg.tile, cfg.tile)] * len(crops),
            )
            for (r, c), (th, tw), res in zip(batch, sizes, results):
                masks = res["masks"].bool().cpu().numpy()
                scores = res["scores"].float().cpu().numpy()
                for m, score in zip(masks, scores):
                    m = m[:th, :tw]
                    if m.sum() < cfg.min_area_px:
                        continue
                    t = _crop(m, r, c, float(score))
                    if t is not None:
                        found.append(t)
        merged = merge_masks(found, cfg.merge_iou)
        fulls = []
        for t in merged:
            full = np.zeros((h, w), bool)
            full[t.r0 : t.r0 + t.mask.shape[0], t.c0 : t.c0 + t.mask.shape[1]] = t.mask
            fulls.append((full, t.score))
        if self.refine is not None and fulls:
            return self._refined(fulls, bev)
        return [InstanceMask(full, score, self.name) for full, score in fulls]

    def _refined(self, masks: list[tuple[np.ndarray, float]], bev: BEVImage) -> list[InstanceMask]:
        """The masks through the classical backend's own refinement
        (:func:`~._classical.refine_labels`: pieces of one vehicle merged, strays given to
        their neighbour, pillars out): one label image, where masks overlap the higher score
        wins; a merged instance scores as the best of its masks."""
        from ._classical import refine_labels

        order = sorted(range(len(masks)), key=lambda i: masks[i][1])
        labels = np.zeros(bev.shape, np.int32)
        for i in order:  # the best painted last
            labels[masks[i][0]] = i + 1
        scores = np.array([0.0] + [score for _, score in masks])
        refined = refine_labels(labels.copy(), bev, self.refine)
        out = []
        for lab in np.unique(refined[refined > 0]):
            mask = refined == lab
            out.append(InstanceMask(mask, float(scores[np.unique(labels[mask])].max()), self.name))
        return out
