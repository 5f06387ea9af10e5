"""The instance filter's pieces one at a time: each reason of the filter at its boundary with
its exact line, the confidence ramps, the footprint of known rectangles, Eq. 2's statistics
of a known box."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.config import FilterConfig
from zvec_core.instances import (InstanceStats, _kth_largest, _ramp, _row_of_small_things, check,
                                 footprint, instance_stats, vehicle_confidence)
from zvec_core.preprocess import Plane

CFG = FilterConfig()
CAR = dict(n_points=5000, height=1.5, length=4.5, width=1.8, center_xy=(0.0, 0.0), yaw_deg=0.0,
           elevated_fraction=0.8, z_std=0.4)


def _stats(**change):
    return InstanceStats(**{**CAR, **change})


def test_defaults_are_the_documented_bounds():
    assert (CFG.n_min, CFG.h_min, CFG.h_max, CFG.l_min, CFG.l_max, CFG.w_min, CFG.w_max) == (
        300, 1.25, 2.3, 1.5, 6.5, 1.3, 2.7)
    assert (CFG.elevated_height, CFG.tau_ratio, CFG.tau_std) == (0.5, 0.3, 0.15)


REASONS = [
    (dict(n_points=299), None, "points 299 < n_min 300"),
    (dict(n_points=300), None, None),
    (dict(height=1.24), None, "height 1.24 m < h_min 1.25 m"),
    (dict(height=1.25), None, None),
    (dict(height=2.31), None, "height 2.31 m > h_max 2.3 m"),
    (dict(height=2.3), None, None),
    (dict(length=6.51, width=2.0), None, "length 6.51 m > l_max 6.5 m"),
    (dict(length=6.5, width=2.0), None, None),
    (dict(length=1.49, width=1.4), None, "length 1.49 m < l_min 1.5 m"),
    (dict(length=1.5, width=1.4), None, None),
    (dict(width=1.29), None, "width 1.29 m < w_min 1.3 m (not vehicle-shaped: a side, a wall, a row of small things)"),
    (dict(width=1.3), None, None),
    # as wide as a vehicle across: an end view from 0.9 m deep (kept), shallower rejected
    (dict(width=0.9, length=2.0), None, None),
    (dict(width=0.89, length=2.0), None,
     "width 0.89 m < w_min 1.3 m (as wide as a vehicle but 0.89 m deep, under end_view_min_depth 0.9 m: "
     "not an end view alone (end_view_alone_*): part of a vehicle or an end face only)"),
    (dict(width=0.5, length=1.5), None,
     "width 0.50 m < w_min 1.3 m (as wide as a vehicle but 0.50 m deep, under end_view_min_depth 0.9 m: "
     "not an end view alone (end_view_alone_*): part of a vehicle or an end face only)"),
    (dict(width=0.49, length=2.0), None,
     "width 0.49 m < w_min 1.3 m (not vehicle-shaped: a side, a wall, a row of small things)"),
    (dict(width=1.0, length=2.71), None,
     "width 1.00 m < w_min 1.3 m (not vehicle-shaped: a side, a wall, a row of small things)"),
    (dict(width=1.0, length=2.7), None, None),
    (dict(width=1.0, length=2.0), dict(end_view_min_depth=1.05),
     "width 1.00 m < w_min 1.3 m (as wide as a vehicle but 1.00 m deep, under end_view_min_depth 1.05 m: "
     "not an end view alone (end_view_alone_*): part of a vehicle or an end face only)"),
    (dict(width=2.71), None, "width 2.71 m > w_max 2.7 m (wider than one vehicle)"),
    (dict(width=2.7), None, None),
    (dict(length=6.0, width=1.4), dict(max_aspect=4.0), "length / width 4.3 > 4"),
    (dict(length=5.6, width=1.4), dict(max_aspect=4.0), None),
    (dict(elevated_fraction=0.29), None, "elevated fraction 0.29 < τ_ratio 0.3 (points above 0.5 m)"),
    (dict(elevated_fraction=0.3), None, None),
    (dict(z_std=0.14), None, "height spread σ_z 0.14 m < τ_std 0.15 m"),
    (dict(z_std=0.15), None, None),
]


@pytest.mark.parametrize("change,config,reason", REASONS, ids=[str(r[0]) for r in REASONS])
def test_each_reason_at_its_boundary(change, config, reason):
    assert check(_stats(**change), FilterConfig(**(config or {}))) == reason


def test_the_first_failure_is_the_reason():
    assert check(_stats(n_points=10, height=9.0, width=0.1), CFG) == "points 10 < n_min 300"
    assert check(_stats(height=9.0, width=0.1), CFG).startswith("height 9.00 m > h_max")


def test_ramps_and_confidence():
    assert [_ramp(x, 1, 2, 4, 5) for x in (0.5, 1, 1.5, 2, 3, 4, 4.5, 5, 6)] == [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0]
    assert vehicle_confidence(_stats(), CFG) == 1.0
    assert vehicle_confidence(_stats(elevated_fraction=0.3), CFG) == 0.5  # ρ / 0.6
    # an end view: across and height memberships, halved (its length is not a vehicle's)
    end = _stats(length=2.0, width=1.1).model_copy(update={"view": "end"})
    assert vehicle_confidence(end, CFG) == 0.5
    assert vehicle_confidence(end.model_copy(update={"length": 1.425}), CFG) == 0.25
    assert vehicle_confidence(end.model_copy(update={"height": 1.275}), CFG) == 0.25
    # the weakest membership: length 2.35 m is half-way up from l_min 1.5 to 3.2
    assert vehicle_confidence(_stats(length=2.35), CFG) == pytest.approx(0.5)
    assert vehicle_confidence(_stats(width=2.6), CFG) == pytest.approx(0.5)  # half-way down to w_max
    assert vehicle_confidence(_stats(height=1.275), CFG) == pytest.approx(0.5)  # h_min 1.25 → 1.3
    assert vehicle_confidence(_stats(length=6.3), CFG) == pytest.approx(0.5)  # 6.1 → l_max 6.5
    assert vehicle_confidence(_stats(height=2.3), CFG) > 0.99  # h_max itself still a vehicle
    assert vehicle_confidence(_stats(length=6.5), CFG) < 1e-6
    assert vehicle_confidence(_stats(width=1.3), CFG) == 0.0
    assert vehicle_confidence(_stats(length=4.123456, width=1.43), CFG) == round(
        vehicle_confidence(_stats(length=4.123456, width=1.43), CFG), 4)
    # rounded to 4 places: ρ = 0.5 gives 5/6
    assert vehicle_confidence(_stats(elevated_fraction=0.5), CFG) == 0.8333
    assert vehicle_confidence(end.model_copy(update={"elevated_fraction": 0.5}), CFG) == 0.4167
    # an end view's across membership falls from 2.5 m to w_max 2.7 m; h_max is still full
    assert vehicle_confidence(end.model_copy(update={"length": 2.6}), CFG) == 0.25
    assert vehicle_confidence(end.model_copy(update={"height": CFG.h_max}), CFG) == 0.5
    assert vehicle_confidence(_stats(height=CFG.h_max), CFG) == 1.0


def test_end_view_bounds():
    """Seen at one end: as wide as a vehicle (w_min–w_max across, both included) and from
    end_view_min_depth up to, not including, w_min deep (w_min deep is a full view)."""
    from zvec_core.instances import is_end_view

    assert is_end_view(_stats(length=CFG.w_min, width=1.0), CFG)
    assert is_end_view(_stats(length=CFG.w_max, width=CFG.end_view_min_depth), CFG)
    assert not is_end_view(_stats(length=2.0, width=CFG.w_min), CFG)
    assert not is_end_view(_stats(length=2.0, width=CFG.end_view_min_depth - 0.01), CFG)
    assert not is_end_view(_stats(length=CFG.w_max + 0.01, width=1.0), CFG)
    assert not is_end_view(_stats(length=CFG.w_min - 0.01, width=1.0), CFG)


@pytest.mark.parametrize("grid", [(24, 10), (46, 19)], ids=["240 points", "874 points"])
@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0, 123.0, 170.0])
def test_footprint_of_a_rotated_rectangle(angle, grid):
    g = np.stack(np.meshgrid(np.linspace(-2.25, 2.25, grid[0]), np.linspace(-0.9, 0.9, grid[1])), -1).reshape(-1, 2)
    a = np.radians(angle)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    xy = g @ rot.T + [110.0, -54.0]  # far from the origin: the centre is the rectangle's own
    length, width, centre, yaw = footprint(xy)
    # fewer than 500 points: the rectangle's own extents; from 500 the trimmed box (0.2 % of
    # a uniform grid's edge rows is within a grid step)
    tol = 1e-3 if len(xy) < 500 else 0.1
    assert length == pytest.approx(4.5, abs=tol) and width == pytest.approx(1.8, abs=tol)
    assert centre == pytest.approx((110.0, -54.0), abs=1e-3)
    assert min(abs(yaw - angle % 180), 180 - abs(yaw - angle % 180)) < 0.3 and 0 <= yaw < 180


def test_footprint_trims_stray_points_of_large_instances():
    rng = np.random.default_rng(0)
    xy = rng.uniform([-2.25, -0.9], [2.25, 0.9], (5000, 2))
    xy[:3] = [[6.0, 0.0], [-6.0, 0.0], [0.0, 3.0]]  # three ghosts far out
    length, width, _, _ = footprint(xy)
    assert length == pytest.approx(4.5, abs=0.05) and width == pytest.approx(1.8, abs=0.05)
    assert footprint(xy[3:13])[0] < 4.5  # small instances are not trimmed...
    assert footprint(np.r_[xy[3:300], xy[:1]])[0] > 8  # ...so a ghost counts
    assert footprint(np.zeros((0, 2))) == (0.0, 0.0, (0.0, 0.0), 0.0)
    assert footprint(np.array([[1.0, 2.0], [3.0, 4.0]])) == (0.0, 0.0, (2.0, 3.0), 0.0)


@pytest.mark.parametrize("n", [1, 3, 500, 1000])
def test_the_trimmed_extremes_are_the_partitions_order_statistics(n):
    # (the footprint's angle search reads them for 60 angles at once; ties on a grid)
    rng = np.random.default_rng(n)
    a = np.round(rng.normal(size=(60, n)), 1 if n > 3 else 3)
    for k in range(min(n, 5)):
        assert np.array_equal(_kth_largest(a, k), np.partition(a, n - 1 - k, axis=1)[:, n - 1 - k])
        assert np.array_equal(-_kth_largest(-a, k), np.partition(a, k, axis=1)[:, k])
    before = a.copy()
    _kth_largest(a, 2)
    assert np.array_equal(a, before)  # (the caller's array is left as it was)


def test_statistics_of_a_known_box_on_a_tilted_floor():
    rng = np.random.default_rng(1)
    n = 4000
    local = np.c_[rng.uniform(-2, 2, n), rng.uniform(-0.8, 0.8, n), rng.uniform(0.1, 1.5, n)]
    tilt = np.radians(3.0)
    normal = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    ground = Plane(normal=normal.tolist(), d=-1.0)  # n·p = -1: the floor 1 m below the origin
    # build the points on that floor: x along the slope, heights along its normal
    e1 = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])
    xyz = local[:, :1] * e1 + local[:, 1:2] * [0, 1, 0] + (local[:, 2:3] - 1.0) * normal
    s = instance_stats(xyz, ground, CFG)
    h = local[:, 2]
    assert s.n_points == n
    assert s.height == pytest.approx(np.percentile(h, 99.5), abs=1e-9)
    assert s.elevated_fraction == pytest.approx(np.mean(h > 0.5))
    assert s.z_std == pytest.approx(np.std(h), abs=1e-9)
    assert s.length == pytest.approx(4.0, abs=0.02) and s.width == pytest.approx(1.6, abs=0.02)
    empty = instance_stats(np.zeros((0, 3)), ground, CFG)
    assert (empty.n_points, empty.height, empty.elevated_fraction, empty.z_std) == (0, 0.0, 0.0, 0.0)


def test_a_row_of_small_things_and_what_is_not_one():
    rng = np.random.default_rng(2)

    def block(x0, width, n=400):
        return np.c_[rng.uniform(x0, x0 + width, n), rng.uniform(0, 2.0, n)]

    row = np.concatenate([block(0.0, 0.8), block(1.1, 0.8), block(2.2, 0.8)])  # 0.3 m apart
    assert _row_of_small_things(row, CFG) == ("3 separate things side by side, each under 1.3 m "
                                              "(motorcycles, bicycles, trolleys)")
    assert _row_of_small_things(np.concatenate([block(0.0, 0.8), block(1.1, 0.8)]), CFG) is None  # two
    close = np.concatenate([block(0.0, 0.8), block(0.9, 0.8), block(1.8, 0.8)])  # 10 cm gaps: one thing
    assert _row_of_small_things(close, CFG) is None
    wide = np.concatenate([block(0.0, 0.8), block(1.1, 1.5), block(2.9, 0.8)])  # one as wide as a car
    assert _row_of_small_things(wide, CFG) is None
    assert _row_of_small_things(row[:2], CFG) is None
    # touring motorcycles with their screens up stand 1.4–1.5 m; a thing 1.5 m tall or more,
    # seen in stripes, is a vehicle's (a city car's sides and end from a low scanner)
    assert _row_of_small_things(row, CFG, height=1.45) is not None
    assert _row_of_small_things(row, CFG, height=1.5) is None and _row_of_small_things(row, CFG, height=1.9) is None


def _profile(rng, *blocks):
    """Points along one axis: (start, end, points per metre) blocks."""
    return np.concatenate([rng.uniform(a, b, int((b - a) * d)) for a, b, d in blocks])


def test_a_car_joined_to_its_neighbours_side_is_cut_in_the_gap():
    from zvec_core.instances import _gap_beside

    rng = np.random.default_rng(3)
    # a car 1.8 m across, a 0.2 m gap with a few mirror returns, the neighbour's side 0.3 m
    u = _profile(rng, (0.0, 1.8, 2000), (1.8, 2.0, 50), (2.0, 2.3, 2000))
    found = _gap_beside(u, CFG)
    assert found is not None
    ratio, left = found
    assert 0 <= ratio <= 0.4
    assert left[u < 1.75].all() and not left[u > 2.05].any()  # the cut lies in the gap
    # the same seen from the other side
    ratio2, left2 = _gap_beside(-u, CFG)
    assert ratio2 == pytest.approx(ratio, abs=0.1) and not left2[u < 1.75].any()


def test_what_is_not_a_gap_beside():
    from zvec_core.instances import _gap_beside

    rng = np.random.default_rng(4)
    # a van whose roof was not seen: two sides with 1.6 m of nothing between (a wide valley)
    assert _gap_beside(_profile(rng, (0.0, 0.2, 3000), (1.8, 2.0, 3000)), CFG) is None
    # a gap with as many points as the sides (40 % of the lower peak or more): no gap
    assert _gap_beside(_profile(rng, (0.0, 1.8, 2000), (1.8, 2.0, 1000), (2.0, 2.3, 2000)), CFG) is None
    # a gap with under w_min on both sides
    assert _gap_beside(_profile(rng, (0.0, 1.0, 2000), (1.0, 1.2, 20), (1.2, 2.2, 2000)), CFG) is None
    assert _gap_beside(rng.uniform(0, 0.2, 500), CFG) is None  # too short to have one


@pytest.mark.parametrize("angle", [0.0, 17.0, 90.0, 141.0])
def test_a_ghost_off_a_corner_neither_tilts_nor_widens_the_footprint(angle):
    """A 2.0 m × 1.8 m view of a car (one end) and 5 ghost returns 1 m off one corner,
    0.1 % of the points: the plain minimum-area rectangle turns by tens of degrees to take
    them in, and trimmed along that tilted axis the view measured 3.3 m wide (a saloon
    rejected as two vehicles on a tune scene); the footprint's own angle search does not."""
    rng = np.random.default_rng(4)
    xy = rng.uniform([-1.0, -0.9], [1.0, 0.9], (5000, 2))
    xy[:5] = [1.7, 1.6] + rng.normal(0, 0.02, (5, 2))
    a = np.radians(angle)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    length, width, centre, yaw = footprint(xy @ rot.T + [3.0, 5.0])
    assert length == pytest.approx(2.0, abs=0.03) and width == pytest.approx(1.8, abs=0.03)
    assert centre == pytest.approx((3.0, 5.0), abs=0.02)
    assert min(abs(yaw - angle % 180), 180 - abs(yaw - angle % 180)) < 0.5


