"""Segmentation failure modes seen on garages it was not tuned on (issue 15), each on a
generated scene (the second generator) that shows it. What is fixed is asserted; the rest
stays in the README's generalise table."""

from __future__ import annotations

import numpy as np
import pytest

from tests.shapes import box_surface
from zvec_core.bev import rasterize
from zvec_core.config import FilterConfig, SegmentConfig
from zvec_core.instances import check, instance_stats, lift_and_filter, vehicle_confidence
from zvec_core.preprocess import Plane, preprocess
from zvec_core.segment import InstanceMask, get_segmenter
from zvec_core.synth._level import LEVEL_CLASSES, LevelConfig, make_level

FLAT = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)


def _segment(g, filt: FilterConfig | None = None):
    cleaned, rec = preprocess(g.cloud)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=SegmentConfig().resolution)
    inst = lift_and_filter(cleaned.xyz, bev, get_segmenter().segment(bev), rec.ground, filt or FilterConfig())
    return cleaned, inst


def _one_instance_per_vehicle(g, cleaned, inst):
    """Every accepted instance matches one vehicle (IoU ≥ 0.5), none twice; the vehicles
    matched."""
    label = g.label[cleaned.index]
    size = np.bincount(label[label >= 0], minlength=len(g.vehicles))
    matched = set()
    for i in (i for i in inst if i.accepted):
        lab = label[i.indices]
        ids, n = np.unique(lab[lab >= 0], return_counts=True)
        assert len(ids), ("an accepted instance holds no vehicle", i.stats)
        best = int(ids[np.argmax(n)])
        assert n.max() / (size[best] + len(lab) - n.max()) >= 0.5, (i.stats, dict(zip(ids.tolist(), n.tolist())))
        assert best not in matched
        matched.add(best)
    return matched, {v["id"] for v in g.vehicles if size[v["id"]] >= 300}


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


