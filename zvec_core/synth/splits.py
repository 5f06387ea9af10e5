"""Two frozen splits of the second generator's levels: ``tune`` and ``report``.

``tune`` is what benchmarks run by default and what one looks at while developing.
``report`` uses other seeds *and* parameters drawn from ranges ``tune`` does not cover —
another layout (four rows), lower scanners, tighter gaps and noses on the wall, the other
end of every family's size range (5.8–6.0 m vans, 5.6–5.9 m pickups, 3.4 m city cars),
sparser scans, more range noise and more ghosts. It is never used to choose a parameter;
README tables give both side by side.

Each split is a list of :class:`Scene` — a name, a scene family (``standard``,
``low_scanner``, ``tight``, ``long_vehicles``, ``negatives``, ``sparse``) and the
:class:`~._level.LevelConfig` to make. Frozen: changing a number here changes what the
README's tables mean; add a new split instead.
"""

from __future__ import annotations

from dataclasses import dataclass

from ._level import LevelConfig

FAMILIES = ("standard", "low_scanner", "tight", "long_vehicles", "negatives", "sparse")

# the ranges that separate the splits (every report range is disjoint from tune's)
_TUNE = dict(layout="two_rows", size_scale=(0.0, 0.6), scanner_height=(1.8, 2.2),
             side_gap=(0.28, 0.40), wall_gap=(0.15, 0.40), noise=0.008, ghost_rate=0.10,
             points=1_500_000)
_REPORT = dict(layout="four_rows", size_scale=(0.6, 1.0), scanner_height=(1.35, 1.7),
               side_gap=(0.15, 0.28), wall_gap=(0.0, 0.15), noise=0.02, ghost_rate=0.25,
               points=2_400_000)
_FAMILY = {  # per split: what each scene family changes
    "tune": {
        "standard": {},
        "low_scanner": {"scanner_height": (1.7, 1.8)},
        "tight": {"side_gap": (0.28, 0.30), "wall_gap": (0.15, 0.2)},
        "long_vehicles": {"families": ("van", "pickup", "estate")},
        "negatives": {"negatives": 10, "fill": 0.5},
        "sparse": {"points": 600_000},
    },
    "report": {
        "standard": {},
        "low_scanner": {"scanner_height": (1.2, 1.35)},
        "tight": {"side_gap": (0.15, 0.18), "wall_gap": (0.0, 0.02)},
        "long_vehicles": {"families": ("van", "pickup")},
        "negatives": {"negatives": 16, "fill": 0.5},
        "sparse": {"points": 480_000, "noise": 0.03},
    },
}
_SEED0 = {"tune": 0, "report": 10_000}


@dataclass(frozen=True)
class Scene:
    name: str
    split: str
    family: str
    config: LevelConfig


def split_scenes(split: str, per_family: int = 2, *, bays: int = 8) -> list[Scene]:
    """The scenes of ``split`` ("tune" or "report"), ``per_family`` of each scene family."""
    if split not in _FAMILY:
        raise ValueError(f"unknown split {split!r}: tune or report")
    base = _TUNE if split == "tune" else _REPORT
    out = []
    for f_i, family in enumerate(FAMILIES):
        for k in range(per_family):
            seed = _SEED0[split] + 100 * f_i + k
            cfg = LevelConfig(seed=seed, bays=bays, **{**base, **_FAMILY[split][family]})
            out.append(Scene(f"{split}-{family}-{k}", split, family, cfg))
    return out