def _bins(counts):
    """A 1-D profile whose 5 cm histogram from its 0.5th percentile is exactly ``counts``:
    the first slice's points at 0 (which that percentile then is), the others' at their
    slice's centre."""
    return np.concatenate([np.full(c, 0.0 if i == 0 else 0.05 * i + 0.025) for i, c in enumerate(counts)])


def test_gap_beside_reads_the_profile_slice_by_slice():
    """Exact profiles: a car's side 1.5 m across, a valley, the neighbour's side."""
    from zvec_core.instances import _gap_beside

    body = [100] * 30
    # the cut is at the first of two equally low slices, and the slice it lies in goes to
    # the far side; the ratio is the valley's count over the lower of the nearby peaks
    u = _bins(body + [10, 10] + [100] * 4)
    ratio, left = _gap_beside(u, CFG)
    assert ratio == 0.1 and left.sum() == 3000 and not left[3000:].any()
    # the peak beyond the valley is the highest slice of the next twelve: a taller one
    # thirteen slices on does not count, nor does the slice before the valley
    ratio, _ = _gap_beside(_bins(body + [15, 60] + [50] * 11 + [200]), CFG)
    assert ratio == 0.25
    # the last slice counts too
    ratio, _ = _gap_beside(_bins(body + [20, 60, 50, 50, 80]), CFG)
    assert ratio == 0.25
    # a valley at 40 % of the lower peak still cuts; the sliver may be the near side, with
    # the highest slice of its own at the very start
    ratio, left = _gap_beside(_bins([80, 40, 40, 40, 30] + body), CFG)
    assert ratio == 30 / 80 and left.sum() == 200
    ratio, left = _gap_beside(_bins(body + [40] + [100] * 4), CFG)
    assert ratio == 0.4 and left.sum() == 3000
    # the valley may start at the third slice
    ratio, left = _gap_beside(_bins([100, 100, 10] + body), CFG)
    assert ratio == 0.1 and left.sum() == 200
    # a sparse profile: one point a slice, an empty valley
    ratio, left = _gap_beside(_bins([1] * 30 + [0, 0] + [1] * 4), CFG)
    assert ratio == 0.0 and left.sum() == 30