def test_a_pillar_one_pixel_from_a_vans_end_is_a_pillar_and_the_vans_side_is_not(rng):
    """A van's end whose every pixel reads as a column (its roof at the band's top, ghosts
    below it: the mean height well under the top), and 5 cm beside it a pillar seen as an L of
    two faces. Closing the column mask (which joins a pillar's broken faces) joined the two
    into one group larger than a pillar, and the pillar went with the van (was: two pillars
    at vans' corners, 1 300–1 400 of each instance's points, on a development set). The
    pillar's own pixels, unclosed, are a group of their own; the van's side beyond its end —
    a line of column pixels broken into pieces — stays the van's."""
    from zvec_core.config import ClassicalSegmenterConfig
    from zvec_core.segment._classical import _pillars

    res = 0.05
    centres = (np.arange(40) + 0.5) * res
    gx, gy = np.meshgrid(centres, centres)  # the van's end, 2 m × 2 m: pixels 0–39
    end = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, 1.98)]
    below = np.c_[np.repeat(end[:, :2], 2, axis=0), rng.uniform(0.6, 1.6, 2 * len(end))]
    along = np.repeat((np.arange(54, 134) + 0.5) * res, 12)
    side = np.c_[along, np.tile(np.repeat([0.5, 1.5], 6) * res, 80), np.tile(np.linspace(0.3, 1.98, 6), 160)]
    side = side[(np.arange(len(side)) // 12) % 20 != 0]  # its side on beyond the pillar, broken every metre
    pz = np.linspace(0.05, 2.0, 12)
    face_a = [(x, 0.5 * res, z) for x in (np.arange(41, 53) + 0.5) * res for z in pz]  # pixel 40 empty
    face_b = [(52.5 * res, y, z) for y in (np.arange(0, 12) + 0.5) * res for z in pz]
    pillar = np.array(face_a + face_b)  # 0.6 m × 0.6 m
    xyz = np.concatenate([end, below, side, pillar])
    xyz[:, 1] += 1.0  # off the grid's edge
    pillar[:, 1] += 1.0
    xyz = np.r_[xyz, [[0.0, 0.0, 0.0]]]  # the grid's corner at 0: the points at pixel centres
    bev = rasterize(xyz, FLAT, resolution=res)
    found = _pillars(bev, res, ClassicalSegmenterConfig())
    px = lambda p: np.unique(bev.pixel_of[np.flatnonzero(np.isin(xyz, p).all(axis=1))])  # noqa: E731
    on_pillar = found.ravel()[px(pillar)]
    assert on_pillar.all()
    van = np.zeros(bev.shape, bool)
    van.ravel()[px(xyz[: len(end) + len(below) + len(side)])] = True
    assert found[van].sum() <= 0.1 * found.sum()  # at most the pillar's one-pixel growth


def test_slivers_walls_and_small_things_are_rejected_for_their_width(rng):
    cfg = FilterConfig()
    side = np.c_[rng.random((3000, 2)) * [4.5, 0.5], 0.3 + rng.random(3000) * 1.2]  # one side of a car
    assert check(instance_stats(side, FLAT, cfg), cfg).startswith("width 0.50 m < w_min 1.3 m")
    wall = np.c_[rng.random((3000, 2)) * [4.3, 0.2], rng.random(3000) * 1.95 + 0.05]
    assert "< w_min" in check(instance_stats(wall, FLAT, cfg), cfg)
    # touring motorcycles with windscreens, 1.35 m tall: above h_min
    motorcycles = np.concatenate([np.c_[rng.random((800, 2)) * [0.8, 2.1] + [1.2 * k, 0],
                                        rng.random(800) * 1.37] for k in range(4)])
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
            across = i.stats.length if i.stats.view == "end" else i.stats.width
            assert 1.3 <= across <= 2.7 and 0 < i.confidence <= 1, i.stats
            assert np.mean(label[i.indices] >= 0) > 0.5  # not mostly background


def _ring(rng, n, length, width, x0=0.0, y0=0.0, wall=0.12):
    """BEV points of a vehicle whose roof the scanner did not see: its outline only."""
    u = rng.random((n, 2)) * [length, width]
    edge = rng.integers(0, 4, n)
    u[edge == 0, 1] = rng.random(np.count_nonzero(edge == 0)) * wall
    u[edge == 1, 1] = width - rng.random(np.count_nonzero(edge == 1)) * wall
    u[edge == 2, 0] = rng.random(np.count_nonzero(edge == 2)) * wall
    u[edge == 3, 0] = length - rng.random(np.count_nonzero(edge == 3)) * wall
    return u + [x0, y0]


def test_a_car_joined_to_its_neighbours_side_is_cut_at_the_gap_not_inside():
    """A car 0.18 m from its neighbour, of which only the near side was seen (a 0.45 m
    sliver), joined by closing and a mirror in the gap (not empty: 60 % fewer points, not
    95 %): the union, 2.8 m wide, is cut at the gap — the car whole, the sliver apart (the
    filter rejects it on its own). The car is roofless, its empty inside a wide valley of
    the profile that is not cut (was: the whole union rejected as too wide, the car missed)."""
    from zvec_core.instances import _split_wide

    rng = np.random.default_rng(5)
    car = _ring(rng, 6000, 4.6, 2.1)  # outline of a 2.1 m wide (mirrors) car
    sliver = rng.random((1500, 2)) * [4.6, 0.45] + [0.0, 2.1 + 0.18]
    mirror = np.c_[rng.uniform(1.0, 1.3, 60), rng.uniform(2.1, 2.28, 60)]
    xy = np.concatenate([car, sliver, mirror])
    cfg = FilterConfig()
    parts = _split_wide(xy, np.arange(len(xy)), cfg)
    assert len(parts) == 2
    big, small = sorted(parts, key=len, reverse=True)
    assert np.count_nonzero(big < 6000) == 6000  # every point of the car in one piece
    assert np.count_nonzero(small >= 6000) >= 1400  # the sliver is the other
    widths = [instance_stats(np.c_[xy[p], np.full(len(p), 1.5)], FLAT, cfg).width for p in (big, small)]
    assert 2.0 <= widths[0] <= 2.3 and widths[1] < cfg.w_min
    alone = _ring(rng, 6000, 4.6, 2.1)  # on its own the roofless car is never cut
    assert len(_split_wide(alone, np.arange(len(alone)), cfg)) == 1


def test_cars_with_their_nose_on_the_wall_are_not_taken_away_with_it():
    """Vans and pickups, noses 0–2 cm from the wall, a 1.35–1.5 m scanner that sees no roof:
    each one's thin outline and the wall are one thin structure, and only the wall's
    straight run goes (was: 3 of these 12 vehicles removed with the wall, no instance at
    all; the corner bay's, beside the side wall too, is still lost). No accepted instance is
    the wall or holds much of it."""
    g = make_level(LevelConfig(seed=23, bays=6, fill=1.0, wall_gap=(0.0, 0.02), negatives=0,
                               scanner_height=(1.35, 1.5), size_scale=(0.6, 1.0),
                               families=("van", "pickup"), points=1_500_000, surface_density=50))
    cleaned, inst = _segment(g)
    label, cls = g.label[cleaned.index], g.cls[cleaned.index]
    size = np.bincount(label[label >= 0])
    held = np.zeros(len(size), bool)
    for i in inst:
        lab = label[i.indices]
        ids, n = np.unique(lab[lab >= 0], return_counts=True)
        held[ids[n >= 0.5 * size[ids]]] = True
    counted = [v["id"] for v in g.vehicles if size[v["id"]] >= 1000]
    lost = [v for v in counted if not held[v]]
    assert len(counted) == 12 and len(lost) <= 1, lost
    accepted = [i for i in inst if i.accepted]
    assert len(accepted) >= 6
    for i in accepted:
        assert np.mean(cls[i.indices] == LEVEL_CLASSES["wall"]) < 0.05, i.stats


def test_trolleys_and_motorcycles_are_too_low_for_a_vehicle():
    """Cars are 1.4 m tall or more; a trolley bay and a motorcycle beside it top out at
    1.0–1.15 m (a tune scene accepted such a pair as a 2.0 m × 1.6 m vehicle)."""
    rng = np.random.default_rng(9)
    cfg = FilterConfig()
    pair = np.c_[rng.random((4000, 2)) * [2.0, 1.6], rng.random(4000) * 1.14]
    assert check(instance_stats(pair, FLAT, cfg), cfg).startswith("height 1.13 m < h_min 1.25 m")
    city_car = np.c_[rng.random((4000, 2)) * [3.5, 1.6], 0.2 + rng.random(4000) * 1.22]
    assert check(instance_stats(city_car, FLAT, cfg), cfg) is None


def _outline_scan(rng, length, width, sides, n=24000, wall=0.1):
    """Points of a vehicle seen without its roof, in a flat empty level: the faces in
    ``sides`` ("left", "right", "front", "back"), each a vertical band 0.3–1.9 m up."""
    parts = []
    per = n // len(sides)
    for side in sides:
        h = 0.3 + rng.random(per) * 1.6
        if side in ("left", "right"):
            x, y = rng.random(per) * length, rng.random(per) * wall + (0.0 if side == "left" else width - wall)
        else:
            x, y = rng.random(per) * wall + (0.0 if side == "back" else length - wall), rng.random(per) * width
        parts.append(np.c_[x + 3.0, y + 3.0, h])
    floor = np.c_[rng.random((20000, 2)) * [length + 6.0, width + 6.0], rng.normal(0, 0.005, 20000)]
    return np.concatenate(parts), floor


@pytest.mark.parametrize("sides", [("left", "right", "front", "back"), ("left", "right", "front")],
                         ids=["ring", "C-shape"])
def test_a_van_whose_roof_was_not_seen_is_one_instance(sides):
    """A 5.9 m × 2.1 m van seen only as its sides and ends (a ring in the BEV) or with one
    end hidden too (a C): one accepted instance with the outline's points, its footprint the
    van's — not front and back halves split at the waist, not two side slivers."""
    rng = np.random.default_rng(11)
    body, floor = _outline_scan(rng, 5.9, 2.1, sides)
    xyz = np.concatenate([body, floor])
    bev = rasterize(xyz, FLAT, resolution=SegmentConfig().resolution)
    inst = lift_and_filter(xyz, bev, get_segmenter().segment(bev), FLAT, FilterConfig())
    accepted = [i for i in inst if i.accepted]
    assert len(accepted) == 1, [(i.stats.length, i.stats.width, i.reason) for i in inst]
    held = np.count_nonzero(accepted[0].indices < len(body))
    # 95 %, not all: the pillar detector takes short stretches of the side where a few
    # pixels' points missed the top (2–4 % of the points here; README "Segmentation")
    assert held >= 0.95 * len(body)
    assert accepted[0].stats.length == pytest.approx(5.9, abs=0.15)
    assert accepted[0].stats.width == pytest.approx(2.1, abs=0.15)


def test_a_car_seen_only_at_one_end_is_kept_as_an_end_view(rng):
    """The end of a car (2.0 m across) and 1.1 m of its bonnet: a vehicle, its length
    unknown — accepted as an end view (kept as measured, nothing generated; the flow test
    checks that), its confidence halved. Shallower than 0.9 m it is an end face only or
    part of a vehicle found in another piece, and is rejected saying so, unless it stands
    alone (the next test); one side of a car
    is not vehicle-shaped."""
    from zvec_core.instances import is_end_view

    cfg = FilterConfig()
    end = np.c_[rng.random((5000, 2)) * [1.1, 2.0], 0.3 + rng.random(5000) * 1.2]
    st = instance_stats(end, FLAT, cfg)
    assert is_end_view(st, cfg) and check(st, cfg) is None
    xyz = np.concatenate([np.c_[end[:, :2] + 3.0, end[:, 2]],
                          np.c_[rng.random((20000, 2)) * 8.0, rng.normal(0, 0.005, 20000)]])
    bev = rasterize(xyz, FLAT, resolution=SegmentConfig().resolution)
    inst = [i for i in lift_and_filter(xyz, bev, get_segmenter().segment(bev), FLAT, cfg) if i.accepted]
    assert len(inst) == 1 and inst[0].stats.view == "end"
    assert 0.3 < inst[0].confidence <= 0.5  # an end fits one well, but it is one end
    shallow = np.c_[rng.random((5000, 2)) * [0.8, 2.0], 0.3 + rng.random(5000) * 1.2]
    st = instance_stats(shallow, FLAT, cfg)
    assert not is_end_view(st, cfg) and st.view == "full"
    assert check(st, cfg).startswith("width 0.80 m < w_min 1.3 m (as wide as a vehicle but 0.80 m deep, "
                                     "under end_view_min_depth 0.9 m"), check(st, cfg)
    side = np.c_[rng.random((3000, 2)) * [4.5, 0.5], 0.3 + rng.random(3000) * 1.2]
    assert "not vehicle-shaped" in check(instance_stats(side, FLAT, cfg), cfg)
    assert not is_end_view(instance_stats(side, FLAT, cfg), cfg)
    wide = np.c_[rng.random((5000, 2)) * [1.1, 2.9], 0.3 + rng.random(5000) * 1.2]  # two ends side by side
    assert not is_end_view(instance_stats(wide, FLAT, cfg), cfg)


def test_a_car_whose_end_alone_the_aisle_saw_is_kept_and_a_part_of_one_is_not(rng):
    """A low scanner in the aisle sees 0.7 m of a car's end (1.8 m across), nothing behind
    it: an end view, accepted. The same end with the rest of its car seen 1 m behind it
    (a piece of its own) is part of that car and is rejected."""
    cfg = FilterConfig()

    def scene(with_rest: bool):
        end = np.c_[rng.random((4000, 2)) * [0.7, 1.8] + 3.0, 0.3 + rng.random(4000) * 1.2]
        parts = [end, np.c_[rng.random((20000, 2)) * 9.0, rng.normal(0, 0.005, 20000)]]
        if with_rest:
            parts.append(np.c_[rng.random((6000, 2)) * [2.8, 1.8] + [4.7, 3.0], 0.3 + rng.random(6000) * 1.2])
        xyz = np.concatenate(parts)
        bev = rasterize(xyz, FLAT, resolution=SegmentConfig().resolution)
        return lift_and_filter(xyz, bev, get_segmenter().segment(bev), FLAT, cfg)

    alone = scene(False)
    kept = [i for i in alone if i.accepted]
    assert len(kept) == 1 and kept[0].stats.view == "end"
    assert kept[0].stats.width == pytest.approx(0.7, abs=0.1)
    with_rest = scene(True)
    ends = [i for i in with_rest if abs(i.stats.width - 0.7) < 0.1 and abs(i.stats.length - 1.8) < 0.1]
    assert len(ends) == 1 and not ends[0].accepted and "end_view_min_depth" in ends[0].reason


def _box_points(rng, n, lo, hi):
    return lo + rng.random((n, 3)) * (np.asarray(hi, float) - lo)


def test_the_side_of_a_car_seen_through_the_gap_stays_with_its_own_end():
    """A van 0.7 m longer than the car beside it, 0.15 m away, roof unseen: its end and,
    through the gap, its side — a thin line of returns along the neighbour, which closing
    and a mirror in the gap join to the neighbour. The side goes with the van's end (its
    lower body is one piece with it, and none with the neighbour's): the van is one
    5.5 m instance, the neighbour holds none of it (was: the side, 1 500 points, in the
    neighbour's instance and the van's end alone rejected as "one end seen only")."""
    rng = np.random.default_rng(12)
    van = np.concatenate([
        _box_points(rng, 6000, [0.0, 0.0, 0.3], [0.12, 2.0, 1.9]),      # its end face
        _box_points(rng, 3000, [0.0, 0.0, 1.85], [1.0, 2.0, 1.9]),      # the top just behind it
        _box_points(rng, 5000, [0.0, 1.9, 0.3], [5.5, 2.0, 1.7]),       # its side, through the gap
    ])
    car = np.concatenate([
        _box_points(rng, 9000, [0.7, 2.15, 1.35], [5.2, 3.95, 1.45]),   # bonnet, roof, boot
        _box_points(rng, 3000, [0.7, 2.15, 0.3], [0.8, 3.95, 1.4]),     # its end face
        _box_points(rng, 2000, [0.7, 2.15, 0.3], [5.2, 2.25, 1.4]),     # its side facing the van
    ])
    mirror = _box_points(rng, 300, [3.9, 2.0, 0.95], [4.1, 2.15, 1.1])  # the car's mirror in the gap
    floor = np.c_[rng.random((20000, 2)) * [9.0, 8.0] - [1.5, 1.5], rng.normal(0, 0.005, 20000)]
    xyz = np.concatenate([van, car, mirror, floor])
    n_van = len(van)
    bev = rasterize(xyz, FLAT, resolution=SegmentConfig().resolution)
    inst = lift_and_filter(xyz, bev, get_segmenter().segment(bev), FLAT, FilterConfig())
    holding = max(inst, key=lambda i: np.count_nonzero(i.indices < n_van))
    assert holding.accepted, holding.reason
    assert np.count_nonzero(holding.indices < n_van) >= 0.97 * n_van
    assert holding.stats.length == pytest.approx(5.5, abs=0.15)
    side = np.arange(9000, n_van)
    for i in inst:
        if i is not holding:
            assert np.count_nonzero(np.isin(i.indices, side)) <= 0.02 * len(side)


def test_a_stray_moves_to_the_instance_its_lower_body_joins_and_a_main_piece_never_moves():
    from zvec_core.segment._classical import _reassign_strays

    labels = np.zeros((30, 60), np.int32)
    labels[5:25, 2:22] = 1   # car A
    labels[5:25, 22:30] = 1  # … and, through the closed gap, a strip that is B's side
    labels[5:25, 30:55] = 2  # car B
    body = np.zeros(labels.shape, bool)
    body[5:25, 2:20] = True   # A's lower body; a 5-pixel empty gap to the strip
    body[5:25, 25:27] = True  # the strip …
    body[10, 27:32] = True    # … joined to B's lower body at the corner
    body[5:25, 32:55] = True
    out = _reassign_strays(labels, body)
    assert (out[5:25, 25:27] == 2).all()  # the strip went to B
    assert (out[5:25, 2:20] == 1).all() and (out[5:25, 32:55] == 2).all()
    # the fill beside the strip goes with it (nearer to it than to A's body), the rest stays
    assert (out[5:25, 24] == 2).all() and (out[5:25, 21] == 1).all()
    assert (out == 0).sum() == (labels == 0).sum()
    # A's largest piece never moves, though it too touches B's body
    body2 = body.copy()
    body2[5:25, 20:25] = True  # now A's body and the strip are one piece
    assert (_reassign_strays(labels, body2) == labels).all()
    # nothing to do: one piece per instance
    assert (_reassign_strays(labels, labels > 0) == labels).all()


def test_a_lower_body_two_instances_cut_becomes_one_instance_and_two_touching_neighbours_stay_two():
    from zvec_core.segment._classical import _unite_bodies

    res = 0.05
    labels = np.zeros((60, 120), np.int32)
    labels[10:50, 5:40] = 1   # car A …
    labels[40:56, 40:60] = 1  # … and the left half of car B's end, across the gap
    labels[40:56, 60:80] = 2  # the right half of B's end …
    labels[10:50, 85:115] = 2  # … and car C
    body = np.zeros(labels.shape, bool)
    body[46:50, 5:40] = body[10:50, 36:40] = True  # A's end and the side seen beside it
    body[52:56, 42:78] = True  # B's bumper, one piece cut in two by the labels
    body[46:50, 85:115] = body[10:50, 85:89] = True  # C's end and side
    returns = labels > 0
    returns[:, 40:42] = returns[:, 80:85] = False  # the gaps beside B: closing's fill, no returns
    out = _unite_bodies(labels, body, returns, res)
    b = out[52, 50]
    assert b not in (out[48, 10], out[48, 100]) and out[48, 10] != out[48, 100]
    assert (out[52:56, 42:78] == b).all()  # B's whole bumper …
    assert (out[40:52, 42:78] == b).all()  # … and what grows from it through its returns
    assert (out[40:50, 40] == out[48, 10]).all()  # the gap's fill: the nearest lower body
    assert (out[10:50, 5:40] == out[48, 10]).all() and (out[10:50, 85:115] == out[48, 100]).all()
    assert (out == 0).sum() == (labels == 0).sum() and set(np.unique(out)) == {0, 1, 2, 3}
    # two neighbours whose lower bodies touch, each with most of its own in the piece: as they are
    two = np.zeros((40, 100), np.int32)
    two[5:35, 5:50], two[5:35, 50:95] = 1, 2
    touching = np.zeros(two.shape, bool)
    touching[28:32, 8:92] = True
    assert (_unite_bodies(two, touching, two > 0, res) == two).all()
    # a piece larger than one vehicle (3.9 m × 3 m) is not made one
    big = np.zeros(two.shape, bool)
    big[5:35, 8:12] = big[5:35, 88:92] = big[28:32, 8:92] = True
    big[5:8, 20:40] = True  # a part of instance 1 that is not in the piece
    big[5:8, 60:80] = True
    two_minor = two.copy()
    assert (_unite_bodies(two_minor, big, two > 0, res) == two).all()
    # a vehicle's far end that a fragment shares with the vehicle's own instance: as it is
    # (the piece is minor only in the vehicle's instance, which holds no other shared piece)
    far = np.zeros((60, 60), np.int32)
    far[5:45, 10:50] = 1
    far[45:55, 10:30] = 2  # the fragment
    end = np.zeros(far.shape, bool)
    end[10:40, 12:48] = True  # the vehicle's seen end
    end[42:48, 12:28] = True  # its far end, cut by the fragment's edge
    assert (_unite_bodies(far, end, far > 0, res) == far).all()
    # nothing shared: nothing to do
    assert (_unite_bodies(labels, labels > 0, returns, res) == labels).all()


def test_cars_seen_only_at_their_ends_by_a_low_scanner_are_one_instance_each():
    """A scanner at 1.3–1.5 m sees these cars at their aisle ends and through the gaps beside
    them, never their roofs. Was (this level): one car's lower body cut between two
    instances, each also holding part of a neighbour; 9 of 10 found. Now every car is one
    accepted instance (IoU ≥ 0.5) and every accepted instance is one car."""
    g = make_level(LevelConfig(seed=100, layout="two_rows", bays=5, fill=1.0, negatives=0,
                               scanner_height=(1.3, 1.5), points=1_000_000, surface_density=50))
    cleaned, inst = _segment(g)
    matched, seen = _one_instance_per_vehicle(g, cleaned, inst)
    assert len(seen) == 10 and matched == seen, sorted(seen - matched)


def test_neighbours_in_one_piece_are_parted_where_their_lower_bodies_leave_a_gap():
    """A scanner at 1.3–1.5 m, neighbours 0.28–0.3 m apart: a car and part of its neighbour
    came as one piece no size bound refuses (2.9 m × 2.4 m; 4.0 m × 2.5 m), twice on this
    level: 12 of 14 found. Across the row their lower bodies leave the gap empty; now every
    car is one accepted instance."""
    from zvec_core.synth.splits import _TUNE

    g = make_level(LevelConfig(seed=50_200, bays=8, **{**_TUNE, "side_gap": (0.28, 0.30), "wall_gap": (0.15, 0.2),
                                                        "scanner_height": (1.3, 1.5)}))
    cleaned, inst = _segment(g)
    matched, seen = _one_instance_per_vehicle(g, cleaned, inst)
    assert len(seen) == 14 and matched == seen, sorted(seen - matched)


def test_a_city_car_seen_in_stripes_is_not_taken_for_motorcycles_side_by_side():
    """A scanner at 1.3–1.5 m sees this city car (1.5 m tall) as three stripes each under
    1.3 m wide, which the rule for motorcycles, bicycles and trolleys side by side refused.
    Things that tall are a vehicle's: it is accepted (IoU ≥ 0.8), nothing on the level is
    refused as small things side by side."""
    from zvec_core.synth.splits import _TUNE

    g = make_level(LevelConfig(seed=50_100, bays=8, **{**_TUNE, "scanner_height": (1.3, 1.5)}))
    cleaned, inst = _segment(g)
    label = g.label[cleaned.index]
    car = np.flatnonzero(label == 9)
    assert g.vehicles[9]["family"] == "city" and len(car) >= 1000
    holding = max(inst, key=lambda i: np.count_nonzero(label[i.indices] == 9))
    assert holding.accepted, holding.reason
    iou = np.count_nonzero(label[holding.indices] == 9) / len(np.union1d(holding.indices, car))
    assert iou >= 0.8
    assert not any((i.reason or "").endswith("(motorcycles, bicycles, trolleys)") for i in inst)


def test_a_low_wall_seen_only_between_the_vehicles_in_front_of_it_goes_whole():
    """The low wall between the halves of a middle double row, 1 m high: seen only in the
    gaps between the vehicles whose noses are 0.1 m from it — stretches shorter than a
    vehicle, which the thin-structure test leaves — and along its free end. Its line is
    taken from the free end and the stretches go too; not one pixel of the vehicles."""
    from zvec_core.config import ClassicalSegmenterConfig
    from zvec_core.segment._classical import _long_thin, _wall_lines

    res, cfg = 0.05, ClassicalSegmenterConfig()
    height = np.full((200, 600), np.nan, np.float32)
    height[100:103, 300:580] = 1.0  # the free stretch, 14 m
    cars = np.zeros(height.shape, bool)
    for x0 in range(20, 300, 44):  # 1.8 m cars every 2.2 m, noses 0.1 m from the wall
        cars[10:98, x0:x0 + 36] = True
        height[100:103, x0 + 36:x0 + 44] = 1.0  # the wall, seen in the 0.4 m gap beside each
    height[cars] = 1.5
    mask = np.nan_to_num(height, nan=-np.inf) >= cfg.min_height
    walls = _long_thin(mask, res, cfg)
    wall_px = (np.nan_to_num(height, nan=0) == 1.0)
    assert walls[wall_px].mean() < 0.9  # the stretches between the cars stay there
    lines = _wall_lines(mask, walls, np.nan_to_num(height, nan=-np.inf), res, cfg)
    assert (walls | lines)[wall_px].all()
    assert not (walls | lines)[cars].any()


def test_a_walls_free_stretch_with_a_vehicles_outline_hanging_off_its_end_is_a_wall():
    """The low middle wall of a four-row layout, 11 m of it free; at one end the corner of a
    car seen as an outline only (no roof), its nose on the wall, and at the other a stub of
    another's bumper: the thin part they make has a rectangle tilted by 12°, along which no
    straight run of a vehicle's length lies, so the wall stayed (was, on a development set:
    the whole middle wall joined to the cars in front of it, three instances' background).
    The part's strongest line gives the wall's angle; the outline stays."""
    from zvec_core.config import ClassicalSegmenterConfig
    from zvec_core.segment._classical import _long_thin

    res, cfg = 0.05, ClassicalSegmenterConfig()
    height = np.full((200, 600), np.nan, np.float32)
    height[100:104, 300:520] = 1.0  # the free stretch, 11 m × 0.2 m
    outline = np.zeros(height.shape, bool)
    outline[104:150, 296:300] = True  # the car's nose corner: down its side...
    outline[146:150, 230:300] = True  # ...and along it
    outline[96:100, 510:520] = True  # the stub
    height[outline] = 1.3
    mask = np.nan_to_num(height, nan=-np.inf) >= cfg.min_height
    walls = _long_thin(mask, res, cfg)
    assert walls[100:104, 300:520].mean() > 0.95
    assert walls[outline].sum() <= 0.05 * outline.sum()  # where the wall's thickening reaches


def test_a_row_of_sparsely_seen_pickups_flush_across_tight_gaps_is_not_taken_for_a_wall():
    """Pickups 0.15–0.2 m apart, noses 0–5 cm from the wall, 2 cm range noise and ghosts:
    each one's footprint is speckle (no 0.4 m disk fits in it, so all of it is "thin"), and
    the tailgates facing the aisle, dense and flush, are a straight run longer than a
    vehicle across the gaps. Was: that run taken for a wall with 78 % of a pickup's points,
    3 of the 7 pickups only their cab (IoU ≈ 0.2). Closing the speckle first
    (``thin_close_radius``) leaves the run a vehicle's; every pickup is one instance."""
    g = make_level(LevelConfig(seed=2, bays=4, families=("pickup",), noise=0.02, ghost_rate=0.25,
                               side_gap=(0.15, 0.2), wall_gap=(0.0, 0.05), negatives=0, points=750_000))
    cleaned, inst = _segment(g)
    matched, counted = _one_instance_per_vehicle(g, cleaned, inst)
    assert len(counted) == 7 and counted <= matched, sorted(counted - matched)


def test_ghost_returns_behind_a_vehicles_glass_go_back_to_the_background():
    """A quarter of the glass returns come from behind the glass (5 cm–1.2 m along the ray,
    labelled outliers); the BEV takes those over a footprint into its vehicle. The filter's
    off-surface pass gives over a third of them back to the background (here 38 %) and next to
    none of the vehicles' own returns (0.3 %): each accepted instance is the one without the pass less the
    points its ``off_surface`` counts, and its IoU with its vehicle rises."""
    g = make_level(LevelConfig(seed=3, bays=4, ghost_rate=0.25, negatives=0, points=750_000))
    cleaned, kept = _segment(g, FilterConfig(shell_gap=0, take_inside=False))
    _, whole = _segment(g, FilterConfig(ghost_voxel=0, shell_gap=0, take_inside=False))
    label, ghost = g.label[cleaned.index], g.cls[cleaned.index] == LEVEL_CLASSES["ghost"]
    gone_ghosts = gone_own = n_ghosts = n_own = 0
    for a, b in zip(kept, whole):
        assert (a.id, a.accepted) == (b.id, b.accepted)
        if not a.accepted:
            np.testing.assert_array_equal(a.indices, b.indices)
            continue
        gone = np.setdiff1d(b.indices, a.indices)
        assert np.isin(a.indices, b.indices).all() and len(gone) == a.stats.off_surface
        assert a.stats.n_points == len(a.indices)
        ids, n = np.unique(label[b.indices][label[b.indices] >= 0], return_counts=True)
        own = int(ids[np.argmax(n)])
        gone_ghosts += ghost[gone].sum()
        n_ghosts += ghost[b.indices].sum()
        gone_own += (label[gone] == own).sum()
        n_own += (label[b.indices] == own).sum()
    assert n_ghosts > 500
    assert gone_ghosts >= 0.35 * n_ghosts and gone_own <= 0.006 * n_own, (gone_ghosts, n_ghosts, gone_own, n_own)
    # none of the points given back is in another instance: they are the background's
    gone_all = np.setdiff1d(np.concatenate([b.indices for b in whole if b.accepted]),
                            np.concatenate([a.indices for a in kept if a.accepted]))
    assert ghost[gone_all].mean() > 0.6
    # and the instances are the truer for it (instance_scores' mean IoU over matches)
    from zvec_core.metrics import instance_scores

    iou = [instance_scores([cleaned.index[i.indices] for i in inst if i.accepted], g.label,
                           domain=cleaned.index)["mean_iou"] for inst in (kept, whole)]
    assert iou[0] > iou[1] + 0.005, iou


@pytest.mark.parametrize("families", [("hatch", "saloon", "suv", "estate", "pickup"), ("van",)])
def test_ghosts_under_a_vehicles_shell_go_back_and_its_own_returns_stay(families):
    """In a dense scan most ghosts share a voxel with others and pass the off-surface test.
    Inside a vehicle's footprint and above its underbody nothing but its shell is seen: the
    returns there with 0.15 m of air over them in their column go back to the background —
    ghosts (a van's in its roof above the band too), next to none of the vehicles' own. Each
    accepted instance is the one without the rule less what ``off_surface`` counts more."""
    from zvec_core.metrics import instance_scores
    from zvec_core.preprocess import above_band

    g = make_level(LevelConfig(seed=4, bays=4, families=families, ghost_rate=0.25, negatives=0,
                               points=900_000, surface_density=50))
    cleaned, rec = preprocess(g.cloud)
    above = above_band(g.cloud, rec)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=SegmentConfig().resolution)
    masks = get_segmenter().segment(bev)
    rows = np.concatenate([cleaned.index, above])
    found = [lift_and_filter(cleaned.xyz, bev, masks, rec.ground, FilterConfig(shell_gap=gap),
                             above=g.cloud.xyz[above], above_top=rec.roof_top) for gap in (0.15, 0)]
    ghost = g.cls == LEVEL_CLASSES["ghost"]
    gone_ghosts = gone_own = n_ghosts = n_own = gone_roof = 0
    for a, b in zip(*found):
        assert (a.id, a.accepted) == (b.id, b.accepted)
        if not a.accepted:
            continue
        gone = rows[np.setdiff1d(b.indices, a.indices)]
        assert np.isin(a.indices, b.indices).all()
        assert len(gone) == a.stats.off_surface - b.stats.off_surface
        assert a.stats.roof == np.count_nonzero(a.indices >= len(cleaned))
        gone_roof += b.stats.roof - a.stats.roof
        lab = g.label[rows[b.indices]]
        ids, n = np.unique(lab[lab >= 0], return_counts=True)
        own = int(ids[np.argmax(n)])
        gone_ghosts += ghost[gone].sum()
        n_ghosts += ghost[rows[b.indices]].sum()
        gone_own += (g.label[gone] == own).sum()
        n_own += n.max()
    assert n_ghosts > 1000
    assert gone_ghosts >= 0.18 * n_ghosts and gone_own <= 0.003 * n_own, (gone_ghosts, n_ghosts, gone_own, n_own)
    if families == ("van",):
        assert gone_roof > 100  # (ghosts under a van's roof, above the band)
    iou = [instance_scores([rows[i.indices] for i in inst if i.accepted], g.label, domain=rows)["mean_iou"]
           for inst in found]
    assert iou[0] > iou[1] + 0.005, iou


def test_a_wall_meeting_another_at_a_corner_is_taken_out_in_front_of_a_nose_too():
    """A car's nose on a wall hides the stretch in front of it from the thin-structure test
    (a disk fits in car and wall together), and the wall either side of it meets another at
    a corner: two L's. Each arm of an L is a line of its own, so the stretch goes by its
    line (was: an L is not a line, and the stretch stayed with the car); of the car, at most the one
    column (5 cm) touching the wall that the line's one-pixel margin takes."""
    from zvec_core.config import ClassicalSegmenterConfig
    from zvec_core.segment._classical import wall_pixels

    res, cfg = 0.05, ClassicalSegmenterConfig()
    height = np.full((300, 400), np.nan, np.float32)
    height[:, 0:3] = 2.0  # a wall along the whole west side, 15 m
    height[0:3, :] = 2.0  # and the south and north walls meeting it, 20 m
    height[297:300, :] = 2.0
    car = np.zeros(height.shape, bool)
    car[100:136, 3:93] = True  # a 4.5 m × 1.8 m car, nose at the west wall
    height[car] = 1.5
    h = np.nan_to_num(height, nan=-np.inf)
    walls = wall_pixels(h >= cfg.min_height, h, res, cfg)
    assert walls[:, 0:3].all() and walls[0:3, :].all() and walls[297:300, :].all()
    assert not walls[100:136, 4:93].any()


def test_middle_row_vehicles_seen_from_both_aisles_are_one_instance_each():
    """Four rows: the middle double row's vehicles face a 1 m wall, each seen from its own
    aisle at one end and over the wall, from the far aisle, at the other. Was (this
    level): one vehicle's far end accepted as a vehicle of its own, one rejected as a
    sliver. Now every middle-row vehicle is one accepted instance (IoU ≥ 0.5), every
    accepted instance is one vehicle, none holds the wall."""
    g = make_level(LevelConfig(seed=44, layout="four_rows", bays=6, fill=1.0, negatives=0,
                               scanner_height=(1.7, 1.8), points=1_500_000, surface_density=50))
    cleaned, inst = _segment(g)
    label, cls = g.label[cleaned.index], g.cls[cleaned.index]
    size = np.bincount(label[label >= 0], minlength=len(g.vehicles))
    matched = set()
    for i in (i for i in inst if i.accepted):
        lab = label[i.indices]
        ids, n = np.unique(lab[lab >= 0], return_counts=True)
        best = int(ids[np.argmax(n)])
        iou = n.max() / (size[best] + len(lab) - n.max())
        assert iou >= 0.5, (i.stats, dict(zip(ids.tolist(), n.tolist())))
        assert np.mean(cls[i.indices] == LEVEL_CLASSES["wall"]) < 0.05, i.stats
        matched.add(best)
    middle = {v["id"] for v in g.vehicles if v["row"].startswith("mid") and size[v["id"]] >= 300}
    assert len(middle) == 12 and middle <= matched, sorted(middle - matched)


def test_a_pallet_the_bev_joined_to_a_car_goes_back_to_the_background():
    """A tune level (the sparse family's): a pallet 0.2 m off a car's corner, joined to it
    in the BEV — 384 pallet points in the car's instance (18 %), its footprint tilted 37°
    to take both. Its own part in 3D, lower than the car and outside its footprint, goes
    back to the background; the car's instance is the car, square to its bay."""
    from zvec_core.synth.splits import split_scenes

    scene = next(s for s in split_scenes("tune", 1, bays=8) if s.family == "sparse")
    g = make_level(scene.config)
    pallet = LEVEL_CLASSES["pallet"]

    def car_and_pallet(filt):
        cleaned, inst = _segment(g, filt)
        label, cls = g.label[cleaned.index], g.cls[cleaned.index]
        car = next(i for i in inst if i.accepted and np.mean(label[i.indices] == 0) > 0.5)
        in_any = sum(np.count_nonzero(cls[i.indices] == pallet) for i in inst if i.accepted)
        return car, np.count_nonzero(cls[car.indices] == pallet), in_any, label, cls

    car, held, _, _, _ = car_and_pallet(FilterConfig(detach_voxel=0))
    assert held > 300  # the failure, without the rule
    car, held, in_any, label, cls = car_and_pallet(FilterConfig())
    assert held == 0 and in_any == 0
    assert car.stats.detached >= 300
    assert np.mean(label[car.indices] == -1) < 0.01
    yaw = car.stats.yaw_deg % 90
    assert min(yaw, 90 - yaw) < 5  # square to the bay again


@pytest.mark.parametrize("beside, taken", [
    ("trolley", True),  # 1.1 m tall, 0.3 m from the car's side: taken out
    ("tall", False),  # as tall as the car: a neighbour's part, the merge's business
    ("inside", False),  # apart from the car, lower, but under its footprint: the car's own (a tyre)
    # the trolley beside a car's end face (2.1 m × 1.2 m): lower than any vehicle, so no vehicle's
    # own — it goes, and what is left is the end view it is (before 2026-12-24 the piece stayed
    # whole, "full", with the trolley: stacked tyres beside a van's end held 6–19 % of such
    # pieces on the development sets)
    ("end face", True),
    ("in pieces", False),  # a sparse car in three parts, its largest (the roof, 0.8 m) no vehicle alone
    # lower, beyond the car's end across a 0.3 m shadow gap, within its width: its own far end
    # (the first generator's demo garage: five cars lost theirs, 73–245 points, to the rule)
    ("far end", False),
    # a neighbour's side and roof edge seen over the gap, 0.25 m across, taller than the car:
    # a sliver beside it, taken out (the development sets: 100–900 points of a neighbour along
    # many a vehicle's long edge)
    ("sliver", True),
], ids=lambda v: str(v))
def test_only_lower_things_outside_a_vehicle_are_detached(rng, beside, taken):
    """The rule on one lifted mask holding a 4.5 m × 1.8 m car (1.5 m tall; 2.1 m × 1.2 m
    for the end face) and a thing beside it, and nothing else."""
    car = box_surface(rng, 30000, (3.0, 3.0, 0.25), (5.1, 4.2, 1.5) if beside == "end face" else (7.5, 4.8, 1.5))
    if beside == "in pieces":  # roof and cabin, boot: 0.2 m apart
        car = np.concatenate([box_surface(rng, 12000, (3.0, 3.0, 1.0), (3.8, 4.8, 1.5)),
                              box_surface(rng, 8000, (4.0, 3.0, 0.3), (5.5, 4.8, 1.45))])
    low = box_surface(rng, 2000, (4.0, 5.1, 0.2), (5.5, 5.7, 1.1))
    thing = {"trolley": low, "end face": low, "tall": box_surface(rng, 2000, (4.0, 5.1, 0.3), (5.5, 5.7, 1.5)),
             "inside": box_surface(rng, 2000, (4.0, 3.3, 0.02), (4.5, 4.5, 0.06)),
             "far end": box_surface(rng, 2000, (7.8, 3.2, 0.3), (8.4, 4.6, 1.0)),
             "sliver": box_surface(rng, 2000, (4.0, 5.1, 0.6), (6.0, 5.35, 1.6)),
             "in pieces": box_surface(rng, 4000, (2.0, 3.0, 0.3), (2.8, 4.8, 0.9))}[beside]  # the bonnet
    xyz = np.concatenate([car, thing])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    both = bev.count > 0  # one mask over both, as a hull fill leaves them
    (inst,) = lift_and_filter(xyz, bev, [InstanceMask(both, 1.0, "test")], FLAT, FilterConfig())
    assert inst.accepted and inst.stats.view == ("end" if beside == "end face" else "full")
    n_thing = np.count_nonzero(inst.indices >= len(car))
    assert (n_thing == 0) == taken
    assert inst.stats.detached == (len(thing) if taken else 0)
    if taken:
        assert inst.stats.width == pytest.approx(1.2 if beside == "end face" else 1.8, abs=0.05)


def test_a_motorcycle_as_big_in_the_scan_as_the_car_beside_it_is_taken_out(rng):
    """One lifted mask: the 2.25 m × 1.8 m of an estate its aisle saw (1.5 m tall, 6 500
    returns) and, a metre beyond its end and off to one side, a motorcycle (1.05 m tall) seen
    as closely: 5 700 returns, 47 % of the piece. Their rectangle is a 5.5 m × 2 m "vehicle"
    (a development set: an estate with a motorcycle, 46 % background, accepted whole). A part
    lower than any vehicle now goes whatever its share (more than a quarter of a piece was
    never taken out: a merged pair's second vehicle); fails without it."""
    car = box_surface(rng, 6500, (1.2, 3.0, 0.1), (3.0, 5.25, 1.5))
    moto = box_surface(rng, 5700, (0.2, 6.2, 0.2), (0.9, 7.9, 1.05))
    xyz = np.concatenate([car, moto])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    (inst,) = lift_and_filter(xyz, bev, [InstanceMask(bev.count > 0, 1.0, "test")], FLAT,
                              FilterConfig(ghost_voxel=0))
    assert inst.accepted and inst.indices.max() < len(car) and len(inst.indices) == len(car)
    assert inst.stats.detached == len(moto)


@pytest.mark.parametrize("case", ["neighbour's sliver", "sides only"])
def test_a_neighbours_sliver_across_a_tight_gap_goes_but_a_cars_own_side_stays(rng, case):
    """One lifted mask: a 4.5 m × 1.8 m car and, 0.15 m beside it, 0.25 m of a neighbour's side
    and roof edge, taller than the car, joined to it in 3D by a few strays in the gap (the 8 cm
    parts cannot part them): the gap across the footprint does, and the sliver goes (fails
    without the rule). A car seen only along its two sides (a low scanner, no roof, no ends;
    its far side sparse) keeps both: the empty middle between them is no narrow gap, and
    what would be left is no vehicle."""
    if case == "sides only":
        near = box_surface(rng, 6000, (3.0, 3.0, 0.3), (7.5, 3.1, 1.3))
        far = box_surface(rng, 1200, (3.0, 4.7, 0.3), (7.5, 4.8, 1.3))
        xyz = np.concatenate([near, far])
        thing = np.zeros(len(xyz), bool)
        thing[len(near):] = True
    else:
        car = box_surface(rng, 30000, (3.0, 3.0, 0.25), (7.5, 4.8, 1.5))
        sliver = box_surface(rng, 2000, (4.0, 4.95, 0.6), (6.5, 5.2, 1.6))
        strays = np.c_[np.linspace(4.2, 6.2, 12), np.full(12, 4.87), np.linspace(0.7, 1.4, 12)]
        xyz = np.concatenate([car, strays, sliver])
        thing = np.zeros(len(xyz), bool)
        thing[len(car) + len(strays):] = True
    bev = rasterize(xyz, FLAT, resolution=0.05)
    # (the off-surface pass off: these boxes are filled volumes, not surfaces, and a sparse
    # volume's returns are off any plane their neighbours show)
    (inst,) = lift_and_filter(xyz, bev, [InstanceMask(bev.count > 0, 1.0, "test")], FLAT,
                              FilterConfig(ghost_voxel=0))
    assert inst.accepted and inst.stats.view == "full"
    held = np.count_nonzero(thing[inst.indices])
    if case == "sides only":
        assert held == thing.sum() and inst.stats.detached == 0
        assert inst.stats.width == pytest.approx(1.8, abs=0.05)
    else:
        assert held == 0 and inst.stats.detached == thing.sum()
        assert inst.stats.width == pytest.approx(1.8, abs=0.05)


def _one_mask_each(parts):
    """(points, BEV, one mask per part, the parts' first rows and the end) of ``parts`` side by side."""
    xyz = np.concatenate(parts)
    bev = rasterize(xyz, FLAT, resolution=0.05)
    start = np.cumsum([0] + [len(p) for p in parts])
    masks = []
    for a, b in zip(start, start[1:]):
        m = np.zeros(bev.height.size, bool)
        m[bev.pixel_of[a:b]] = True
        masks.append(InstanceMask(m.reshape(bev.shape), 1.0, "test"))
    return xyz, bev, masks, start


@pytest.mark.parametrize("scene", ["dense", "all sparse", "few"])
def test_a_piece_far_sparser_than_the_scenes_vehicles_is_refused(rng, scene):
    """Six car-sized pieces, one mask each: five cars and one piece holding a twentieth of
    their returns per m² (the far ends of two vehicles and the wall between, spread over a
    car's rectangle) — refused, saying why. A scene whose vehicles are all that sparse
    (a sparse scanner) keeps them all; so does a scene of too few to know its typical density."""
    n_car = {"dense": 30000, "all sparse": 1500, "few": 30000}[scene]
    count = 3 if scene == "few" else 5
    parts = [box_surface(rng, n_car, (3.0 + 2.6 * k, 3.0, 0.25), (4.8 + 2.6 * k, 7.5, 1.5)) for k in range(count)]
    parts.append(box_surface(rng, 1500, (3.0 + 2.6 * count, 3.0, 0.25), (4.8 + 2.6 * count, 7.5, 1.5)))
    xyz, bev, masks, start = _one_mask_each(parts)
    inst = lift_and_filter(xyz, bev, masks, FLAT, FilterConfig())
    sparse = next(i for i in inst if np.all(i.indices >= start[-2]))
    others = [i for i in inst if i is not sparse]
    assert all(i.accepted for i in others)
    if scene == "dense":
        assert not sparse.accepted and sparse.reason.startswith("0.05 of the scene's typical returns per m²")
    else:
        assert sparse.accepted
    assert all(i.accepted for i in lift_and_filter(xyz, bev, masks, FLAT, FilterConfig(min_relative_density=0)))


def test_an_end_view_sparser_than_the_scenes_vehicles_is_refused(rng):
    """An end view is the face the aisle saw, nearest the scanner: sampled at least like the
    scene's other vehicles. Five cars and a 2.0 m × 1.1 m end-view piece at half their
    returns per m² (a part of a vehicle found in another piece) — refused; at their density
    — kept as an end view."""
    cars = [box_surface(rng, 30000, (3.0 + 2.6 * k, 3.0, 0.25), (4.8 + 2.6 * k, 7.5, 1.5)) for k in range(5)]
    density = 30000 / (1.8 * 4.5)
    for share, kept in ((0.5, False), (1.0, True)):
        end = box_surface(rng, int(share * density * 2.0 * 1.1), (16.0, 3.0, 0.3), (18.0, 4.1, 1.45))
        parts = cars + [end]
        xyz, bev, masks, start = _one_mask_each(parts)
        inst = lift_and_filter(xyz, bev, masks, FLAT, FilterConfig())
        piece = next(i for i in inst if np.all(i.indices >= start[-2]))
        assert piece.stats.view == "end"
        assert piece.accepted == kept, piece.reason
        if not kept:
            assert "for an end view" in piece.reason


def test_the_two_halves_of_a_car_cut_down_its_length_are_one_instance(rng):
    """An end face runs across its vehicle. Five cars 4.5 m long along y, and beside them a
    car seen as a U by a low scanner, cut down its middle: two pieces 2.3 m along y and 1.0 m
    across, each as wide as a vehicle and shallow like an end view (was: both accepted as end
    views, two false vehicles for one car). Lying along the cars' axis side by side, they are
    joined: one instance seen in full, 2.1 m wide. One such piece alone stays an end view."""
    cars = [box_surface(rng, 30000, (3.0 + 2.6 * k, 3.0, 0.25), (4.8 + 2.6 * k, 7.5, 1.5)) for k in range(5)]
    halves = [box_surface(rng, 8000, (16.0, 3.0, 0.3), (17.0, 5.3, 1.45)),
              box_surface(rng, 8000, (17.1, 3.0, 0.3), (18.1, 5.3, 1.45))]
    xyz, bev, masks, start = _one_mask_each(cars + halves)
    inst = lift_and_filter(xyz, bev, masks, FLAT, FilterConfig())
    assert len(inst) == 6 and all(i.accepted for i in inst)
    car = next(i for i in inst if np.all(i.indices >= start[-3]))
    assert len(car.indices) == 16000 and car.stats.view == "full"
    assert car.stats.width == pytest.approx(2.1, abs=0.05)
    xyz, bev, masks, start = _one_mask_each(cars + halves[:1])
    piece = next(i for i in lift_and_filter(xyz, bev, masks, FLAT, FilterConfig()) if np.all(i.indices >= start[-2]))
    assert piece.accepted and piece.stats.view == "end"


@pytest.mark.parametrize("seed", [0, 4])
def test_a_motorcycle_beside_a_van_seen_as_an_l_leaves_the_van_whole(seed):
    """One lifted mask: a 5.3 m × 2.0 m van seen as an L (its end face and one long side, the
    roof barely seen) and, 0.5 m off its side, a motorcycle at 40°. The pair's rectangle is
    3.5–3.9 m wide: the mask was refused whole, or cut along the van into a side, an L and the
    motorcycle (a development set: a van seen so, half of it with the motorcycle in one
    accepted instance). The motorcycle — lower than any vehicle, apart in 3D — now goes before
    the split is tried, and the van is one instance (fails without it)."""
    rng = np.random.default_rng(seed)
    end = box_surface(rng, 6000, (0.0, 0.0, 0.3), (2.0, 0.1, 2.0))
    side = box_surface(rng, 12000, (1.9, 0.0, 0.3), (2.0, 5.3, 2.0))
    roof = np.c_[rng.uniform(0, 2, 200), rng.uniform(0, 5.3, 200), np.full(200, 2.0)]
    van = np.concatenate([end, side, roof])
    moto = box_surface(rng, 1500, (-0.4, -1.05, 0.2), (0.4, 1.05, 1.1))
    a = np.radians(40)
    moto[:, :2] = moto[:, :2] @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) + [3.4, 3.3]
    xyz = np.concatenate([van, moto])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    inst = lift_and_filter(xyz, bev, [InstanceMask(bev.count > 0, 1.0, "test")], FLAT, FilterConfig(ghost_voxel=0))
    accepted = [i for i in inst if i.accepted]
    assert len(accepted) == 1
    (v,) = accepted
    assert len(v.indices) == len(van) and v.indices.max() < len(van)
    assert v.stats.detached == len(moto)
    assert v.stats.length == pytest.approx(5.3, abs=0.05) and v.stats.width == pytest.approx(2.0, abs=0.05)


