"""BEV instance segmentation behind one interface: BEV image in, instance masks out.

Backends, chosen by ``SegmentConfig.backend``:

``classical`` (default; CPU, no weights)
    height image → elevated mask → closing → hole filling → distance-transform watershed
    (over-splits on purpose) → merging of pieces whose union still fits one vehicle.
``sam3``
    SAM 3 with the text prompt "car" through Hugging Face transformers, tiled with
    overlap, masks merged across tiles by IoU (transformers' post-processing does no NMS).

>>> masks = get_segmenter(SegmentConfig()).segment(bev)
>>> points = bev.points_of(masks[0].mask)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..bev import BEVImage
from ..config import SegmentConfig


@dataclass
class InstanceMask:
    """One instance in the BEV image."""

    mask: np.ndarray  # (H, W) bool
    score: float
    source: str  # backend name


class Segmenter(Protocol):
    name: str

    def segment(self, bev: BEVImage) -> list[InstanceMask]:
        """Instance masks of ``bev``, disjoint or not, in any order."""
        ...


def get_segmenter(config: SegmentConfig | None = None, **kwargs) -> Segmenter:
    """The backend named in ``config.backend``; ``kwargs`` go to its constructor."""
    config = config or SegmentConfig()
    if config.backend == "classical":
        from ._classical import ClassicalSegmenter

        return ClassicalSegmenter(config.classical)
    if config.backend == "sam3":
        from ._sam3 import Sam3Segmenter

        kwargs.setdefault("refine", config.classical if config.sam3.refine else None)
        return Sam3Segmenter(config.sam3, **kwargs)
    raise ValueError(f"unknown segmenter backend {config.backend!r}")


__all__ = ["InstanceMask", "Segmenter", "get_segmenter"]