def test_gap_beside_takes_valleys_up_to_twelve_slices_wide():
    from zvec_core.instances import _gap_beside

    body = [100] * 30
    ratio, left = _gap_beside(_bins(body + [10] * 12 + body), CFG)  # 0.6 m: a gap
    assert ratio == 0.1 and left.sum() == 3000
    assert _gap_beside(_bins(body + [10] * 13 + body), CFG) is None  # wider: inside a vehicle
    # a wide valley with a deeper slice in its middle is still one wide valley
    assert _gap_beside(_bins(body + [20] * 7 + [5] + [20] * 6 + body), CFG) is None
    # a wide valley first does not hide a narrow one after it
    u = _bins(body + [10] * 14 + body + [10, 10] + [100] * 4)
    ratio, left = _gap_beside(u, CFG)
    assert ratio == 0.1 and left.sum() == 3000 + 140 + 3000


def _cars_side_by_side(rng, gaps, n=2000, width=1.8, length=4.5, fill=None):
    """(BEV points, car of each point, −1 in a gap) of cars side by side across y, ``gaps``
    (m) between them; ``fill``: the points in each gap (a few mirror returns)."""
    parts, car, y0 = [], [], 0.0
    for i in range(len(gaps) + 1):
        parts.append(rng.random((n, 2)) * [length, width] + [0, y0])
        car.append(np.full(n, i))
        if i < len(gaps):
            k = (fill or [0] * len(gaps))[i]
            parts.append(np.c_[rng.uniform(0, length, k), rng.uniform(y0 + width, y0 + width + gaps[i], k)])
            car.append(np.full(k, -1))
            y0 += width + gaps[i]
    return np.concatenate(parts), np.concatenate(car)