@pytest.mark.parametrize("case", ["motorcycle at a wall", "a car's end"])
def test_an_end_view_whose_only_high_returns_are_a_walls_edge_is_no_vehicle(rng, case):
    """One lifted mask: a motorcycle (1.6 m × 0.5 m, 1.1 m tall) nose to a wall, with the strip
    of wall behind its nose (up to 2 m): a vehicle's end to Eq. 2 and the end-view rule (1.7 m
    across, 0.6 m deep, 1.9 m tall) — it was accepted, all background (a development set:
    two such, 3 300 and 2 800 motorcycle points, 500 of wall). What is above h_min is 5 cm of
    its width, no roof edge across it: refused with that reason (fails without it). A car's
    end seen alone (1.8 m across, 0.6 m deep, its top across it) stays a vehicle."""
    if case == "a car's end":
        xyz = box_surface(rng, 3600, (0.0, 0.0, 0.3), (1.8, 0.6, 1.45))
    else:
        moto = box_surface(rng, 3000, (0.05, 0.0, 0.2), (1.65, 0.5, 1.1))
        wall = np.c_[rng.uniform(-0.05, 0.0, 600), rng.uniform(-0.05, 0.55, 600), rng.uniform(0.05, 2.0, 600)]
        xyz = np.concatenate([moto, wall])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    (inst,) = lift_and_filter(xyz, bev, [InstanceMask(bev.count > 0, 1.0, "test")], FLAT, FilterConfig(ghost_voxel=0))
    assert inst.stats.view == "end"
    if case == "a car's end":
        assert inst.accepted, inst.reason
    else:
        assert not inst.accepted
        assert inst.reason.startswith("end view whose returns above h_min 1.25 m span 0.03 of its width")


