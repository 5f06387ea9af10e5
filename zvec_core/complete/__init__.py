"""Completion behind one interface: canonical partial in, canonical completed out.

The observed points are kept unchanged (GenPC keeps G_partial fixed; so do we): a
completer returns them first, followed by the points it generated, with a per-point
``generated`` flag. Backends, chosen by ``CompleteConfig.backend``:

``prior`` (default; CPU, no weights) — vehicle shape priors: bilateral symmetry and a
    fitted parametric body, adding points only where the surface was not observed.
``genpc`` (GPU workers; diffusers weights) — GenPC: depth prompting, depth-conditioned
    image synthesis, image-to-3D, fusion that keeps the observed points (:mod:`.genpc`).
``none`` — identity (no points added); shows the pipeline and the tables' mechanics.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..config import CompleteConfig


# which rule made a point (``Completion.rule``)
RULE_OBSERVED, RULE_MIRROR, RULE_BODY, RULE_GENERATIVE = 0, 1, 2, 3
RULE_NAMES = {RULE_OBSERVED: "observed", RULE_MIRROR: "mirrored", RULE_BODY: "body",
              RULE_GENERATIVE: "generative"}


@dataclass
class Completion:
    points: np.ndarray  # (M, 3) canonical; the first N rows are the partial, unchanged
    generated: np.ndarray  # (M,) bool
    info: dict
    rule: np.ndarray | None = None  # (M,) uint8, RULE_*: which rule made each point
    # (M,) float32 in [0, 1]: 1 for observed points; for generated ones how far the
    # evidence is and which rule made them (an estimate of the chance to be within 5 cm)
    confidence: np.ndarray | None = None

    def __post_init__(self):
        m = len(self.points)
        if self.rule is None:
            self.rule = np.where(self.generated, RULE_BODY, RULE_OBSERVED).astype(np.uint8)
        if self.confidence is None:
            self.confidence = np.where(self.generated, 0.0, 1.0).astype(np.float32)
        assert len(self.generated) == len(self.rule) == len(self.confidence) == m

    @property
    def n_generated(self) -> int:
        return int(self.generated.sum())


class Completer(Protocol):
    """``complete(partial, ground=None)``: ``ground`` is the canonical y of the ground
    plane under the vehicle when known (the pipeline knows it from preprocessing); a
    completer estimates it otherwise."""

    name: str

    def complete(self, partial: np.ndarray, ground: float | None = None) -> Completion:
        ...


class IdentityCompleter:
    """Adds nothing: the completion is the partial."""

    name = "none"

    def complete(self, partial: np.ndarray, ground: float | None = None) -> Completion:
        partial = np.asarray(partial, dtype=np.float64)
        return Completion(partial.copy(), np.zeros(len(partial), bool), {})


def get_completer(config: CompleteConfig | None = None) -> Completer:
    """The completer of ``config``, built once per process and configuration (a backend
    with model weights loads them once, not once per vehicle)."""
    config = config or CompleteConfig()
    key = config.model_dump_json()
    with _LOCK:
        if key not in _COMPLETERS:
            _COMPLETERS[key] = _build(config)
        return _COMPLETERS[key]


_COMPLETERS: dict[str, "Completer"] = {}
_LOCK = threading.Lock()


def _build(config: CompleteConfig) -> Completer:
    if config.backend == "none":
        return IdentityCompleter()
    if config.backend == "prior":
        from ._prior import PriorCompleter

        return PriorCompleter(config.prior)
    if config.backend == "genpc":
        from .genpc import GenPCCompleter

        return GenPCCompleter(config.genpc)
    raise ValueError(f"unknown completer backend {config.backend!r}")


__all__ = ["Completer", "Completion", "IdentityCompleter", "get_completer"]