def _cars_of(parts, car):
    return sorted(tuple(int(c) for c in np.unique(car[p]) if c >= 0) for p in parts)


def test_split_wide_goes_two_levels_deep_on_either_side():
    """Four cars side by side (0.3 m apart): two levels of cuts, wherever the first fell."""
    from zvec_core.instances import _split_wide

    rng = np.random.default_rng(8)
    # the first gap empty, the others with a few returns: the first cut takes one car off,
    # the rest is cut once more and its last two cars stay together
    xy, car = _cars_side_by_side(rng, [0.3, 0.3, 0.3], fill=[0, 40, 40])
    assert _cars_of(_split_wide(xy, np.arange(len(xy)), CFG), car) == [(0,), (1,), (2, 3)]
    # the last gap empty: the first cut takes the last car off, the other three are cut again
    xy, car = _cars_side_by_side(rng, [0.3, 0.3, 0.3], fill=[40, 40, 0])
    parts = _split_wide(xy, np.arange(len(xy)), CFG)
    assert len(parts) == 3 and (3,) in _cars_of(parts, car)
    assert _cars_of(_split_wide(xy, np.arange(len(xy)), CFG, depth=1), car) == [(0, 1, 2), (3,)]
    assert len(_split_wide(xy, np.arange(len(xy)), CFG, depth=0)) == 1