@pytest.mark.parametrize("end_view_min_depth", [0.5, 1.25])
def test_after_its_ghosts_go_an_instance_is_judged_on_what_it_keeps(end_view_min_depth):
    """A car's end 1.8 m across and 1.2 m deep (an end view), with 100 ghost returns
    10–20 cm behind its back face: with them its footprint is 1.34 m deep, a full view. Once
    the off-surface pass has taken half of them out, the instance is judged on what it keeps:
    an end view 1.2 m deep (it stayed a full view 1.2 m wide: on the report split 8 accepted
    instances under 1.3 m wide); where 1.2 m is too shallow for an end view (the setting at
    1.25 m) it is no vehicle without them, and stays as it was (fail without it)."""
    rng = np.random.default_rng(0)
    end = box_surface(rng, 30000, (0.0, 0.0, 0.3), (1.8, 1.2, 1.5))
    ghosts = np.c_[rng.uniform(0.1, 1.7, 100), rng.uniform(1.3, 1.4, 100), rng.uniform(0.9, 1.4, 100)]
    xyz = np.concatenate([end, ghosts])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    mask = [InstanceMask(bev.count > 0, 1.0, "test")]
    cfg = FilterConfig(end_view_min_depth=end_view_min_depth)
    (before,) = lift_and_filter(xyz, bev, mask, FLAT, cfg.model_copy(update={"ghost_voxel": 0}))
    (after,) = lift_and_filter(xyz, bev, mask, FLAT, cfg)
    assert before.accepted and before.stats.view == "full" and before.stats.width > 1.3
    assert after.accepted
    if end_view_min_depth < 1.2:
        assert after.stats.view == "end" and after.stats.off_surface > 40
        assert after.stats.width == pytest.approx(1.2, abs=0.03) and after.stats.length == pytest.approx(1.8, abs=0.03)
        assert after.confidence == vehicle_confidence(after.stats, cfg)
    else:
        assert after.stats == before.stats and after.stats.off_surface == 0
        np.testing.assert_array_equal(after.indices, before.indices)


