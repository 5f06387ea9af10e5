"""Segmentation failure modes seen on garages it was not tuned on (issue 15), each on a
generated scene (the second generator) that shows it. What is fixed is asserted; the rest
stays in the README's generalise table."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.bev import rasterize
from zvec_core.config import FilterConfig, SegmentConfig
from zvec_core.instances import check, instance_stats, lift_and_filter, vehicle_confidence
from zvec_core.preprocess import Plane, preprocess
from zvec_core.segment import get_segmenter
from zvec_core.synth._level import LEVEL_CLASSES, LevelConfig, make_level

FLAT = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)


def _segment(g):
    cleaned, rec = preprocess(g.cloud)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=SegmentConfig().resolution)
    inst = lift_and_filter(cleaned.xyz, bev, get_segmenter().segment(bev), rec.ground, FilterConfig())
    return cleaned, inst


def test_cars_beside_pillars_take_none_of_the_pillar():
    """Every bay has a pillar 0.15–0.2 m from the car beside it (was: 2 000–2 900 pillar
    points inside the car's instance)."""
    g = make_level(LevelConfig(seed=21, bays=6, fill=1.0, pillar_every=1, side_gap=(0.15, 0.2),
                               negatives=0, points=900_000, surface_density=50))
    cleaned, inst = _segment(g)
    cls = g.cls[cleaned.index]
    accepted = [i for i in inst if i.accepted]
    assert len(accepted) >= 4
    for i in accepted:
        assert np.mean(cls[i.indices] == LEVEL_CLASSES["pillar"]) < 0.05, i.stats


def test_slivers_walls_and_small_things_are_rejected_for_their_width(rng):
    cfg = FilterConfig()
    side = np.c_[rng.random((3000, 2)) * [4.5, 0.5], 0.3 + rng.random(3000) * 1.2]  # one side of a car
    assert check(instance_stats(side, FLAT, cfg), cfg).startswith("width 0.50 m < w_min 1.3 m")
    wall = np.c_[rng.random((3000, 2)) * [4.3, 0.2], rng.random(3000) * 1.95 + 0.05]
    assert "< w_min" in check(instance_stats(wall, FLAT, cfg), cfg)
    motorcycles = np.concatenate([np.c_[rng.random((800, 2)) * [0.8, 2.1] + [1.2 * k, 0],
                                        rng.random(800) * 1.2] for k in range(4)])
    from zvec_core.instances import _row_of_small_things

    assert check(instance_stats(motorcycles, FLAT, cfg), cfg) is None  # Eq. 2 and the sizes pass them…
    assert _row_of_small_things(motorcycles[:, :2], cfg).startswith("4 separate things side by side")  # … this does not
    assert _row_of_small_things(rng.random((3000, 2)) * [4.5, 1.8], cfg) is None
    pair = np.concatenate([np.c_[rng.random((3000, 2)) * [4.5, 1.8] + [0, y], rng.random(3000) * 1.5 + 0.2]
                           for y in (0.0, 1.95)])
    assert "> w_max 2.7 m" in check(instance_stats(pair, FLAT, cfg), cfg)
    car = np.c_[rng.random((3000, 2)) * [4.5, 1.8], rng.random(3000) * 1.5]
    st = instance_stats(car, FLAT, cfg)
    assert check(st, cfg) is None and vehicle_confidence(st, cfg) > 0.9
    assert vehicle_confidence(instance_stats(side, FLAT, cfg), cfg) == 0.0


def test_two_cars_joined_through_their_mirrors_come_apart():
    """Two neighbours 0.15 m apart whose mirrors touch are one blob in the BEV: the
    instance, wider than any vehicle, is cut at the emptiest slice between them."""
    from zvec_core.bev import BEVImage  # noqa: F401  (the split works on the lifted points)
    from zvec_core.instances import _split_wide

    rng = np.random.default_rng(3)
    cars = []
    for y0 in (0.0, 1.95):  # 1.8 m wide cars, 0.15 m apart, mirrors bridging the gap
        body = rng.random((4000, 2)) * [4.5, 1.8] + [0, y0]
        cars.append(body)
    bridge = np.c_[rng.uniform(1.5, 1.6, 30), rng.uniform(1.8, 1.95, 30)]
    xy = np.concatenate(cars + [bridge])
    parts = _split_wide(xy, np.arange(len(xy)), FilterConfig())
    assert len(parts) == 2
    sizes = sorted(len(p) for p in parts)
    assert sizes[0] >= 3950 and sizes[1] <= 4080
    one = rng.random((4000, 2)) * [5.9, 2.0]  # a 5.9 m pickup stays one
    assert len(_split_wide(one, np.arange(len(one)), FilterConfig())) == 1


def test_every_accepted_instance_is_vehicle_shaped_on_a_hard_level():
    g = make_level(LevelConfig(seed=22, bays=6, negatives=8, fill=0.6, points=900_000,
                               surface_density=50, side_gap=(0.15, 0.25), wall_gap=(0.0, 0.1)))
    cleaned, inst = _segment(g)
    label = g.label[cleaned.index]
    for i in inst:
        if i.accepted:
            assert 1.3 <= i.stats.width <= 2.7 and 0 < i.confidence <= 1, i.stats
            assert np.mean(label[i.indices] >= 0) > 0.5  # not mostly background