def test_split_wide_needs_twice_the_minimum_points():
    from zvec_core.instances import _split_wide

    rng = np.random.default_rng(9)
    xy, _ = _cars_side_by_side(rng, [0.3], n=300)  # 600 = 2 × n_min: cut
    assert len(_split_wide(xy, np.arange(len(xy)), CFG)) == 2
    assert len(_split_wide(xy[:599], np.arange(599), CFG)) == 1


@pytest.mark.parametrize("angle", [0.0, 30.0, 120.0])
def test_split_wide_cuts_where_the_gap_is_at_any_heading(angle):
    """Two cars side by side 0.3 m apart, and two end to end 0.5 m apart (longer than
    l_max, not wider than w_max: the cut along the length), turned to any heading: each
    piece is one car."""
    from zvec_core.instances import _split_wide

    rng = np.random.default_rng(10)
    a = np.radians(angle)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    side, _ = _cars_side_by_side(rng, [0.3])
    car_a = rng.random((3000, 2)) * [4.5, 1.8]
    ends = np.r_[car_a, car_a[:2500] + [5.0, 0.0]]
    for xy, first in ((side, 2000), (ends, 3000)):
        which = np.arange(len(xy)) < first
        moved = xy @ rot.T + [120.0, -40.0]
        parts = _split_wide(moved, np.arange(len(xy)), CFG)
        assert len(parts) == 2
        assert sorted(tuple(np.unique(which[p])) for p in parts) == [(False,), (True,)]