def test_a_pillar_beside_an_end_view_that_its_ghosts_made_deep_goes_once_they_are_gone():
    """The end of the previous test with a pillar (0.4 m square, as tall as the band) 0.13 m
    beside it: with its ghosts the instance is a full view 2.3 m long, and the sliver rule
    looked across its depth. Judged again as an end view once they are gone, across it is
    along its length: the pillar beyond the gap goes back to the background (on the report
    split a 5.8 m van's end kept 880 returns of a pillar beside it this way; fails without)."""
    rng = np.random.default_rng(0)
    end = box_surface(rng, 30000, (0.0, 0.0, 0.3), (1.8, 1.2, 1.5))
    ghosts = np.c_[rng.uniform(0.1, 1.7, 100), rng.uniform(1.3, 1.4, 100), rng.uniform(0.9, 1.4, 100)]
    pillar = box_surface(rng, 4000, (-0.53, 0.0, 0.05), (-0.13, 0.4, 2.0))
    pillar = pillar[pillar[:, 2] < 2.0]  # (its faces, cut by the band's top)
    xyz = np.concatenate([end, ghosts, pillar])
    is_pillar = np.arange(len(xyz)) >= len(end) + len(ghosts)
    bev = rasterize(xyz, FLAT, resolution=0.05)
    mask = [InstanceMask(bev.count > 0, 1.0, "test")]
    (before,) = lift_and_filter(xyz, bev, mask, FLAT, FilterConfig(ghost_voxel=0))
    (after,) = lift_and_filter(xyz, bev, mask, FLAT)
    assert before.accepted and before.stats.view == "full" and before.stats.length > 2.2
    assert is_pillar[before.indices].sum() > 0.9 * is_pillar.sum()
    assert after.accepted and after.stats.view == "end"
    assert not is_pillar[after.indices].any()
    assert after.stats.length == pytest.approx(1.8, abs=0.03) and after.stats.width == pytest.approx(1.2, abs=0.03)
    assert after.stats.detached == is_pillar.sum()
    assert after.confidence == vehicle_confidence(after.stats, FilterConfig())


