"""Shared helpers for the benchmark scripts (not part of the package)."""

from __future__ import annotations

import resource
import time
from contextlib import contextmanager

import numpy as np


def peak_rss_gb() -> float:
    """Peak resident set size of this process so far, GiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


@contextmanager
def timer(store: dict, key: str):
    t0 = time.perf_counter()
    yield
    store[key] = time.perf_counter() - t0


def markdown_table(header: list[str], rows: list[list]) -> str:
    def cell(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def background_heavy(labels_of_instances: list[np.ndarray], share: float = 0.05) -> int:
    """How many instances (each the true labels of its points) hold more than ``share``
    background — label −1: walls, pillars, negatives; a vehicle's own ghost returns (−2) do
    not count. Issue 15's bound on accepted instances is none above 5 %."""
    return sum(float(np.mean(lab == -1)) > share for lab in labels_of_instances if len(lab))