def test_split_wide_leaves_a_wide_blob_without_a_gap_whole():
    """Wider than w_max but no gap across it anywhere (a bus-wide heap, a trailer): one piece."""
    from zvec_core.instances import _split_wide

    blob = np.random.default_rng(11).random((5000, 2)) * [4.5, 3.0]
    parts = _split_wide(blob, np.arange(len(blob)), CFG)
    assert len(parts) == 1 and len(parts[0]) == 5000


def test_split_wide_parts_the_ends_of_two_vehicles_seen_side_by_side(rng):
    """Two long vans nose out in neighbouring bays, seen from the aisle: their visible ends
    (2.0 m across, 1.2 m deep) come as one piece 4.3 m long and 1.2 m deep — no wider than
    one vehicle, so only an empty gap parts it (a gap with a few returns, which a wider piece
    would still be cut at, is not enough), and one vehicle seen from its side never is."""
    from zvec_core.instances import _split_wide

    xy, car = _cars_side_by_side(rng, [0.3], n=2000, width=2.0, length=1.2)
    assert _cars_of(_split_wide(xy, np.arange(len(xy)), CFG), car) == [(0,), (1,)]
    xy, car = _cars_side_by_side(rng, [0.3], n=2000, width=2.0, length=1.2, fill=[80])
    assert _cars_of(_split_wide(xy, np.arange(len(xy)), CFG), car) == [(0, 1)]
    # two vans' ends 2.2 m deep (seen from the aisle at their noses and their first metres
    # of roof): parted too (they were not while the deepest pair parted was 2.0 m)
    xy, car = _cars_side_by_side(rng, [0.3], n=3000, width=2.0, length=2.2)
    assert _cars_of(_split_wide(xy, np.arange(len(xy)), CFG), car) == [(0,), (1,)]
    assert _cars_of(_split_wide(xy, np.arange(len(xy)), FilterConfig(end_pair_max_depth=2.0)), car) == [(0, 1)]
    # one car's side (4.6 m) and half its roof (1.7 m), thinner where the windows are
    side = rng.random((6000, 2)) * [4.6, 1.7]
    keep = (np.abs(side[:, 0] - 2.3) > 0.8) | (rng.random(6000) < 0.3)
    assert len(_split_wide(side[keep], np.arange(int(keep.sum())), CFG)) == 1


def _box_points(rng, x0, x1, y0, y1, n, z=(0.3, 1.5)):
    return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(*z, n)])


def test_join_ends_joins_a_vehicle_seen_at_both_ends_and_nothing_else(rng):
    """A middle-row vehicle seen from both aisles is two pieces with its unseen middle
    between them, each passing the filter on its own (two false vehicles). They are joined;
    two neighbours' ends side by side (across the row) are not, nor two ends with a wall
    between them."""
    from zvec_core.bev import leveling_rotation
    from zvec_core.instances import _join_ends

    clouds, kind = [], []
    for y in (0.0, 12.0, 24.0):  # three rows of whole cars (4.5 m along y) every 2.2 m
        for x in (0.0, 2.2, 8.8, 11.0):
            clouds.append(_box_points(rng, x, x + 1.8, y, y + 4.5, 4000))
            kind.append("whole")
    # row 1, bay at x 4.4: one car, both ends seen, 1.5 m unseen between them
    clouds += [_box_points(rng, 4.4, 6.2, 0.0, 1.4, 1500), _box_points(rng, 4.4, 6.2, 2.9, 4.5, 1500)]
    kind += ["near", "far"]
    # row 2: the near ends of the cars in bays 4.4 and 6.6, side by side, 0.4 m apart
    clouds += [_box_points(rng, 4.4, 6.2, 12.0, 13.4, 1500), _box_points(rng, 6.6, 8.4, 12.0, 13.4, 1500)]
    kind += ["end a", "end b"]
    # row 3: two ends with a low wall between them (points at body height, 0.3–1.0 m)
    clouds += [_box_points(rng, 4.4, 6.2, 24.0, 25.4, 1500), _box_points(rng, 4.4, 6.2, 26.9, 28.5, 1500),
               _box_points(rng, 4.0, 6.6, 26.1, 26.3, 600, z=(0.3, 1.0))]
    kind += ["wall a", "wall b", "wall"]
    xyz = np.concatenate(clouds)
    owner = np.repeat(np.arange(len(clouds)), [len(c) for c in clouds])
    items = [(np.flatnonzero(owner == k), 1.0) for k in range(len(clouds)) if kind[k] != "wall"]
    ground = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)
    rot = leveling_rotation(ground.normal)[:2].T
    items = [(idx, s, instance_stats(xyz[idx], ground, CFG)) for idx, s in items]
    out = _join_ends(xyz, items, ground, rot, CFG)
    groups = sorted(tuple(sorted({kind[k] for k in owner[idx]})) for idx, _, _ in out)
    assert ("far", "near") in groups
    assert ("end a",) in groups and ("end b",) in groups
    assert ("wall a",) in groups and ("wall b",) in groups
    assert len(out) == len(items) - 1