@pytest.mark.parametrize("case", ["a van's side and a trolley", "a car and a pallet"])
def test_one_side_of_a_vehicle_beside_a_trolley_is_no_vehicle(rng, case):
    """One lifted mask: the upper side of a van seen over its neighbour (2.7 m long, 12 cm
    thick, 0.9–1.9 m up) and, 1 m off it, a trolley at 25° (0.9 m × 0.6 m, 1 m tall). Their
    rectangle is 2.7 m × 1.6 m and 1.9 m tall, a vehicle to Eq. 2 and the width bounds (a
    development set: such a pair accepted, 46 % background); in 3D they are two parts, the
    only one reaching h_min a sliver: refused with that reason (fails without it; with the
    rule off, ``detach_voxel`` 0, it is accepted). A car with a pallet beside it (two parts
    too, the tall one 1.8 m wide) stays a vehicle."""
    if case == "a car and a pallet":
        body = box_surface(rng, 20000, (0.0, 0.0, 0.3), (4.5, 1.8, 1.5))
        low = box_surface(rng, 1500, (1.5, 2.1, 0.1), (2.3, 2.9, 0.4))
    else:
        body = box_surface(rng, 3000, (0.0, 0.0, 0.9), (2.7, 0.12, 1.9))
        low = box_surface(rng, 1500, (-0.45, -0.3, 0.1), (0.45, 0.3, 1.0))
        a = np.radians(25)
        low[:, :2] = low[:, :2] @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) + [1.3, 1.2]
    xyz = np.concatenate([body, low])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    mask = [InstanceMask(bev.count > 0, 1.0, "test")]
    (inst,) = lift_and_filter(xyz, bev, mask, FLAT, FilterConfig(ghost_voxel=0))
    if case == "a car and a pallet":
        assert inst.accepted, inst.reason
        assert inst.stats.width == pytest.approx(1.8, abs=0.05)
    else:
        assert not inst.accepted
        assert inst.reason.startswith("its only part reaching h_min 1.25 m is 0.12 m wide (< 0.5)")
        (whole,) = lift_and_filter(xyz, bev, mask, FLAT, FilterConfig(ghost_voxel=0, detach_voxel=0))
        assert whole.accepted and whole.stats.length == pytest.approx(2.7, abs=0.05)


def test_a_thin_thing_beside_an_end_views_side_is_not_its_far_end(rng):
    """One lifted mask: a van seen at its end (1.9 m across, 1.1 m deep, 2 m tall) and, 0.3 m
    beyond its side, a board as tall (10 cm thick, 0.7 m deep): apart in 3D. In an end view
    the footprint's length lies across the vehicle; the detach rule read it along, took the
    board for the van's own far end "in line" and kept it (the end view 2.3 m across). Read
    across, the board is a sliver beside the van and goes (fails without it)."""
    end = box_surface(rng, 5000, (0.0, 0.0, 0.3), (1.9, 1.1, 2.0))
    board = np.c_[rng.uniform(2.2, 2.3, 400), rng.uniform(0.2, 0.9, 400), rng.uniform(0.1, 1.95, 400)]
    xyz = np.concatenate([end, board])
    bev = rasterize(xyz, FLAT, resolution=0.05)
    (inst,) = lift_and_filter(xyz, bev, [InstanceMask(bev.count > 0, 1.0, "test")], FLAT, FilterConfig(ghost_voxel=0))
    assert inst.accepted and inst.stats.view == "end"
    assert inst.stats.detached == len(board) and inst.indices.max() < len(end)
    assert inst.stats.length == pytest.approx(1.9, abs=0.05)


# ---------------------------------------------------------------- roofs above the height band


def _split_at_the_band(xyz: np.ndarray, top: float = 2.0, cap: float = 2.65):
    """(in the band, above it and below the cap): what preprocessing hands the filter."""
    h = xyz[:, 2]
    return np.flatnonzero((h > 0.05) & (h <= top)), np.flatnonzero((h > top) & (h <= cap))


@pytest.mark.parametrize("case", ["tall van", "van under a duct", "car under a duct", "two vans 0.15 m apart",
                                  "van 0.15 m from a pillar", "car holding a pillar's returns"])
def test_a_vehicle_taller_than_the_band_takes_back_its_roof_and_nothing_over_it(rng, case):
    """The band (paper: nothing above 2 m) cut the roof off every vehicle taller than it (the
    report split: 35 of 126 segmented vehicles, completed from what was left at F@5 cm 0.54).
    An accepted vehicle reaching the band's top takes back the points above it that are its
    roof — joined to its top through occupied voxels — and not a duct 0.25 m over it, nor
    anything over a car that stays under the band, nor its neighbour's roof, nor the pillar
    beside it (the report split: 150–700 pillar points in three vans' roofs before the
    columns a pillar rises through were left out)."""
    parts = [box_surface(rng, 30000, (0.0, 0.0, 0.1), (5.2, 2.0, 2.4))]  # a 2.4 m van
    if case in ("car under a duct", "car holding a pillar's returns"):
        parts = [box_surface(rng, 20000, (0.0, 0.0, 0.1), (4.4, 1.8, 1.5))]
    if case == "car holding a pillar's returns":  # 0.1 m off its side; its sparse top stops
        # short of the ceiling's clearance (3 m), and the car's mask takes its near face
        parts.append(box_surface(rng, 8000, (2.0, 1.9, 0.0), (2.4, 2.3, 2.8)))
    if case == "two vans 0.15 m apart":
        parts.append(box_surface(rng, 30000, (0.0, 2.15, 0.1), (5.4, 4.15, 2.3)))
    if case == "van 0.15 m from a pillar":  # a mirror (its footprint 2.2 m wide), and 0.15 m off its side
        # a 0.4 m pillar floor to ceiling, its near face inside the footprint's rectangle
        parts[0] = np.concatenate([parts[0], box_surface(rng, 600, (1.0, 2.0, 1.0), (1.2, 2.2, 1.2))])
        parts.append(box_surface(rng, 8000, (2.4, 2.15, 0.0), (2.8, 2.55, 2.8)))
    if "duct" in case:  # along y across the vehicle, its bottom 0.25 m over the van's roof
        parts.append(_box_points(rng, 4000, (2.0, -1.0, 2.65 if "van" in case else 2.1),
                                 (2.4, 3.0, 2.8 if "van" in case else 2.3)))
    xyz = np.concatenate(parts)
    owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    band, above = _split_at_the_band(xyz, cap=3.0)
    bev = rasterize(xyz[band], FLAT, resolution=0.05)
    vehicles = parts if case == "two vans 0.15 m apart" else parts[:1]
    masks = []
    for k in range(len(vehicles)):
        mask = np.zeros(bev.shape, bool)  # (the one vehicle's pixels in the scene's image)
        mine = owner[band] == k
        if case == "car holding a pillar's returns":
            mine |= (owner[band] == 1) & (xyz[band][:, 1] < 1.95)
        rc = np.floor((xyz[band][mine][:, :2] - bev.origin_xy) / 0.05).astype(int)
        mask[rc[:, 1], rc[:, 0]] = True
        masks.append(InstanceMask(mask, 1.0, "test"))
    found = [i for i in lift_and_filter(xyz[band], bev, masks, FLAT, FilterConfig(), above=xyz[above], above_top=3.0)
             if i.accepted]
    assert len(found) == len(vehicles)
    rows = np.concatenate([band, above])
    for inst in found:
        mine = owner[rows[inst.indices]]
        k = int(np.bincount(mine).argmax())
        taken = rows[inst.indices[inst.indices >= len(band)]]
        assert inst.stats.roof == len(taken)
        if case.startswith("car"):
            assert len(taken) == 0  # the car does not reach the band's top: nothing above is its
            assert inst.stats.roof_height == 0.0
            continue
        assert np.all(owner[taken] == k)  # no duct, no neighbour's roof
        own_above = np.count_nonzero(owner[above] == k)
        assert len(taken) >= 0.95 * own_above, (len(taken), own_above)
        assert inst.stats.height <= 2.0  # the filter's statistics stay the band's
        assert inst.stats.roof_height == pytest.approx(2.4 if k == 0 else 2.3, abs=0.02)