def test_join_ends_takes_the_row_from_farther_vehicles_and_joins_pieces_spanning_2_5_m(rng):
    """A low scanner saw no vehicle whole near this ring: its row's axis comes from the rows
    15–22 m away. Two pieces spanning 2.9 m of it (its seen end and the stretch of its sides
    behind) are joined (they were not: no whole vehicle within 10 m, and under 3 m); two
    pieces spanning 2.3 m are not, nor two neighbours' ends side by side across the row."""
    from zvec_core.bev import leveling_rotation
    from zvec_core.instances import _join_ends

    clouds, kind = [], []
    for y in (18.0, 26.0):  # whole cars (4.5 m along y) in two rows far off
        for x in (0.0, 2.2, 4.4):
            clouds.append(_box_points(rng, x, x + 1.8, y, y + 4.5, 4000))
            kind.append("whole")
    clouds += [_box_points(rng, 0.0, 1.8, 0.0, 1.4, 1500), _box_points(rng, 0.0, 1.8, 1.5, 2.9, 800)]
    kind += ["ring end", "ring sides"]
    clouds += [_box_points(rng, 4.4, 6.2, 0.0, 1.1, 1500), _box_points(rng, 4.4, 6.2, 1.2, 2.3, 800)]
    kind += ["short a", "short b"]
    clouds += [_box_points(rng, 8.8, 10.6, 0.0, 1.4, 1500), _box_points(rng, 11.0, 12.8, 0.0, 1.4, 1500)]
    kind += ["end a", "end b"]
    xyz = np.concatenate(clouds)
    owner = np.repeat(np.arange(len(clouds)), [len(c) for c in clouds])
    ground = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)
    rot = leveling_rotation(ground.normal)[:2].T
    items = [(np.flatnonzero(owner == k), 1.0) for k in range(len(clouds))]
    items = [(idx, sc, instance_stats(xyz[idx], ground, CFG)) for idx, sc in items]
    out = _join_ends(xyz, items, ground, rot, CFG)
    groups = sorted(tuple(sorted({kind[k] for k in owner[idx]})) for idx, _, _ in out)
    assert ("ring end", "ring sides") in groups
    for alone in ("short a", "short b", "end a", "end b"):
        assert (alone,) in groups
    assert len(out) == len(items) - 1


def test_part_across_row_parts_two_neighbours_where_their_lower_bodies_leave_a_gap(rng):
    """A car and half its neighbour, seen at their ends from a low scanner, are one piece
    2.9 m across (no size bound refuses it): across the row their lower bodies leave the
    0.3 m gap between them empty, and it is parted there. One car whose bumper runs across
    is not; nor is anything where no row is known."""
    from zvec_core.bev import leveling_rotation
    from zvec_core.instances import _part_across_row

    ground = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)
    rot = leveling_rotation(ground.normal)[:2].T
    row = [_box_points(rng, x, x + 1.8, 20.0, 24.5, 4000) for x in (0.0, 2.2, 4.4)]  # whole cars, along y

    def end(x0, x1, n=1500):  # an end seen from the aisle: bumper, lights and the roof's edge
        return np.concatenate([_box_points(rng, x0, x1, 0.0, 0.3, n, z=(0.3, 0.85)),
                               _box_points(rng, x0, x1, 0.2, 1.2, n, z=(0.9, 1.45))])

    mirrors = _box_points(rng, 1.8, 2.1, 0.6, 0.8, 60, z=(0.95, 1.1))  # bridging the gap, above the body
    pair = np.concatenate([end(0.0, 1.8), end(2.1, 3.0, 800), mirrors])
    car = end(6.0, 7.8)
    clouds = row + [pair, car]
    xyz = np.concatenate(clouds)
    owner = np.repeat(np.arange(len(clouds)), [len(c) for c in clouds])
    items = [(np.flatnonzero(owner == k), 1.0) for k in range(len(clouds))]
    items = [(idx, sc, instance_stats(xyz[idx], ground, CFG)) for idx, sc in items]
    out = _part_across_row(xyz, items, ground, rot, CFG)
    assert len(out) == len(items) + 1
    pieces = [idx for idx, _, _ in out if (owner[idx] == 3).all()]
    assert len(pieces) == 2
    first = np.flatnonzero((owner == 3) & (xyz[:, 0] < 1.8))
    second = np.flatnonzero((owner == 3) & (xyz[:, 0] > 2.1))
    assert sorted(len(np.intersect1d(p, first)) for p in pieces) == [0, len(first)]  # cut in the gap
    assert sorted(len(np.intersect1d(p, second)) for p in pieces) == [0, len(second)]
    assert any(len(idx) == len(car) and (owner[idx] == 4).all() for idx, _, _ in out)  # the car: whole
    # no whole vehicle anywhere: no row to part across
    alone = [(idx, sc, stt) for idx, sc, stt in items if (owner[idx] >= 3).all()]
    assert len(_part_across_row(xyz, alone, ground, rot, CFG)) == len(alone)