def test_a_vans_upper_side_seen_over_a_lower_neighbour_comes_back_along_its_length(rng):
    """A low scanner saw a 5.5 m van at its end only (an end view 1 m deep, its mask) and, over
    the car beside it, its upper side from 1.6 m up along its whole length. Above the band
    that side runs 4.5 m past the end view's footprint, and the band's own returns of it
    (1.6–2 m, in no instance) reach the band's top there: the instance takes it back along
    the vehicle (as far as ``l_max``), and those returns, which stand on nothing, block no
    column (fails without either); a pillar standing on the floor beyond its far end still
    does (the report split: 7 675 of 16 634 missed roof returns lay past their footprints)."""
    end = box_surface(rng, 15000, (0.0, 0.0, 0.3), (1.0, 2.0, 2.4))
    side = np.c_[rng.uniform(1.0, 5.5, 8000), np.full(8000, 2.0) + rng.normal(0, 0.005, 8000),
                 rng.uniform(1.6, 2.4, 8000)]
    pillar = box_surface(rng, 6000, (5.6, 1.7, 0.0), (6.0, 2.1, 2.8))  # 0.1 m past the van's end
    xyz = np.concatenate([end, side, pillar])
    owner = np.repeat([0, 1, 2], [len(end), len(side), len(pillar)])
    band, above = _split_at_the_band(xyz, cap=3.0)
    bev = rasterize(xyz[band], FLAT, resolution=0.05)
    rc = np.floor((xyz[band][owner[band] == 0][:, :2] - bev.origin_xy) / 0.05).astype(int)
    mask = np.zeros(bev.shape, bool)
    mask[rc[:, 1], rc[:, 0]] = True
    (inst,) = [i for i in lift_and_filter(xyz[band], bev, [InstanceMask(mask, 1.0, "test")], FLAT, FilterConfig(),
                                          above=xyz[above], above_top=3.0) if i.accepted]
    assert inst.stats.view == "end" and inst.stats.width < 1.1
    rows = np.concatenate([band, above])
    taken = rows[inst.indices[inst.indices >= len(band)]]
    side_above = np.flatnonzero((owner == 1) & (xyz[:, 2] > 2.0))
    assert np.isin(side_above, taken).mean() >= 0.9
    assert not np.any(owner[taken] == 2)  # (the pillar's returns above the band stay out)


def test_tall_vans_roofs_come_back_into_their_instances_on_a_garage_level():
    """On a generated level of vans up to 2.6 m tall (ceiling 2.8 m), as the pipeline
    segments it (preprocess, the band's BEV, the filter, then the points above the band):
    the accepted instances take most of the vans' returns above 2 m (none before), and
    what they take is vehicles' (a van's, or a ghost behind its glass), not the walls',
    pillars' or ceiling's."""
    from zvec_core.preprocess import above_band
    from zvec_core.synth._scanner import BACKGROUND

    g = make_level(LevelConfig(seed=5, bays=5, families=("van",), size_scale=(0.6, 1.0), negatives=0,
                               points=700_000, surface_density=50))
    cleaned, rec = preprocess(g.cloud)
    above = above_band(g.cloud, rec)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=SegmentConfig().resolution)
    inst = [i for i in lift_and_filter(cleaned.xyz, bev, get_segmenter().segment(bev), rec.ground,
                                       FilterConfig(), above=g.cloud.xyz[above], above_top=rec.roof_top)
            if i.accepted]
    rows = np.concatenate([cleaned.index, above])
    taken = np.concatenate([rows[i.indices[i.indices >= len(cleaned)]] for i in inst])
    assert len(np.unique(taken)) == len(taken)  # each point to one instance
    assert sum(i.stats.roof for i in inst) == len(taken)
    vans_above = np.count_nonzero(g.label[above] >= 0)
    assert vans_above > 10_000
    assert np.count_nonzero(g.label[taken] >= 0) >= 0.85 * vans_above
    assert np.mean(g.label[taken] == BACKGROUND) < 0.01


def test_returns_no_mask_holds_inside_a_vehicle_join_it_and_what_stands_on_the_floor_stays_out():
    """A 4.5 m × 1.8 m car whose mask lacks groups of its own pixels — as the segmenter's
    pillar rule leaves out columns of points down its side glass: a 0.4 m patch of its roof
    deep inside its footprint and a strip along its side at the footprint's edge (both taken
    back), and, inside its footprint too, a post's pixels whose returns stand on the floor (a
    pillar's or a wall's whatever the footprint says: not). A pillar 0.15 m beside the car and
    a sign hanging 0.3 m past its end, in no mask, stay out of it. Without the rule
    (``take_inside`` off) none is taken."""
    rng = np.random.default_rng(31)
    car = box_surface(rng, 30_000, (0.0, 0.0, 0.2), (4.5, 1.8, 1.5))
    car = np.concatenate([car, _box_points(rng, 2000, [0.5, 0.1, 0.25], [4.0, 1.7, 0.3])])  # its underbody
    post = _box_points(rng, 600, [3.0, 1.1, 0.05], [3.15, 1.25, 1.2])  # standing inside its footprint
    pillar = _box_points(rng, 3000, [1.5, 1.95, 0.05], [1.95, 2.4, 2.0])  # 0.15 m beside its side
    sign = _box_points(rng, 400, [4.8, 0.6, 1.6], [4.9, 1.2, 1.9])  # hanging past its end
    xyz = np.concatenate([car, post, pillar, sign])
    bev = rasterize(xyz, FLAT, resolution=0.05)

    def pixels(lo, hi):  # (the pixels over a rectangle of the ground)
        out = np.zeros(bev.shape, bool)
        (c0, r0), (c1, r1) = (np.floor((np.asarray(v) - bev.origin_xy) / 0.05).astype(int) for v in (lo, hi))
        out[r0:r1 + 1, c0:c1 + 1] = True
        return out

    roof_patch = pixels((2.0, 0.7), (2.4, 1.1))
    side_strip = pixels((1.0, 1.7), (2.0, 1.8))
    post_px = pixels((3.0, 1.1), (3.15, 1.25))
    mask = (pixels((0.0, 0.0), (4.5, 1.8)) & bev.occupied) & ~roof_patch & ~side_strip & ~post_px
    owner = np.repeat([0, 1, 2, 3], [len(car), len(post), len(pillar), len(sign)])

    def run(take):
        found = [i for i in lift_and_filter(xyz, bev, [InstanceMask(mask, 1.0, "test")], FLAT,
                                            FilterConfig(take_inside=take, ghost_voxel=0, shell_gap=0))
                 if i.accepted]
        assert len(found) == 1
        return found[0]

    inst = run(True)
    held = np.zeros(len(xyz), bool)
    held[inst.indices] = True
    at = bev.pixel_of
    left_out = (owner == 0) & (roof_patch | side_strip).ravel()[at]
    assert np.count_nonzero((owner == 0) & side_strip.ravel()[at]) > 100
    assert held[left_out].all()  # its own, deep inside and at the edge
    assert not held[owner == 1].any()  # standing on the floor
    assert not held[owner == 2].any() and not held[owner == 3].any()  # outside its footprint
    assert inst.stats.inside == np.count_nonzero(left_out)
    assert inst.stats.n_points == len(inst.indices)
    before = run(False)
    assert before.stats.inside == 0 and len(inst.indices) == len(before.indices) + inst.stats.inside
    assert not np.isin(before.indices, np.flatnonzero(left_out)).any()


def test_a_garage_levels_vehicle_returns_the_pillar_rule_left_out_come_back_into_them():
    """On a generated level, as the pipeline segments it: the vehicles' returns in pixels the
    pillar rule flagged (points down the column of a van's side or a tall car's glass) are
    in their vehicle's instance with ``take_inside`` (the default; none without), and what
    the instances take that way is the vehicles' — their own or a ghost behind their glass —
    not a pillar's or a wall's."""
    from zvec_core.segment._classical import _pillars
    from zvec_core.synth._scanner import BACKGROUND

    g = make_level(LevelConfig(seed=4, bays=5, negatives=0, points=700_000))
    cleaned, rec = preprocess(g.cloud)
    bev = rasterize(cleaned.xyz, rec.ground, resolution=SegmentConfig().resolution)
    segmenter = get_segmenter()
    masks = segmenter.segment(bev)
    label = g.label[cleaned.index]
    flagged = _pillars(bev, bev.resolution, segmenter.config).ravel()[bev.pixel_of] & (label >= 0)
    assert flagged.sum() > 300

    def own_share(take):
        inst = [i for i in lift_and_filter(cleaned.xyz, bev, masks, rec.ground, FilterConfig(take_inside=take))
                if i.accepted]
        holder = np.full(len(label), -1)
        for k, i in enumerate(inst):
            holder[i.indices] = k
        vehicle = np.array([np.bincount(label[i.indices][label[i.indices] >= 0]).argmax() for i in inst])
        ok = (holder[flagged] >= 0) & (vehicle[np.maximum(holder[flagged], 0)] == label[flagged])
        return float(np.mean(ok)), inst

    with_rule, inst = own_share(True)
    without, before = own_share(False)
    assert without == 0.0 and with_rule >= 0.9
    added = np.setdiff1d(np.concatenate([i.indices for i in inst]), np.concatenate([i.indices for i in before]))
    assert sum(i.stats.inside for i in inst) > 300 and len(added) > 300  # (the later passes see the change too)
    assert np.mean(label[added] >= 0) >= 0.85 and np.mean(label[added] == BACKGROUND) < 0.01