def test_a_shallow_end_view_is_a_vehicle_only_when_it_stands_alone(rng):
    """A vehicle whose end alone the aisle saw (0.6 m deep; a low scanner, its neighbours
    hiding its sides) is an end view; the same piece with another piece 1 m behind it is
    part of a vehicle found there; too shallow, or wider across than any vehicle's end
    face, it is not one. Neighbours beside it (across) do not count."""
    from zvec_core.bev import leveling_rotation
    from zvec_core.instances import _alone_end_view

    clouds = [
        _box_points(rng, 0.0, 1.8, 0.0, 0.6, 1500),  # the lone end face, neighbours beside it
        _box_points(rng, -2.3, -0.5, 0.0, 4.5, 4000), _box_points(rng, 2.3, 4.1, 0.0, 4.5, 4000),
        _box_points(rng, 10.0, 11.8, 0.0, 0.6, 1500),  # an end face with the rest 1 m behind
        _box_points(rng, 10.0, 11.8, 1.6, 4.0, 3000),
        _box_points(rng, 20.0, 21.8, 0.0, 0.4, 1500),  # too shallow
        _box_points(rng, 30.0, 32.5, 0.0, 0.6, 1500),  # 2.5 m across: no vehicle's end face
    ]
    xyz = np.concatenate(clouds)
    owner = np.repeat(np.arange(len(clouds)), [len(c) for c in clouds])
    ground = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)
    rot = leveling_rotation(ground.normal)[:2].T
    items = [(np.flatnonzero(owner == k), 1.0, instance_stats(xyz[owner == k], ground, CFG))
             for k in range(len(clouds))]
    alone = [_alone_end_view(xyz, rot, items, k, CFG) for k in range(len(items))]
    assert alone == [True, False, False, False, False, False, False]
    lone = items[0][2]
    assert "end_view_min_depth" in check(lone, CFG)  # shallower than an end view on its own
    lone.view = "end"
    assert check(lone, CFG) is None


def test_a_sparse_piece_across_two_denser_vehicles_is_refused_and_a_true_neighbour_is_not(rng):
    """Parked vehicles do not overlap: a sparse piece (the far ends of two neighbours seen
    from the aisle) lying over a third of its footprint inside the two denser vehicles'
    is refused, saying so. A vehicle as dense as an oversized instance beside it (one that
    took two) is kept however much they overlap, and so is a sparse piece that hardly
    overlaps anything."""
    from zvec_core.instances import Instance, _refuse_overlapping

    ground = Plane(normal=(0.0, 0.0, 1.0), d=0.0, inliers=0, rmse=0.0)

    def inst(k, pts):
        st = instance_stats(pts, ground, CFG)
        return Instance(k, np.arange(len(pts)), 1.0, st, True, None)

    a = inst(0, _box_points(rng, 0.0, 1.8, 0.0, 3.0, 6000))
    b = inst(1, _box_points(rng, 2.1, 3.9, 0.0, 3.0, 6000))
    # a tilted sparse piece over both cars' far ends and beyond them
    t = rng.uniform(0, 1, (600, 2))
    u, v = t[:, 0] * 3.3 - 1.65, t[:, 1] * 1.4 - 0.7
    ang = np.radians(25.0)
    far = np.c_[1.95 + u * np.cos(ang) - v * np.sin(ang), 2.7 + u * np.sin(ang) + v * np.cos(ang),
                rng.uniform(0.3, 1.5, 600)]
    piece = inst(2, far)
    lone = inst(3, _box_points(rng, 10.0, 11.8, 0.0, 3.0, 400))  # sparse, overlapping nothing
    _refuse_overlapping([a, b, piece, lone])
    assert a.accepted and b.accepted and lone.accepted
    assert not piece.accepted and "footprint inside instance(s) 0, 1" in piece.reason, piece.reason

    two = inst(0, _box_points(rng, 0.0, 4.0, 0.0, 4.5, 20000))  # an instance that took two
    true = inst(1, _box_points(rng, 2.2, 4.0, 0.5, 4.5, 6000))  # a car as dense, inside it
    _refuse_overlapping([two, true])
    assert two.accepted and true.accepted
