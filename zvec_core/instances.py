"""Instances: BEV masks lifted to points, and the geometric filter of paper Eq. 2.

A mask lifts to the points of its pixels through the BEV inverse map. Each instance is
then tested (paper Eq. 2):

    n ≥ n_min  ∧  h_min ≤ H ≤ h_max  ∧  L ≤ l_max  ∧  ρ ≥ τ_ratio  ∧  σ_z ≥ τ_std

with H the instance's top height above ground (99.5th percentile, robust to a stray
return), L its footprint length (minimum-area rectangle of its points on the ground), ρ
the share of its points above ``elevated_height`` and σ_z the standard deviation of its
heights. We add L ≥ l_min: a pillar cut by the 2 m band is as tall as a van, dense and
vertical, and only its footprint gives it away; and w_min ≤ W ≤ w_max with L / W ≤
max_aspect: one side of a car, a stretch of wall and a row of motorcycles are narrower than
any car, two cars side by side wider than any van. A rejected instance keeps the first
criterion it failed as a readable reason, for the manifest.

Every instance also gets a ``confidence`` in [0, 1]: how well its footprint and height fit
a vehicle (:func:`vehicle_confidence`).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from .bev import BODY_BAND, BEVImage, gather_csr, leveling_rotation
from .complete._clean import observed_spacing, off_surface
from .config import FilterConfig, worker_threads
from .preprocess import Plane, column_max, column_min, voxel_keys
from .segment import InstanceMask


class InstanceStats(BaseModel):
    n_points: int
    height: float  # H, m
    length: float  # L, m
    width: float  # m
    center_xy: tuple[float, float]  # levelled frame, m
    yaw_deg: float  # footprint rectangle long-axis angle in the levelled frame
    elevated_fraction: float  # ρ
    z_std: float  # σ_z, m
    # "end": seen at one end only (footprint length is across the vehicle, width its depth
    # seen; :func:`is_end_view`); "full" otherwise
    view: str = "full"
    # points of lower things beside the vehicle taken out of it (:func:`_detach_lower_things`)
    detached: int = 0
    # returns off the vehicle's surface (ghosts) given back to the background after the
    # filter accepted it (:func:`_off_surface_returns`)
    off_surface: int = 0
    # points above the height band taken in as the vehicle's roof (:func:`_take_roofs`), and
    # its top above the ground (m, 99.5th percentile; 0 without): the statistics above are the
    # band's, which the filter judged — a 2.4 m van's ``height`` reads the band's 2 m
    roof: int = 0
    roof_height: float = 0.0
    # returns of the band inside its footprint that no mask held, taken in
    # (:func:`_take_returns_inside`): the pillar rule's columns on its own sides and glass
    inside: int = 0


@dataclass
class Instance:
    id: int
    indices: np.ndarray  # into the segmented cloud
    score: float
    stats: InstanceStats
    accepted: bool
    reason: str | None
    confidence: float = 0.0


def _ramp(x: float, a: float, b: float, c: float, d: float) -> float:
    """Trapezoid membership: 0 below a, rising to 1 at b, 1 up to c, 0 again at d."""
    if x <= a or x >= d:
        return 0.0
    if x < b:
        return (x - a) / (b - a)
    if x > c:
        return (d - x) / (d - c)
    return 1.0


def vehicle_confidence(stats: InstanceStats, config: FilterConfig) -> float:
    """How well an instance fits a vehicle, in [0, 1]: the weakest of its length, width and
    height memberships (full within the sizes of real cars, vans and pickups — 3.4–6.0 m
    long, 1.6–2.5 m wide with mirrors, 1.3–2 m tall in the band — falling to 0 at the
    filter's bounds), times its elevated share (a car's points are mostly above 0.5 m). A
    vehicle seen at one end only: its across and height memberships, halved."""
    c = config
    if stats.view == "end":  # how well its end fits one: across and height, halved (one end)
        size = min(_ramp(stats.length, c.w_min, 1.55, 2.5, c.w_max + 1e-9),
                   _ramp(stats.height, c.h_min, 1.3, c.h_max, c.h_max + 1e-9)) * 0.5
        return round(size * min(1.0, stats.elevated_fraction / 0.6), 4)
    size = min(_ramp(stats.length, c.l_min, 3.2, 6.1, c.l_max + 1e-9),
               _ramp(stats.width, c.w_min, 1.55, 2.5, c.w_max + 1e-9),
               _ramp(stats.height, c.h_min, 1.3, c.h_max, c.h_max + 1e-9))
    return round(size * min(1.0, stats.elevated_fraction / 0.6), 4)


def footprint(xy: np.ndarray) -> tuple[float, float, tuple[float, float], float]:
    """Oriented footprint of 2-D points: (length, width, centre, long-axis angle °).

    The minimum-area rectangle, except that from 500 points on the stray 0.2 % at either
    end of each axis (ghost returns behind glass, noise) neither sets the extents nor the
    orientation: the angle is the one whose trimmed box is smallest, searched in 3° steps
    from the rectangle's angle and refined in 0.25° steps (a ghost 1 m off a car's corner
    tilts the plain rectangle by tens of degrees and makes a 2 m × 1.8 m view 3.3 m wide).
    """
    if len(xy) < 3:
        c = xy.mean(axis=0) if len(xy) else np.zeros(2)
        return 0.0, 0.0, (float(c[0]), float(c[1])), 0.0
    centre = xy.mean(axis=0)
    (cx, cy), (w, h), angle = cv2.minAreaRect((xy - centre).astype(np.float32))
    if len(xy) < 500:
        if w < h:
            w, h, angle = h, w, angle + 90.0
        return float(w), float(h), (float(cx + centre[0]), float(cy + centre[1])), float(angle % 180.0)
    q = xy - centre
    if len(q) > 1000:  # the sample chooses the angle only; extents come from every point
        q = q.take(np.random.default_rng(0).choice(len(q), 1000, replace=False), axis=0)
    lo_k, hi_k = int(0.002 * (len(q) - 1)), int(np.ceil(0.998 * (len(q) - 1)))

    def trimmed(angles: np.ndarray) -> np.ndarray:
        """(A, 2) trimmed extents along and across each angle (order statistics)."""
        a = np.radians(angles)[:, None]
        c, s = np.cos(a), np.sin(a)
        uv = np.concatenate([q[None, :, 0] * c + q[None, :, 1] * s, -q[None, :, 0] * s + q[None, :, 1] * c])
        ext = _kth_largest(uv, len(q) - 1 - hi_k) + _kth_largest(-uv, lo_k)
        return np.stack([ext[: len(angles)], ext[len(angles):]], 1)

    coarse = angle + np.arange(0.0, 90.0, 3.0)
    ext = trimmed(coarse)
    best = coarse[int(np.argmin(ext.prod(axis=1)))]
    fine = best + np.arange(-1.5, 1.5 + 1e-9, 0.25)
    ext = trimmed(fine)
    k = int(np.argmin(ext.prod(axis=1)))
    angle = float(fine[k])
    # the trimmed box's centre, from all the points (the sample decides only the angle)
    a = np.radians(angle)
    axes = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    u = (xy - centre) @ axes.T
    lo, hi = np.percentile(u, [0.2, 99.8], axis=0)
    w, h = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    c = centre + ((lo + hi) / 2) @ axes
    if w < h:
        w, h, angle = h, w, angle + 90.0
    return float(w), float(h), (float(c[0]), float(c[1])), float(angle % 180.0)


def _kth_largest(a: np.ndarray, k: int) -> np.ndarray:
    """Each row's (k+1)-th largest value (``np.partition(a, n - 1 - k, axis=1)[:, n - 1 - k]``):
    for the few extremes :func:`footprint` trims (k ≤ 2), k + 1 maxima with the one found
    masked out each time — a tenth of a partition's time on (60, 1000) here; ties count
    each copy, as the partition does."""
    if k > 2:
        return np.partition(a, a.shape[1] - 1 - k, axis=1)[:, a.shape[1] - 1 - k]
    a = a.copy() if k else a
    rows = np.arange(len(a))
    for _ in range(k):
        a[rows, np.argmax(a, axis=1)] = -np.inf
    return a.max(axis=1)


def instance_stats(xyz: np.ndarray, ground: Plane, config: FilterConfig,
                   fp: tuple | None = None) -> InstanceStats:
    """Eq. 2's quantities for one instance's points (local frame); ``fp``: their
    :func:`footprint` in the levelled frame when already known."""
    h = ground.height(xyz)
    length, width, centre, yaw = fp if fp is not None else footprint(xyz @ leveling_rotation(ground.normal)[:2].T)
    n = len(xyz)
    return InstanceStats(
        n_points=n,
        height=float(np.percentile(h, 99.5)) if n else 0.0,
        length=length, width=width, center_xy=centre, yaw_deg=yaw,
        elevated_fraction=float(np.mean(h > config.elevated_height)) if n else 0.0,
        z_std=float(np.std(h)) if n else 0.0,
    )


def is_end_view(stats: InstanceStats, config: FilterConfig) -> bool:
    """A vehicle seen at one end only: its footprint as wide as a vehicle across (``length``
    within ``w_min``–``w_max``) and between ``end_view_min_depth`` and ``w_min`` deep. The
    scanner in the aisle sees the end of a vehicle whose roof it cannot see and whose sides
    its neighbours hide (on the tune split and its tight variant, 13 of 309 vehicles were
    only this; of the 13 such instances, the 9 deeper than 0.9 m were a vehicle's visible
    part, the 4 shallower ones parts of a vehicle found in another piece)."""
    c = config
    return (c.end_view_min_depth <= stats.width < c.w_min
            and c.w_min <= stats.length <= c.w_max)


# the widest end face alone: a vehicle's body without its mirrors is at most about 2.1 m
# wide (Ford Transit 2.06 m, Mercedes Sprinter 2.02 m); the shallow pieces 2.4 m across on
# the development sets were parts of a vehicle seen along its side
_END_FACE_MAX_ACROSS = 2.2
# the least share of its footprint's 10 cm cells an end view alone occupies: 0.54–0.92 for
# the vehicles it found on the development sets (``_alone_end_view``), 0.49 for the part
# of a van it also took, about a quarter for a corner of two walls
_END_FACE_MIN_FILL = 0.5
_FILL_CELL = 0.1


# the least share of an end view's width (its footprint's length) its returns above h_min span
# (5th–95th percentile): a vehicle's end has its roof edge or rear window across it. On tune's
# scenes with five other seeds (two per family) the end views that were vehicles read
# 0.52–0.85; the two accepted end views with no vehicle in them (a motorcycle against a wall,
# the wall's 2 m edge behind its nose the only returns that high) 0.04
_END_TOP_SPAN = 0.25


def _end_without_a_top(p: np.ndarray, ground: Plane, rot: np.ndarray, stats: InstanceStats,
                       config: FilterConfig) -> str | None:
    """Why an end view ``p`` (stats ``stats``) is no vehicle's end — its returns above
    ``h_min`` span less than ``_END_TOP_SPAN`` of its width — or None."""
    if stats.view != "end":
        return None
    tall = ground.height(p) >= config.h_min
    centre, axes = _frame(stats)
    across = ((p[tall] @ rot - centre) @ axes[0]) if tall.any() else np.zeros(1)
    span = float(np.ptp(np.percentile(across, [5, 95]))) / max(stats.length, 1e-9)
    if span >= _END_TOP_SPAN:
        return None
    return (f"end view whose returns above h_min {config.h_min:g} m span {span:.2f} of its width "
            f"(< {_END_TOP_SPAN:g}): no vehicle's roof edge across it, the top of something else")


def _diagonal(stats: InstanceStats) -> float:
    return float(np.hypot(stats.length, stats.width))


def _frame(stats: InstanceStats) -> tuple[np.ndarray, np.ndarray]:
    """(centre, axes) of an instance's footprint rectangle: rows of ``axes`` along its
    length and across it (levelled frame)."""
    a = np.radians(stats.yaw_deg)
    return np.asarray(stats.center_xy), np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])


def _alone_end_view(xyz: np.ndarray, rot: np.ndarray, items: list, k: int, config: FilterConfig) -> bool:
    """Whether piece ``k`` of ``items`` ((indices, score, stats)) is a vehicle seen at one
    end only that is shallower than ``end_view_min_depth`` but stands alone: as wide as a
    vehicle across, at least ``end_view_alone_min_depth`` deep, and no other piece's returns
    within ``end_view_alone_gap`` in front of or behind it (across its middle half). A
    piece of a vehicle found in another piece has that piece right behind it; the end that
    alone the aisle saw of a vehicle (a low scanner, neighbours hiding its sides) has
    nothing there. On the development sets (``benchmarks.segdiag`` on the tune seeds with the
    tight gaps, the four-row layout and a low scanner, and their pairs), accepting every end
    view from 0.5 m deep found 6 vehicles more and 5 parts of vehicles found elsewhere;
    asking that it stand alone within 1.5 m and be at most ``_END_FACE_MAX_ACROSS`` across,
    5 vehicles more and 1 part (a van's, 0.7 m deep, low scanner); and that it fill half its
    footprint (``_END_FACE_MIN_FILL``), the same 5 and no part; tune, ``--tight`` and
    ``--four-rows`` unchanged."""
    c = config
    idx, _, stats = items[k]
    if not (c.end_view_alone_min_depth <= stats.width < c.end_view_min_depth
            and c.w_min <= stats.length <= _END_FACE_MAX_ACROSS):
        return False
    centre, (across, depth) = _frame(stats)
    reach = stats.width / 2 + c.end_view_alone_gap
    for j, (other, _, near_stats) in enumerate(items):
        if j == k or (np.hypot(*(np.asarray(near_stats.center_xy) - centre))
                      > (_diagonal(near_stats) + _diagonal(stats)) / 2 + reach):
            continue  # (its footprint is out of reach)
        q = xyz.take(other, axis=0) @ rot - centre
        near = (np.abs(q @ across) < stats.length / 4) & (np.abs(q @ depth) < reach)
        if np.count_nonzero(near) >= 20:
            return False
    # and it fills its footprint (the end face with the bonnet or boot lid behind it, seen
    # from above): two stretches of wall meeting at a corner, left by the wall pass, are two
    # lines in theirs
    q = xyz.take(idx, axis=0) @ rot - centre
    cells = np.unique(np.floor(np.c_[q @ across, q @ depth] / _FILL_CELL).astype(np.int64), axis=0)
    return len(cells) * _FILL_CELL ** 2 >= _END_FACE_MIN_FILL * stats.length * stats.width


def check(stats: InstanceStats, config: FilterConfig) -> str | None:
    """None if the instance passes Eq. 2 (+ l_min and our width and shape bounds), else why
    not (first failure). A vehicle seen at one end only (:func:`is_end_view`) passes."""
    c = config
    if stats.n_points < c.n_min:
        return f"points {stats.n_points} < n_min {c.n_min}"
    if stats.height < c.h_min:
        return f"height {stats.height:.2f} m < h_min {c.h_min:g} m"
    if stats.height > c.h_max:
        return f"height {stats.height:.2f} m > h_max {c.h_max:g} m"
    if stats.length > c.l_max:
        return f"length {stats.length:.2f} m > l_max {c.l_max:g} m"
    if stats.length < c.l_min:
        return f"length {stats.length:.2f} m < l_min {c.l_min:g} m"
    if stats.width < c.w_min and stats.view != "end" and not is_end_view(stats, c):
        if stats.width >= 0.5 and c.w_min <= stats.length <= c.w_max:  # as wide as a car, shallow
            return (f"width {stats.width:.2f} m < w_min {c.w_min:g} m (as wide as a vehicle but "
                    f"{stats.width:.2f} m deep, under end_view_min_depth {c.end_view_min_depth:g} m: "
                    "not an end view alone (end_view_alone_*): part of a vehicle or an end face only)")
        return f"width {stats.width:.2f} m < w_min {c.w_min:g} m (not vehicle-shaped: a side, a wall, a row of small things)"
    if stats.width > c.w_max:
        return f"width {stats.width:.2f} m > w_max {c.w_max:g} m (wider than one vehicle)"
    if stats.length > c.max_aspect * stats.width:
        return f"length / width {stats.length / max(stats.width, 1e-9):.1f} > {c.max_aspect:g}"
    if stats.elevated_fraction < c.tau_ratio:
        return (f"elevated fraction {stats.elevated_fraction:.2f} < τ_ratio {c.tau_ratio:g} "
                f"(points above {c.elevated_height:g} m)")
    if stats.z_std < c.tau_std:
        return f"height spread σ_z {stats.z_std:.2f} m < τ_std {c.tau_std:g} m"
    return None


def lift_and_filter(xyz: np.ndarray, bev: BEVImage, masks: list[InstanceMask], ground: Plane,
                    config: FilterConfig | None = None, above: np.ndarray | None = None,
                    above_top: float | None = None) -> list[Instance]:
    """Lift every mask to its points and apply the filter; ids follow the order of
    decreasing point count (largest first), accepted and rejected alike.

    ``xyz`` is the rasterised cloud (the height band). With ``above`` — (M, 3) points above
    the band and below the ceiling (:func:`.preprocess.above_band`) — each accepted vehicle
    taller than the band also takes its roof from them (:func:`_take_roofs`); an instance's
    index ``len(xyz) + j`` is then ``above[j]``. ``above_top``: the height above the ground
    they go up to (``PreprocessRecord.roof_top``; their highest when not given)."""
    config = config or FilterConfig()
    given = [(m.mask, m.score) for m in masks]  # (lifted to their points in the threads below)
    # one instance too wide or too long for a vehicle is tried as two, at the emptiest gap
    # (two neighbours joined through their mirrors, nose to nose across a wheel stop)
    rot = leveling_rotation(ground.normal)[:2].T
    parts3d: dict = {}  # (each piece's 3D parts, labelled once: _parts_3d)

    def parts(lift):
        mask, score = lift
        idx = bev.points_of(mask)
        p = xyz.take(idx, axis=0)  # (a gather: 3 × fancy indexing's speed on (N, 3) here)
        xy = p @ rot
        fp = footprint(xy)  # (the split's and, when it stays whole, the instance's)
        whole = instance_stats(p, ground, config, fp)  # (its stats when it stays whole)
        if config.detach_voxel > 0 and _may_split(fp, config):
            # a motorcycle or a trolley the BEV joined to a vehicle tilts the mask's rectangle,
            # and the split then cuts the vehicle across (a van seen as an L, a motorcycle 1 m
            # off its side: two pieces, one of them half motorcycle): such lower things go
            # first, when what is left passes the filter
            # (never a part as tall as a vehicle: the end of a car beside a van's is a vehicle)
            trimmed = _detach_lower_things(xyz, idx, ground, rot, whole, config, below=config.h_min,
                                           cache=parts3d)
            if trimmed is not None:
                idx, whole = trimmed
                xy = xyz.take(idx, axis=0) @ rot
                fp = footprint(xy)
        return [(part, score, whole if part is idx else instance_stats(xyz.take(part, axis=0), ground, config))
                for part in _split_wide(xy, idx, config, fp=fp)]

    split = [t for each in _in_threads(parts, given) for t in each]  # each mask on its own
    if config.row_gap > 0:
        split = _part_across_row(xyz, split, ground, rot, config)
    if config.join_max_gap > 0:
        split = _join_ends(xyz, split, ground, rot, config, bev)
    split = _join_halves(xyz, split, ground, config)
    split.sort(key=lambda t: -len(t[0]))

    def instance(k: int) -> Instance:  # (reads the other pieces, changes only its own)
        idx, score, stats = split[k]
        if is_end_view(stats, config) or _alone_end_view(xyz, rot, split, k, config):
            stats.view = "end"
        p = xyz.take(idx, axis=0)
        reason = (check(stats, config) or _row_of_small_things(p @ rot, config, stats.yaw_deg, stats.height)
                  or _end_without_a_top(p, ground, rot, stats, config))
        if reason is None and config.detach_voxel > 0:
            reason = _sliver_beside_lower_things(xyz, idx, ground, rot, config, parts3d, points=p)
        if reason is None and config.detach_voxel > 0:
            trimmed = _detach_lower_things(xyz, idx, ground, rot, stats, config, cache=parts3d)
            if trimmed is not None:
                idx, stats = trimmed
            trimmed = _trim_side_sliver(xyz, idx, ground, rot, stats, config)
            if trimmed is not None:
                idx, stats = trimmed
        return Instance(k, idx, float(score), stats, reason is None, reason, vehicle_confidence(stats, config))

    out = _in_threads(instance, list(range(len(split))))
    _refuse_overlapping(out)
    if config.min_relative_density > 0:
        _refuse_sparse_fragments(out, config.min_relative_density)
    if config.ghost_voxel > 0:
        _give_back_off_surface(xyz, out, ground, config)
    if config.take_inside:
        _take_returns_inside(xyz, bev, masks, out, ground, config)
    above = None if above is None else np.asarray(above, dtype=np.float64).reshape(-1, 3)
    if above is not None:
        _take_roofs(xyz, above, out, ground, bev, above_top, config)
    if config.shell_gap > 0:
        _give_back_under_shell(xyz, above, out, ground, config)
    return out


# the widest a pillar or a free-standing column is (m): whether a group of free pixels stands
# on the floor is looked for this far around an accepted instance's footprint rectangle
_INSIDE_PAD = 0.5
# fewer returns than this — a stray pixel or two — are not worth refitting a vehicle's statistics
# for (on the 10 M-point benchmark garage 30 of the 43 instances that took any took 1–9; the
# refits were two thirds of the pass's 0.17 s there)
_INSIDE_MIN = 10


def _take_returns_inside(xyz: np.ndarray, bev: BEVImage, masks: list[InstanceMask],
                         instances: list[Instance], ground: Plane, config: FilterConfig) -> None:
    """Give (in place) each accepted instance the returns of the BEV pixels that no mask
    holds inside its footprint rectangle, counted in ``stats.inside``, except a group of
    such pixels (8-connected, looked at ``_INSIDE_PAD`` around the rectangle) in which a
    pixel's lowest return stands on the floor (``_STANDING``: a pillar's or a wall's,
    whatever the footprint says; no vehicle's body reaches down there). Nothing else stands
    inside a vehicle's footprint: the segmenter left those pixels out because its pillar
    rule took them for a pillar's (points down the column and a top near the band's: a
    van's side seen intermittently, a tall hatch's side glass, the top edge of its
    windscreen). On the tune split's 2 × 6 scenes (throwaway scripts) 17 % of the matched
    vehicles' missed returns were in such pixels (1.7 % of their returns); of the returns
    of such pixels inside an accepted instance's footprint, in groups that do not stand on
    the floor, 95 % were the vehicle's own, 5 % its ghosts, none a pillar's or a wall's;
    in groups that do, within 0.25 m of the footprint's edge, 87 % own and 11 % a pillar's
    beside it. A return two instances could take goes to neither, and fewer than
    ``_INSIDE_MIN`` are not taken. The instance's statistics are refitted to what it then
    holds, when those still pass the filter.
    It runs after the ghost pass (which may trim a pillar's sliver off an instance whose
    ghosts made it an end view: :func:`_give_back_off_surface`); the shell pass after it
    tests what it took."""
    accepted = [inst for inst in instances if inst.accepted]
    if not accepted:
        return
    free = bev.count > 0
    for m in masks:
        free &= ~m.mask
    if not free.any():
        return
    rot = leveling_rotation(ground.normal)[:2].T
    res, (h, w) = bev.resolution, bev.shape
    pad = int(np.ceil(_INSIDE_PAD / res))
    taken = []
    for inst in accepted:
        st = inst.stats
        half = np.array([st.length, st.width]) / 2
        c, axes = _frame(st)
        corners = c + np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * half @ axes
        lo = np.floor((corners.min(axis=0) - bev.origin_xy) / res).astype(np.int64) - pad
        hi = np.floor((corners.max(axis=0) - bev.origin_xy) / res).astype(np.int64) + pad + 1
        c0, r0, c1, r1 = max(lo[0], 0), max(lo[1], 0), min(hi[0], w), min(hi[1], h)
        if c1 <= c0 or r1 <= r0 or not free[r0:r1, c0:c1].any():
            taken.append(np.zeros(0, np.int64))
            continue
        window = free[r0:r1, c0:c1]
        rr, cc = np.nonzero(window)
        pixels = (rr + r0) * w + (cc + c0)
        idx, p, lengths, lowest = _pixel_points(xyz, bev, ground, pixels)
        groups, n = ndi.label(window, structure=np.ones((3, 3)))
        group = groups[rr, cc]
        standing = np.zeros(n + 1, bool)
        standing[group[lowest < _STANDING]] = True
        inside = np.all(np.abs((p @ rot - c) @ axes.T) < half, axis=1)
        taken.append(idx[inside & ~np.repeat(standing[group], lengths)])
    every, counts = np.unique(np.concatenate(taken), return_counts=True)
    contested = every[counts > 1]
    for inst, idx in zip(accepted, taken):
        if len(contested) and len(idx):
            idx = idx[~np.isin(idx, contested)]
        if len(idx) < _INSIDE_MIN:
            continue
        kept = np.sort(np.concatenate([inst.indices, idx]))  # (no mask held these: none is its)
        stats = _stats_of_kept(xyz, kept, ground, config, inst.stats)
        stats.inside += len(idx)
        if check(stats, config) is None:
            inst.indices, inst.stats = kept, stats
            inst.confidence = vehicle_confidence(stats, config)


def _in_threads(fn, items: list) -> list:
    """``[fn(x) for x in items]``, in ``worker_threads()`` threads (the filter's per-piece work:
    numpy, OpenCV and the KD-tree release the GIL; each call's result is its own, so the
    result does not depend on the threads)."""
    with ThreadPoolExecutor(max_workers=max(1, min(worker_threads(), len(items)))) as pool:
        return list(pool.map(fn, items))


def _give_back_off_surface(xyz: np.ndarray, instances: list[Instance], ground: Plane,
                           config: FilterConfig) -> None:
    """Take (in place) each accepted instance's returns off its surface
    (:func:`_off_surface_returns`) out of it, counted in ``stats.off_surface``: they go back
    to the background, and the instance's statistics, view and confidence are those of the
    points it keeps (a handful of ghosts beyond an end made one vehicle of the 10 M-point
    benchmark garage read 0.37 m longer than what was left of it) when those still pass the
    filter. The instances are tested in threads (:func:`_in_threads`)."""
    accepted = [inst for inst in instances if inst.accepted]
    if not accepted:
        return
    rot = leveling_rotation(ground.normal)[:2].T

    def give_back(inst: Instance) -> tuple[np.ndarray, InstanceStats | None]:
        p = xyz.take(inst.indices, axis=0)
        off = _off_surface_returns(p, config.ghost_voxel)
        if not off.any():
            return off, None
        return off, _stats_of_kept(xyz, inst.indices[~off], ground, config, inst.stats,
                                   off_surface=int(off.sum()), points=p[~off])

    done = _in_threads(give_back, accepted)
    for inst, (off, stats) in zip(accepted, done):
        if stats is None:
            continue
        # judged again as the filter judged it, on what it keeps: ghosts behind the glass of a
        # vehicle's end can make its footprint 1.3 m deep and more, a full view's (then it is
        # an end view); one that is no vehicle without them stays as it was (as a vehicle
        # does whose lower things it would take, :func:`_take_out`)
        became_end = stats.view != "end" and is_end_view(stats, config)
        if became_end:
            stats.view = "end"
        if check(stats, config) is None:
            inst.indices = inst.indices[~off]
            inst.stats = stats
            if became_end and config.detach_voxel > 0:
                # a sliver beside an end face lies along the footprint's length, which the
                # sliver rule looked across while the ghosts made this a view in full
                trimmed = _trim_side_sliver(xyz, inst.indices, ground, rot, stats, config)
                if trimmed is not None:
                    inst.indices, inst.stats = trimmed
            inst.confidence = vehicle_confidence(inst.stats, config)


# the completer's outlier pass (:func:`.complete._clean.off_surface`: two spacings off the
# plane of the nearest neighbours, chosen there on the tune split) on the returns alone in
# their ``FilterConfig.ghost_voxel`` voxel. On the tune split's 158 accepted instances those
# are 19 % of the points and hold 95 % of the ghosts the full pass flags; 54 % of the ghosts
# are flagged and 0.21 % of the vehicles' own points (the completer's full pass, with its
# isolation test: 64 % / 0.34 %, at five times the cost), matched instances' mean IoU 0.945 →
# 0.953. 10 neighbours, not the completer's 16: the same IoU on tune (16: 58 % / 0.28 %) at
# two thirds of the cost. Tests at voxel level alone (the counts in the 3 × 3 × 3 voxels
# around a point against its column's or its instance's, or the plane of those voxels'
# summed moments) flagged at best 17 % of the ghosts for 0.07 % of own points, or lost more
# of them than they gained
_GHOST_K = 10
_GHOST_OFF_PLANE = 2.0
_GHOST_SPACING_SAMPLE = 300


def _off_surface_returns(p: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) bool: the returns of one vehicle off the surface around them (ghosts from behind
    glass, 5 cm–1.2 m along the ray), tested where a ghost can be: alone in its voxel."""
    if len(p) <= _GHOST_K:
        return np.zeros(len(p), bool)
    flat = voxel_keys(p, voxel)
    order = np.argsort(flat)
    v = flat[order]
    new = np.r_[True, v[1:] != v[:-1]]  # first of its voxel; alone when the next one is too
    alone = np.sort(order[new & np.r_[new[1:], True]])
    # (exact queries; unbalanced, not compacted, 32 points a leaf: builds in 0.35 × the default
    # time and queries in 0.85 × here, the same neighbours)
    tree = cKDTree(p, balanced_tree=False, compact_nodes=False, leafsize=32)
    spacing = observed_spacing(p, 8, tree, sample=_GHOST_SPACING_SAMPLE)
    # one thread: a vehicle's few thousand candidates are queried quicker than two threads
    # start (the 10 M-point benchmark garage's 100 instances: 1.07–1.14 s against 1.23–1.30 s)
    return off_surface(p, spacing, k=_GHOST_K, off_plane=_GHOST_OFF_PLANE, isolation=0, tree=tree,
                       only=alone, workers=1)


# ------------------------------------------------------------------ returns under a vehicle's shell

# A vehicle's footprint, away from its sides and ends and above its underbody, shows only its
# upper shell — roof, bonnet, boot lid, glass: what lies under that shell with air between was
# seen through the glass (a ghost return, or the cabin a real scan sees through clear glass,
# which is no surface to complete either). Alone-in-a-voxel ghosts are tested off the surface
# (:func:`_off_surface_returns`); in a dense cloud most ghosts share a voxel and pass that test
# (the report split: 29 % of the ghosts flagged, matched instances' mean IoU 0.896 with them
# against 0.938 without). The columns (``_SHELL_CELL`` cells of the footprint) inside the
# margins below, and the returns in them above ``_SHELL_FLOOR`` with ``FilterConfig.shell_gap``
# of empty height over them, go back to the background. On the tune split's accepted instances
# (throwaway script on the filter's instances before its ghost passes; the alone-in-a-voxel test
# with it): 54 % → 68 % of the ghosts flagged for 0.21 % → 0.29 % of the vehicles' own points,
# matched instances' mean IoU 0.955 → 0.957. Gaps 0.1–0.2 m, side margins 0.2–0.35 m, end
# margins 0.1–0.2 m and floors 0.25–0.5 m all read 0.956 ± 0.0003 there; these are the middle
# ones. The margins keep the sides' glass leaning in (the tumblehome), the mirrors, the wheels
# and the end faces; the floor the underbody a low scanner sees under the bonnet
_SHELL_CELL = 0.1
_SHELL_SIDE = 0.25
_SHELL_END = 0.15
_SHELL_FLOOR = 0.35


def _under_shell(p: np.ndarray, height: np.ndarray, stats: InstanceStats, plane: np.ndarray,
                 gap: float) -> np.ndarray:
    """(N,) bool: the returns ``p`` (heights ``height``) of a vehicle with footprint ``stats``
    that lie under its shell (see above); ``plane``: the levelled frame's (3, 2) projection."""
    c, axes = _frame(stats)
    cells = np.floor(((p @ plane - c) @ axes.T) / _SHELL_CELL).astype(np.int64)
    # a vehicle seen at one end has its length across it: the side margin goes across it too
    margin = np.array([_SHELL_SIDE, _SHELL_END] if stats.view == "end" else [_SHELL_END, _SHELL_SIDE])
    inner = np.all(np.abs((cells + 0.5) * _SHELL_CELL) < np.array([stats.length, stats.width]) / 2 - margin,
                   axis=1)
    cand = np.flatnonzero(inner)
    flag = np.zeros(len(p), bool)
    if len(cand) < 2:
        return flag
    # one sort by column, then height (mm): the columns are a vehicle's, a few thousand at most
    c = cells[cand] - cells[cand].min(axis=0)
    h_mm = np.clip(np.round(height[cand] * 1000), 0, (1 << 16) - 1).astype(np.int64)
    key = (c[:, 0] * (int(c[:, 1].max()) + 1) + c[:, 1]) << 16 | h_mm
    order = np.argsort(key)
    key = key[order]
    column, h = key >> 16, (key & 0xFFFF) / 1000.0
    air = np.r_[np.where(column[1:] == column[:-1], h[1:] - h[:-1], 0.0), 0.0]  # up to the next in its column
    flag[cand[order]] = (air > gap) & (h > _SHELL_FLOOR)
    return flag


def _give_back_under_shell(xyz: np.ndarray, above: np.ndarray | None, instances: list[Instance],
                           ground: Plane, config: FilterConfig) -> None:
    """Take (in place) each accepted instance's returns under its shell (:func:`_under_shell`;
    its roof above the band included) out of it, counted in ``stats.off_surface``, when what
    it keeps still passes the filter (:func:`_give_back_off_surface`). Threads as there."""
    accepted = [inst for inst in instances if inst.accepted]
    if not accepted:
        return
    plane = leveling_rotation(ground.normal)[:2].T
    n = len(xyz)

    def under(inst: Instance) -> tuple[np.ndarray, InstanceStats | None]:
        band = inst.indices < n
        p = np.empty((len(inst.indices), 3))
        p[band] = xyz.take(inst.indices[band], axis=0)
        if not band.all():
            p[~band] = above.take(inst.indices[~band] - n, axis=0)
        flag = _under_shell(p, ground.height(p), inst.stats, plane, config.shell_gap)
        if not flag[band].any():
            return flag, None
        kept = band & ~flag
        return flag, _stats_of_kept(xyz, inst.indices[kept], ground, config, inst.stats,
                                    off_surface=int(np.count_nonzero(flag & band)), points=p[kept])

    for inst, (flag, stats) in zip(accepted, _in_threads(under, accepted)):
        if not flag.any():
            continue
        if stats is None:
            stats = inst.stats.model_copy()
        else:  # judged again on what it keeps, as the off-surface pass does
            if is_end_view(stats, config):
                stats.view = "end"
            if check(stats, config) is not None:
                continue
        inst.indices = inst.indices[~flag]
        roof = inst.indices[inst.indices >= n] - n
        stats.roof = len(roof)
        stats.off_surface += inst.stats.roof - stats.roof
        stats.roof_height = float(np.percentile(ground.height(above[roof]), 99.5)) if len(roof) else 0.0
        inst.stats = stats
        inst.confidence = vehicle_confidence(stats, config)


# ---------------------------------------------------------------------------- roofs above the band

# an accepted instance's points this far below the band's top seed its roof (the side and
# the roof's edge the band cut)
_ROOF_SEED = 0.15
# ... and a point above the band two instances' tops reach goes to the one with more of its
# top within this (m, on the ground) of it: a strip of a neighbour's side in an instance
# reaches the neighbour's roof, but the neighbour's own top is there in bulk
_ROOF_NEAR = 0.5
# a column whose points reach this close (m) to ``above_top`` (the ceiling's clearance) from
# the band's top rises to the ceiling: a pillar's or a wall's, and the instance's own points
# in it seed no roof. The first generator's demo: two cars 1.45 m and 1.51 m tall whose
# instances held 73 and 90 of the returns of a pillar beside them (their heights read 1.92 m
# and 1.96 m) took 338 and 378 of its points above the band; 55 and 68 with this rule (the
# pillar's sparse faces stop short of the clearance in some columns), none with the next
_ROOF_TO_CEILING = 0.03
# ... and an instance's top spans at least this (m) along or across its footprint: a vehicle
# the band cuts is cut along its sides or across its end (≥ 1.6 m); a pillar's face 0.4–0.5 m
_ROOF_MIN_SPAN = 1.0
# a BEV pixel whose lowest point is under this (m) stands on the floor: a pillar, a wall, a
# trolley — no vehicle's side reaches down there (its body clears the ground; the tyres stand
# inboard of it)
_STANDING = 0.15


def _pixel_points(xyz: np.ndarray, bev: BEVImage, ground: Plane,
                  pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points of BEV ``pixels`` (flat, distinct): their indices grouped by pixel in that
    order, those points, each pixel's count and each pixel's lowest height above ``ground``
    (under ``_STANDING``: the pixel stands on the floor)."""
    lengths = bev.indptr[pixels + 1] - bev.indptr[pixels]
    idx = gather_csr(bev.indptr, bev.indices, pixels)
    p = xyz.take(idx, axis=0)
    lowest = (np.minimum.reduceat(ground.height(p), np.r_[0, np.cumsum(lengths)[:-1]]) if len(pixels)
              else np.zeros(0))
    return idx, p, lengths, lowest


def _take_roofs(xyz: np.ndarray, above: np.ndarray, instances: list[Instance], ground: Plane,
                bev: BEVImage, above_top: float | None, config: FilterConfig) -> None:
    """Give (in place) each accepted instance that reaches the band's top the points above
    the band that are its roof. ``above`` holds the scan's points above the band and below
    the ceiling (:func:`.preprocess.above_band`); an instance takes those over its footprint
    rectangle (grown by one ``FilterConfig.roof_voxel``, and along the vehicle up to
    ``FilterConfig.l_max`` long) that are joined to its top — its points within
    ``_ROOF_SEED`` of the band's top — through occupied voxels of that size.
    A duct or a sign hanging over the vehicle with air between is not joined, and a vehicle
    that stays under the band has no top to join (nor does one whose top spans less than
    ``_ROOF_MIN_SPAN``: a pillar's returns it holds). Left out are the columns (``roof_voxel``
    cells on the ground) where the band's top holds another thing's points and none of the
    instance's — another instance's (a neighbour's side), or a pillar's or a wall's rising
    through the band from the floor (``_STANDING``) — and those whose points rise from
    the band's top to ``above_top``, the ceiling's clearance (``_ROOF_TO_CEILING``): a
    pillar's or a wall's. A point two
    instances could take goes to the one with more of its top near it (two vans' roofs side
    by side). Its indices for them are ``len(xyz) + row of above``; ghosts among them
    (:func:`_off_surface_returns`, against the vehicle's points) are left out. The filter's
    statistics stay those of the band (what Eq. 2 judged); ``stats.roof`` counts the points
    taken, ``stats.roof_height`` is the roof's top.

    The band (paper: nothing above a vehicle height of 2 m) takes the roof of every vehicle
    taller than it: on the report split's garages 35 of 126 segmented vehicles, whose
    completions then scored F@5 cm 0.54 and generated precision 0.28 (0.78 / 0.80 with
    their points above 2 m given back; README "Segmentation", roofs above the band)."""
    accepted = [inst for inst in instances if inst.accepted]
    cell = config.roof_voxel
    if not accepted or not len(above) or cell <= 0:
        return
    plane = leveling_rotation(ground.normal)[:2].T
    band_top = bev.band[1]
    base = band_top - _ROOF_SEED
    a_xy = above @ plane
    a_key = _cell_keys(np.floor(a_xy / cell).astype(np.int64))
    order = np.argsort(a_key, kind="stable")  # (the columns as CSR: their points by key)
    sorted_key = a_key[order]
    starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    keys, indptr = sorted_key[starts], np.append(starts, len(order))
    # the columns where the band's top holds points of another thing — a pillar, a wall, a
    # neighbour — that rises through it are that thing's above the band too: points near the
    # top in an accepted instance, or in a BEV pixel whose points stand on the floor. The rest
    # near the top (the vehicle's own side seen over a lower neighbour beyond what its instance
    # holds, its ghosts given back) block nothing
    near = np.flatnonzero(ground.height(xyz) > base)
    in_instance = np.zeros(len(xyz), bool)
    for inst in accepted:
        in_instance[inst.indices[inst.indices < len(xyz)]] = True
    pixels, at_pixel = np.unique(bev.pixel_of[near], return_inverse=True)
    lowest = _pixel_points(xyz, bev, ground, pixels)[3]
    blocking = near[in_instance[near] | (lowest[at_pixel] < _STANDING)]
    band_top_cells = np.unique(_cell_keys(np.floor((xyz[blocking] @ plane) / cell).astype(np.int64)))
    # ... and a column whose points rise from the band's top to the highest kept (the
    # ceiling's clearance) is a pillar's or a wall's: no vehicle stands that close to the ceiling
    a_h = ground.height(above)[order]
    col_lo, col_hi = np.minimum.reduceat(a_h, starts), np.maximum.reduceat(a_h, starts)
    ceiling = a_h.max() if above_top is None else above_top
    structure = keys[(col_lo <= band_top + cell) & (col_hi >= ceiling - _ROOF_TO_CEILING)]

    def over(inst: Instance) -> tuple[np.ndarray, np.ndarray]:
        """(its points near the band's top, the rows of ``above`` over its grown rectangle
        and not in a column another thing rises through)."""
        p = xyz.take(inst.indices, axis=0)
        top = p[ground.height(p) > base]
        top_key = _cell_keys(np.floor((top @ plane) / cell).astype(np.int64))
        seed = ~np.isin(top_key, structure)  # (a pillar's returns the instance holds seed nothing)
        top, own = top[seed], np.unique(top_key[seed])
        c, axes = _frame(inst.stats)
        half = np.array([inst.stats.length, inst.stats.width]) / 2
        if not len(top) or np.ptp((top @ plane - c) @ axes.T, axis=0).max() < _ROOF_MIN_SPAN:
            return top[:0], np.zeros(0, np.int64)
        grown = half + cell
        # along the vehicle, as far as the longest one: a tall vehicle's upper side, seen over a
        # lower neighbour, runs on past the part of it the band showed (its end, a low scanner;
        # a view in full shorter than any vehicle may lie across it — extending it both ways
        # there took 2 % more of the low-scanner set's roofs and 1.2 % more foreign points for
        # the same mean IoU, on tune too: not taken)
        along = 1 if inst.stats.view == "end" else 0
        grown[along] += max(0.0, config.l_max - 2 * half[along])
        corners = c + np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * grown @ axes
        lo = np.floor(column_min(corners) / cell).astype(np.int64)
        hi = np.floor(column_max(corners) / cell).astype(np.int64)
        ix, iy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
        want = _cell_keys(np.column_stack([ix.ravel(), iy.ravel()]))
        at = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
        rows = gather_csr(indptr, order, at[keys[at] == want])
        rows = rows[np.all(np.abs((a_xy[rows] - c) @ axes.T) <= grown, axis=1)]
        other = np.isin(a_key[rows], band_top_cells) & ~np.isin(a_key[rows], own)
        return top, rows[~other & ~np.isin(a_key[rows], structure)]

    found = _in_threads(over, accepted)

    def joined(k: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows over instance k joined to its top, how many of its top points are near each):
        its top and those rows in voxels, labelled by 26-connectivity."""
        top, rows = found[k]
        if not len(top) or not len(rows):
            return rows[:0], np.zeros(0, np.int64)
        pts = np.concatenate([top, above[rows]])
        g = np.column_stack([np.floor((pts @ plane) / cell),
                             np.floor((ground.height(pts) - base) / cell)]).astype(np.int64)
        g -= column_min(g)
        occupied = np.zeros(column_max(g) + 1, bool)
        occupied[g[:, 0], g[:, 1], g[:, 2]] = True
        label = ndi.label(occupied, structure=np.ones((3, 3, 3), bool))[0][g[:, 0], g[:, 1], g[:, 2]]
        rows = rows[np.isin(label[len(top):], label[:len(top)])]
        if not len(rows):
            return rows, np.zeros(0, np.int64)
        near = cKDTree(top @ plane).query_ball_point(a_xy[rows], _ROOF_NEAR, return_length=True, workers=1)
        return rows, np.asarray(near, np.int64)

    claims = _in_threads(joined, list(range(len(accepted))))
    rows = np.concatenate([r for r, _ in claims])
    who = np.repeat(np.arange(len(accepted)), [len(r) for r, _ in claims])
    near = np.concatenate([n for _, n in claims])
    if not len(rows):
        return
    first = np.lexsort((-near, rows))  # (each row to the instance with most of its top near it)
    keep = first[np.r_[True, rows[first][1:] != rows[first][:-1]]]
    rows, who = rows[keep], who[keep]

    def roof(k: int) -> np.ndarray:
        mine = np.sort(rows[who == k])
        if len(mine) and config.ghost_voxel > 0:
            p = np.concatenate([xyz.take(accepted[k].indices, axis=0), above[mine]])
            mine = mine[~_off_surface_returns(p, config.ghost_voxel)[len(p) - len(mine):]]
        return mine

    for inst, mine in zip(accepted, _in_threads(roof, list(range(len(accepted))))):
        if len(mine):
            inst.indices = np.concatenate([inst.indices, len(xyz) + mine])
            inst.stats.roof = len(mine)
            inst.stats.roof_height = float(np.percentile(ground.height(above[mine]), 99.5))


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    """(N,) int64: one key per (N, 2) int64 cell (unique while |coordinate| < 2³¹ cells)."""
    return cells[:, 0] * (1 << 32) + cells[:, 1]


# the fewest accepted instances whose median density is a scene's typical vehicle's
_DENSITY_MIN_INSTANCES = 5
# an end view is the face the aisle saw, nearest the scanner: on the development sets the 33
# true end views read 0.9–5.4 of their scene's median density, the 3 false ones 0.43, 0.57
# (parts of vehicles found elsewhere) and 0.99 (two vehicles' ends side by side)
_END_VIEW_DENSITY = 0.7


def _density(stats: InstanceStats) -> float:
    """Returns per square metre of footprint."""
    return stats.n_points / max(stats.length * stats.width, 1e-9)


def _refuse_sparse_fragments(instances: list[Instance], share: float) -> None:
    """Reject (in place) each accepted instance seen in full whose returns per square metre
    of footprint are under ``share`` of the median of the scene's accepted instances (at
    least ``_DENSITY_MIN_INSTANCES`` of them): a vehicle the scanner saw, however little of
    it, is sampled like the others; a piece as sparse as this is fragments — the far ends of
    two vehicles with a stretch of the wall between, a neighbour's side seen through a gap
    — spread over a vehicle-sized rectangle. On the development sets (``benchmarks.segdiag``:
    the tune seeds, with the tight gaps, the four-row layout, a low scanner and their pairs)
    the 619 vehicles seen in full read 0.27 or more of their scene's median, 6 of the 9 false
    instances seen in full 0.10–0.18 (the other three 0.26, 0.41, 0.66); at 0.2 those 6 were
    refused and no vehicle. An end view must read ``_END_VIEW_DENSITY`` of the median."""
    accepted = [i for i in instances if i.accepted]
    if len(accepted) < _DENSITY_MIN_INSTANCES:
        return
    typical = float(np.median([_density(i.stats) for i in accepted]))
    for inst in accepted:
        rel = _density(inst.stats) / typical
        least = _END_VIEW_DENSITY if inst.stats.view == "end" else share
        if rel < least:
            inst.accepted = False
            inst.reason = (f"{rel:.2f} of the scene's typical returns per m² (< {least:g}"
                           f"{' for an end view' if inst.stats.view == 'end' else ''}): "
                           "fragments spread over a vehicle-sized footprint, not a vehicle")


# what :func:`_detach_lower_things` takes out of an accepted instance: a connected part (of
# ``FilterConfig.detach_voxel`` voxels) of 50 points or more (a handful of strays is the
# outlier pass's business) and at most a quarter of the instance's (any share when its top
# is under h_min: no vehicle, so neither the vehicle's own nor a merged second one), at least half of it
# outside the footprint rectangle of the largest part (grown by 10 cm), its top (99th
# percentile) 10 cm or more below that part's. On the development sets (``benchmarks.segdiag``
# on the tune seeds, with the tight gaps, the four-row layout, a low scanner and their pairs):
# instances with more than 5 % background 9 → 5 (a pallet, motorcycles, a trolley and the
# low middle wall beside vehicles), no vehicle lost. Variants (before the largest part had
# to be a vehicle by itself): 0.8 outside / 0.2 m lower, the same; 0.4 of the points, a
# merged pair's vehicle lost; 0.12 m voxels, 2 fewer gained (a pallet 10 cm off joins the
# car); 0.06 m, worse on three sets. Voxels scaled to each instance's spacing (3–4 × its
# median nearest-neighbour distance) lost the gains. Without the largest-part condition the
# report split's sparse vehicles lost fragments of their own (judged after: mIoU −0.013)
_DETACH_MAX_SHARE = 0.25
_DETACH_OUTSIDE = 0.5
_DETACH_MARGIN = 0.1
_DETACH_LOWER = 0.1
_DETACH_MIN_POINTS = 50
# ... and a part within the width of the largest, beyond one of its ends by less than this, is
# the vehicle's own far end across a shadow gap (bonnet, boot, bumper): on the first
# generator's demo garages every part the rule took out was one (5 cars, 73–245 points each,
# 0.1–0.4 m beyond their ends); on the development sets the same counts with and without it
_DETACH_IN_LINE_GAP = 0.5
# ... and a part beside it (half of it outside its width), at most this thick across, goes
# whatever its height: a neighbour's side and roof edge seen over the gap between them. On the
# tune split's scenes (benchmarks.generalise) mean IoU 0.940 → 0.943, the development sets'
# counts unchanged (it takes 5 of the tight four-row set's 30 instances holding a neighbour's
# sliver: at tight gaps the 8 cm voxels join most of them to the vehicle; _trim_side_sliver)
_DETACH_SLIVER = 0.4


def _detach_lower_things(xyz: np.ndarray, idx: np.ndarray, ground: Plane, rot: np.ndarray,
                         stats: InstanceStats, config: FilterConfig,
                         below: float = np.inf, cache: dict | None = None,
                         ) -> tuple[np.ndarray, InstanceStats] | None:
    """(indices, stats) of an accepted instance without the lower things standing beside its
    vehicle, or None to keep it as it is. A pallet, a trolley, a motorcycle or a low wall a
    closing or a hull fill joined to a car in the BEV is, in 3D, a separate part (voxels of
    ``detach_voxel``, 26-connected: a gap of about a voxel parts them), lower than the car
    and mostly outside its footprint; the car's own parts lie inside it, are as tall (a
    neighbour's side is the merge's business, not this) or continue it in line, within its
    width just beyond an end (its far end across a shadow gap). A thin part beside it (a
    sliver of a neighbour's side and roof edge seen over the gap) goes however tall it is.
    Such parts are taken out (they go back to the background) when the rest still passes
    the filter; a piece that is only vehicle-shaped with them stays whole, and so does one
    that would be only an end view without them (a piece the filter took for a whole
    vehicle is not made an end view) — unless all that goes is lower than ``h_min``: no
    vehicle's, so the rest is the end view it is (with a top across it, as every end view).
    A part lower than ``h_min`` goes whatever its share of the piece. ``below``: only parts
    whose top is lower than this go (slivers included). ``cache``: :func:`_parts_3d`'s."""
    part, n = _parts_3d(xyz, idx, ground, rot, config, cache)
    if n < 2:
        return None
    counts = np.bincount(part, minlength=n + 1)
    main = int(np.argmax(counts[1:])) + 1
    candidates = np.flatnonzero(counts >= _DETACH_MIN_POINTS)
    candidates = candidates[(candidates != main) & (candidates > 0)]
    if not len(candidates):
        return None  # (most vehicles: one part and a few strays)
    p = xyz.take(idx, axis=0)
    q = np.c_[p @ rot, ground.height(p)]
    order, bounds = _grouped(part, n)
    tops = dict(zip(candidates.tolist(), _part_tops(q[:, 2], order, bounds, candidates).tolist()))
    # a part lower than any vehicle may hold more than the share (a motorcycle as big in the
    # scan as the end of the estate beside it); a taller one is a vehicle's own or a neighbour's
    candidates = np.array([c for c in candidates
                           if counts[c] <= _DETACH_MAX_SHARE * len(idx) or tops[int(c)] < config.h_min], int)
    if not len(candidates):
        return None
    ms = instance_stats(p[part == main], ground, config)
    ms.view = stats.view
    if check(ms, config) is not None:
        return None  # its largest part alone is no vehicle: a sparse scan in pieces
    centre, axes = _frame(ms)
    signed = (q[:, :2] - centre) @ axes.T
    local = np.abs(signed)
    outside = (local[:, 0] > ms.length / 2 + _DETACH_MARGIN) | (local[:, 1] > ms.width / 2 + _DETACH_MARGIN)
    drop = np.zeros(n + 1, bool)
    # along the vehicle and across it: a full view's footprint length lies along it, an end
    # view's across it (its width is the depth seen)
    along, across = (1, 0) if ms.view == "end" else (0, 1)
    half = np.array([ms.length, ms.width]) / 2
    for c in candidates:
        rows = order[bounds[c]:bounds[c + 1]]
        in_line = (local[rows, across].max() <= half[across] + _DETACH_MARGIN
                   and local[rows, along].min() <= half[along] + _DETACH_IN_LINE_GAP)
        sliver = (np.mean(local[rows, across] > half[across] + _DETACH_MARGIN) >= _DETACH_OUTSIDE
                  and np.ptp(signed[rows, across]) <= _DETACH_SLIVER)
        top = tops[int(c)]
        lower = top <= ms.height - _DETACH_LOWER
        drop[c] = (np.mean(outside[rows]) >= _DETACH_OUTSIDE and not in_line and (lower or sliver)
                   and top < below)
    if not drop.any():
        return None
    # what goes is lower than any vehicle (stacked tyres, a motorcycle, a trolley beside an
    # end): no vehicle's own, so what is left may be an end view of what looked whole with it
    below_vehicles = all(tops[int(c)] < config.h_min for c in np.flatnonzero(drop))
    out = _take_out(xyz, idx, drop[part], ground, stats, config, may_become_end_view=below_vehicles)
    if out is not None and out[1].view == "end" and stats.view != "end" and _end_without_a_top(
            xyz.take(out[0], axis=0), ground, rot, out[1], config) is not None:
        return None  # an end view now, it needs what every end view needs: a top across it
    return out


def _parts_3d(xyz: np.ndarray, idx: np.ndarray, ground: Plane, rot: np.ndarray, config: FilterConfig,
              cache: dict | None = None) -> tuple[np.ndarray, int]:
    """(part of each point, number of parts) of the points ``idx``: their
    ``FilterConfig.detach_voxel`` voxels in the levelled frame (heights above ground),
    26-connected. ``cache``: ``id(idx)`` → (idx, part, n), read and filled (a mask that stays
    whole is asked about before the split, and again with the filter's rules after the joins)."""
    hit = cache.get(id(idx)) if cache is not None else None
    if hit is not None and hit[0] is idx:
        return hit[1], hit[2]
    p = xyz.take(idx, axis=0)
    q = np.c_[p @ rot, ground.height(p)]
    v = np.floor((q - column_min(q)) / config.detach_voxel).astype(np.int64)
    grid = np.zeros(column_max(v) + 1, bool)
    grid[tuple(v.T)] = True
    labels, n = ndi.label(grid, structure=np.ones((3, 3, 3)))
    part = labels[tuple(v.T)]
    if cache is not None:
        cache[id(idx)] = (idx, part, n)
    return part, n


def _grouped(part: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(order, bounds) of the points by part (:func:`_parts_3d`): part c's points are
    ``order[bounds[c]:bounds[c + 1]]``."""
    order = np.argsort(part, kind="stable")
    return order, np.searchsorted(part[order], np.arange(n + 2))


def _part_tops(heights: np.ndarray, order: np.ndarray, bounds: np.ndarray, parts) -> np.ndarray:
    """The top (99th percentile of ``heights``, above ground) of each part in ``parts``,
    grouped as :func:`_grouped` groups them."""
    return np.array([np.percentile(heights[order[bounds[c]:bounds[c + 1]]], 99) for c in parts])


# a piece whose only part reaching h_min is narrower than this, with lower things beside it,
# is one side of a vehicle and clutter: on the 713 accepted instances of 60 development scenes
# (the tune split's families at five other seeds, README "Segmentation") two pieces had one
# part reaching h_min and the rest lower, none of them a vehicle alone: a van's side seen over
# its neighbour beside a trolley (0.40 m wide, 46 % background) and a car in two parts (0.63 m, 3 %)
_SLIVER_PART_WIDTH = 0.5


def _sliver_beside_lower_things(xyz: np.ndarray, idx: np.ndarray, ground: Plane, rot: np.ndarray,
                                config: FilterConfig, cache: dict | None = None,
                                points: np.ndarray | None = None) -> str | None:
    """Why a piece is no vehicle — its 3D parts (:func:`_parts_3d`) of ``_DETACH_MIN_POINTS``
    or more are one that reaches ``h_min`` (99th percentile of its heights), a sliver
    narrower than ``_SLIVER_PART_WIDTH``, and others lower than ``h_min`` (a trolley, a
    scooter, a kerb beside one side of a vehicle the BEV joined to them) — or None. Neither
    kind of part is a vehicle alone (too narrow, too low); their union is vehicle-shaped only
    through the gap between them. ``points``: ``xyz[idx]`` when the caller has them."""
    part, n = _parts_3d(xyz, idx, ground, rot, config, cache)
    if n < 2:
        return None
    counts = np.bincount(part, minlength=n + 1)
    big = np.flatnonzero(counts >= _DETACH_MIN_POINTS)
    big = big[big > 0]
    if len(big) < 2:
        return None
    h = ground.height(xyz.take(idx, axis=0) if points is None else points)
    order, bounds = _grouped(part, n)
    tops = _part_tops(h, order, bounds, big)
    tall = big[tops >= config.h_min]
    if len(tall) != 1:
        return None
    rows = order[bounds[tall[0]]:bounds[tall[0] + 1]]
    width = footprint(xyz.take(idx[rows], axis=0) @ rot)[1]
    if width >= _SLIVER_PART_WIDTH:
        return None
    return (f"its only part reaching h_min {config.h_min:g} m is {width:.2f} m wide (< {_SLIVER_PART_WIDTH:g}), "
            f"the rest lower: one side of a vehicle beside lower things, no vehicle")


def _stats_of_kept(xyz: np.ndarray, kept: np.ndarray, ground: Plane, config: FilterConfig,
                   stats: InstanceStats, *, detached: int = 0, off_surface: int = 0,
                   points: np.ndarray | None = None) -> InstanceStats:
    """The statistics of the points ``kept`` of an instance whose statistics were ``stats``:
    refitted to them, with what the filter knew of it carried over (its view, the points it
    took out or in before) and ``detached`` / ``off_surface`` more taken out now. ``points``:
    ``xyz[kept]`` when the caller has them."""
    st = instance_stats(xyz.take(kept, axis=0) if points is None else points, ground, config)
    st.view, st.detached, st.off_surface = stats.view, stats.detached + detached, stats.off_surface + off_surface
    st.inside = stats.inside
    return st


def _take_out(xyz: np.ndarray, idx: np.ndarray, out: np.ndarray, ground: Plane, stats: InstanceStats,
              config: FilterConfig, may_become_end_view: bool = False) -> tuple[np.ndarray, InstanceStats] | None:
    """(indices, stats) of an accepted instance without its points ``out`` (a mask over
    ``idx``), counted in ``detached``; None when the rest is no vehicle, or only an end view
    of what the filter took for a whole one (unless ``may_become_end_view``: what goes is
    no vehicle's; the rest is then an end view): it then stays as it was."""
    kept = idx[~out]
    st = _stats_of_kept(xyz, kept, ground, config, stats, detached=int(np.count_nonzero(out)))
    if st.view != "end" and is_end_view(st, config):
        if not may_become_end_view:
            return None
        st.view = "end"
    if check(st, config) is not None:
        return None
    return kept, st


# the sliver rule's bins across (m), and what counts as empty: this share of the median bin (a
# gap holds a few strays). 0.1 read tune's mean IoU 0.946 (0.945 here; standard 0.955 → 0.963),
# the development sets' counts the same, but it takes a real surface sampled at a tenth of the
# median for a gap (the far face of a trolley beside an end view, in
# test_only_lower_things_outside_a_vehicle_are_detached): not taken
_SLIVER_BIN = 0.05
_SLIVER_EMPTY = 0.05
# a gap between two things is narrow (neighbours stand 0.15–0.4 m apart) and has the vehicle's
# side right inside it (a bin within two of it holding a quarter of the median): the empty
# middle of a car seen only along its two sides is no such gap. Chosen on the tune split
# (benchmarks.generalise): mean IoU 0.943 → 0.945 (a half of the median and 0.3 m: 0.944;
# without the two conditions and 0.4 m thick at most: 0.945); the development sets' counts
# unchanged; of the tight four-row set's 30 accepted instances holding 100 or more points of a
# neighbour, 25 after the 3D sliver rule, 19 after this one (16 with the empty share at 0.1)
_SLIVER_MAX_GAP = 0.4
_SLIVER_SIDE = 0.25
_SLIVER_THICK = 0.6


def _trim_side_sliver(xyz: np.ndarray, idx: np.ndarray, ground: Plane, rot: np.ndarray,
                      stats: InstanceStats, config: FilterConfig) -> tuple[np.ndarray, InstanceStats] | None:
    """(indices, stats) of an accepted instance without the sliver of a neighbour along one of
    its sides, or None to keep it as it is. In tight gaps the 3D parts of
    :func:`_detach_lower_things` join the neighbour's side and roof edge, seen over the gap, to
    the vehicle; across the footprint the gap is still there: a short run of empty
    ``_SLIVER_BIN`` bins within ``_SLIVER_THICK`` of the edge (trimmed extent), with the
    vehicle's side right inside it. What lies beyond goes back to the background when it is at
    most a quarter of the points and the rest still passes the filter as it was seen. Across a
    vehicle seen at one end is along its footprint's length: there the sliver is a pillar or a
    neighbour's end beside its end face."""
    p = xyz.take(idx, axis=0)
    centre, axes = _frame(stats)
    a = (((p @ rot) - centre) @ axes.T)[:, 0 if stats.view == "end" else 1]
    lo, hi = np.percentile(a, [0.2, 99.8])
    nb = int((hi - lo) / _SLIVER_BIN) + 1
    if nb < 8:
        return None
    b = np.clip(((a - lo) / _SLIVER_BIN).astype(int), 0, nb - 1)
    cnt = np.bincount(b, minlength=nb)
    typical = np.median(cnt)
    empty = cnt <= _SLIVER_EMPTY * typical
    reach, max_run = int(_SLIVER_THICK / _SLIVER_BIN), int(round(_SLIVER_MAX_GAP / _SLIVER_BIN))
    for side in (1, -1):
        c = cnt[::-1] if side > 0 else cnt  # from this edge inward
        e = empty[::-1] if side > 0 else empty
        j = 1
        while j <= min(reach, nb - 1):
            if not e[j]:
                j += 1
                continue
            k = j
            while k < nb and e[k]:
                k += 1  # the run is [j, k)
            if (k - j <= max_run and k + 2 < nb and c[k:k + 2].max() >= _SLIVER_SIDE * typical
                    and c[:j].sum() >= _DETACH_MIN_POINTS):
                # the sliver: the j bins from this edge to the run
                drop = b >= nb - j if side > 0 else b < j
                if drop.sum() > _DETACH_MAX_SHARE * len(p):
                    return None
                return _take_out(xyz, idx, drop, ground, stats, config)
            j = k + 1
    return None


# the largest share of an accepted instance's footprint that may lie in larger accepted
# ones': parked vehicles do not overlap (true neighbours' rectangles share up to a quarter on
# the development sets)
_MAX_OVERLAP = 0.3
# ... and that holds fewer returns per square metre than this share of one of theirs: a
# true vehicle beside an instance that took two (oversized) keeps its own density
_OVERLAP_DENSITY = 0.5


def _refuse_overlapping(instances: list[Instance]) -> None:
    """Reject (in place) an accepted instance whose footprint lies for more than
    ``_MAX_OVERLAP`` of its area inside larger accepted instances' footprints and that holds
    fewer returns per square metre than ``_OVERLAP_DENSITY`` of one of theirs: the sparse far
    ends of two neighbours seen from the aisle, taken together as one tilted piece across
    their footprints. On the development sets (``benchmarks.segdiag``: tune seeds, with the
    tight gaps, the four-row layout, a low scanner and their pairs) this refused 3 false
    instances (two of background, one part of a vehicle found in another instance) and no
    vehicle; without the density condition it also refused 2 true vehicles beside an
    instance that had taken two, and at a fifth of the footprint instead of 0.3, 2 sparse
    true vehicles beside dense ones. (A 0.29 overlap — a piece of two vehicles' far ends at
    a third of their density — is still accepted.)"""
    kept, kept_centres, kept_diagonals = [], [], []
    for inst in sorted((i for i in instances if i.accepted), key=lambda i: -i.stats.n_points):
        st = inst.stats
        centre, axes = _frame(st)
        # (the ones within reach, all at once: the loop below reads those only)
        c_kept = np.array(kept_centres).reshape(-1, 2)
        reach = np.hypot(c_kept[:, 0] - centre[0], c_kept[:, 1] - centre[1]) <= (_diagonal(st) + np.array(kept_diagonals)) / 2
        u = np.arange(-st.length / 2, st.length / 2, _FILL_CELL) + _FILL_CELL / 2
        v = np.arange(-st.width / 2, st.width / 2, _FILL_CELL) + _FILL_CELL / 2
        cells = centre + np.stack(np.meshgrid(u, v), -1).reshape(-1, 2) @ axes  # its footprint
        covered = np.zeros(len(cells), bool)
        density = _density(st)
        denser, over = True, []
        for j in np.flatnonzero(reach):
            other = kept[j]
            o = other.stats
            c, ax = _frame(o)
            local = np.abs((cells - c) @ ax.T)
            inside = (local[:, 0] <= o.length / 2) & (local[:, 1] <= o.width / 2)
            if inside.mean() > 0.05:
                covered |= inside
                over.append(other.id)
                denser &= density >= _OVERLAP_DENSITY * _density(o)
        if len(cells) and covered.mean() > _MAX_OVERLAP and not denser:
            inst.accepted = False
            inst.reason = (f"{covered.mean():.0%} of its footprint inside instance(s) "
                           f"{', '.join(map(str, over))} (vehicles do not overlap), at a fraction of their density")
        else:
            kept.append(inst)
            kept_centres.append(centre)
            kept_diagonals.append(_diagonal(st))


# the tallest of the small things side by side: touring motorcycles with their screens up
# stand 1.4–1.5 m, scooters 1.3–1.4 m, bicycles and trolleys ~1.1 m. Taller, the pieces are a
# vehicle's seen in stripes (a city car's sides and end from a low scanner, a sparse van's
# scan lines): on the development sets all three instances this rule refused were vehicles,
# and exempting those 1.5 m or taller found them (no false instance more)
_SMALL_THINGS_MAX_HEIGHT = 1.5


def _row_of_small_things(xy: np.ndarray, config: FilterConfig, angle: float | None = None,
                         height: float | None = None) -> str | None:
    """A reason if the footprint, cut across its long axis at every empty gap of 15 cm or
    more, falls into three or more pieces each narrower than ``w_min`` — motorcycles,
    bicycles or trolleys side by side — and the instance (``height``, when known) is lower
    than ``_SMALL_THINGS_MAX_HEIGHT``. (A car that a shadow cut in two is two long pieces.)
    ``angle``: the footprint's long-axis angle, when known (else computed)."""
    if len(xy) < 3 or (height is not None and height >= _SMALL_THINGS_MAX_HEIGHT):
        return None
    if angle is None:
        _, _, _, angle = footprint(xy)
    a = np.radians(angle)
    u = xy @ np.array([np.cos(a), np.sin(a)])
    edges = np.arange(u.min(), u.max() + 0.05, 0.05)
    if len(edges) < 4:
        return None
    occupied = np.histogram(u, edges)[0] > max(2, len(u) // 2000)
    runs, start = [], None  # occupied runs, in bins
    for i, occ in enumerate(np.r_[occupied, False]):
        if occ and start is None:
            start = i
        elif not occ and start is not None:
            runs.append((start, i))
            start = None
    gaps = [b[0] - a[1] for a, b in zip(runs, runs[1:])]
    pieces, cur = [], [runs[0][0], runs[0][1]] if runs else None
    for (s0, s1), g in zip(runs[1:], gaps):
        if g >= 3:
            pieces.append(cur)
            cur = [s0, s1]
        else:
            cur[1] = s1
    if cur is not None:
        pieces.append(cur)
    sizes = [(b - a) * 0.05 for a, b in pieces]
    if len(pieces) >= 3 and max(sizes) < config.w_min:
        return (f"{len(pieces)} separate things side by side, each under {config.w_min:g} m "
                "(motorcycles, bicycles, trolleys)")
    return None


def _gap_beside(u: np.ndarray, config: FilterConfig) -> tuple[float, np.ndarray] | None:
    """A cut across ``u`` (an axis of a footprint wider than ``w_max``: two things) at the
    deepest narrow valley of the point profile: a 5 cm slice holding at most 40 % of the
    lower of the peaks within 0.6 m on either side, the valley (below half that peak) at
    most 0.6 m wide, a vehicle width (``w_min``) on one side and 10 cm or more on the other.
    That is a car that closing joined to the side of its neighbour 0.15–0.3 m away (mirrors
    and ghost returns in the gap: it is not empty); the neighbour's side is then a sliver
    the filter rejects on its own. The empty inside of a vehicle whose roof was not seen is
    a wide valley, not a cut. (ratio, left side) or None."""
    lo, hi = np.percentile(u, [0.5, 99.5])
    edges = np.arange(lo, hi + 0.05, 0.05)
    if len(edges) < 6:
        return None
    counts, _ = np.histogram(u, edges)
    reach, n = 12, len(counts)
    best = None
    for k in range(2, n - 2):
        cut = edges[k] + 0.025
        near, far = cut - lo, hi - cut
        if min(near, far) < 0.1 or max(near, far) < config.w_min:
            continue
        peak = min(counts[max(k - reach, 0):k].max(), counts[k + 1:k + 1 + reach].max())
        if peak <= 0 or counts[k] > 0.4 * peak:
            continue
        low = counts < 0.5 * peak
        a = k
        while a > 0 and low[a - 1]:
            a -= 1
        b = k
        while b < n - 1 and low[b + 1]:
            b += 1
        if b - a + 1 > reach:
            continue
        ratio = counts[k] / peak
        if best is None or ratio < best[0]:
            best = (float(ratio), u < cut)
    return best


def _may_split(fp: tuple, config: FilterConfig) -> bool:
    """Whether :func:`_split_wide` looks for a gap in a footprint ``(length, width, ...)``:
    wider or longer than one vehicle, or the ends of two vehicles side by side seen from the
    aisle (long vans nose out of their bays): two widths long and shallow."""
    length, width = fp[0], fp[1]
    return (width > config.w_max or length > config.l_max
            or (length >= 2 * config.w_min + 0.15 and width < config.end_pair_max_depth))


def _split_wide(xy: np.ndarray, idx: np.ndarray, config: FilterConfig, depth: int = 2,
                fp: tuple | None = None) -> list[np.ndarray]:
    """``idx`` as it is, or in pieces if its footprint is wider than ``w_max`` or longer than
    ``l_max`` and a gap crosses it: along each rectangle axis, the emptiest 5 cm slice in
    the middle 70 % (at most 15 % of the median slice's points) with ≥ ``w_min`` of
    footprint on either side; each side is tried again (``depth`` levels). A footprint two
    vehicle widths long and shallower than ``end_pair_max_depth`` (the ends of two vehicles
    side by side) is parted too, at a nearly empty slice (``end_pair_gap``): on levels of
    tune's ranges with 5.9–6.0 m vans and pickups only, 6 of 40 vehicles were merged this
    way, none after (found 28 → 38). ``fp``: the footprint of ``xy`` when already known;
    ``idx`` itself is returned when it stays whole."""
    if depth == 0 or len(xy) < 2 * config.n_min:
        return [idx]
    length, width, _, angle = fp if fp is not None else footprint(xy)
    too_big = width > config.w_max or length > config.l_max  # (else a pair of ends: _may_split)
    if not _may_split((length, width), config):
        return [idx]
    max_ratio = 0.15 if too_big else config.end_pair_gap
    a = np.radians(angle)
    best = None
    for axis in (np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])):
        u = xy @ axis
        lo, hi = np.percentile(u, [0.5, 99.5])
        if hi - lo < 2 * config.w_min:
            continue
        edges = np.arange(lo, hi + 0.05, 0.05)
        counts, _ = np.histogram(u, edges)
        mid = slice(int(0.15 * len(counts)), max(int(0.85 * len(counts)), int(0.15 * len(counts)) + 1))
        k = int(np.argmin(counts[mid])) + mid.start
        cut = edges[k] + 0.025
        if cut - lo < config.w_min or hi - cut < config.w_min:
            continue
        ratio = counts[k] / max(np.median(counts[counts > 0]), 1)
        if ratio <= max_ratio and (best is None or ratio < best[0]):
            best = (ratio, u < cut)
    if best is None and width > config.w_max:  # either axis: trimmed, the "width" may be the longer
        found = [g for g in (_gap_beside(xy @ np.array([np.cos(a), np.sin(a)]), config),
                             _gap_beside(xy @ np.array([-np.sin(a), np.cos(a)]), config)) if g]
        best = min(found, key=lambda g: g[0]) if found else None
    if best is None:
        return [idx]
    left = best[1]
    return (_split_wide(xy[left], idx[left], config, depth - 1)
            + _split_wide(xy[~left], idx[~left], config, depth - 1))


def _is_whole(stats: InstanceStats, config: FilterConfig) -> bool:
    """A piece confidently one whole vehicle (its long axis is the row's): passing the
    filter, ≥ 3.8 m long and 1.8 times as long as wide."""
    return stats.length >= 3.8 and stats.length >= 1.8 * stats.width and check(stats, config) is None


def _whole_vehicles(stats: list[InstanceStats], config: FilterConfig) -> tuple[list[int], np.ndarray, np.ndarray]:
    """(indices, centres (K, 2), long-axis yaws (K,)) of the pieces that are confidently whole
    vehicles (:func:`_is_whole`, ``n_min`` points or more): what the row's axis is read from."""
    whole = [k for k, s in enumerate(stats) if s.n_points >= config.n_min and _is_whole(s, config)]
    return (whole, np.array([stats[k].center_xy for k in whole]).reshape(-1, 2),
            np.array([stats[k].yaw_deg for k in whole]))


# an end face runs across its vehicle: its long side lies across the long axis the whole
# vehicles around share. Two pieces shaped like end views whose long sides lie within this of
# that axis (degrees), side by side, are the two halves of one vehicle cut along its length (a
# low scanner and 2 cm noise: a car seen as a U, cut down its middle into two 2.3 m × 1.0 m
# pieces, both taken for end views — two false vehicles for one car)
_HALVES_ALONG = 45.0
# ... at most this far apart across (m, between their rectangles)
_HALVES_GAP = 0.3


def _join_halves(xyz: np.ndarray, items: list[tuple[np.ndarray, float, InstanceStats]], ground: Plane,
                 config: FilterConfig) -> list[tuple[np.ndarray, float, InstanceStats]]:
    """Join two pieces shaped like end views (:func:`is_end_view`) that lie along the row's
    vehicles (:func:`_row_axis` of the whole ones) side by side, at most ``_HALVES_GAP``
    apart, when their union is one vehicle seen in full (it passes the filter and is no end
    view): the halves of a vehicle cut down its length. Nearest pair first."""
    st = [s for _, _, s in items]
    _, centres, yaws = _whole_vehicles(st, config)
    halves = []
    for k, s in enumerate(st):
        if not is_end_view(s, config):
            continue
        row = _row_axis(centres, yaws, np.asarray(s.center_xy))
        if row is not None and abs((s.yaw_deg - row + 90.0) % 180.0 - 90.0) < _HALVES_ALONG:
            halves.append(k)
    pairs = []
    for i, a in enumerate(halves):
        centre_a, (along, across) = _frame(st[a])
        for b in halves[i + 1:]:
            d = np.asarray(st[b].center_xy) - centre_a
            apart = abs(d @ across) - (st[a].width + st[b].width) / 2
            if apart <= _HALVES_GAP and abs(d @ along) <= (st[a].length + st[b].length) / 4:
                pairs.append((apart, a, b))
    used, out = set(), []
    for _, a, b in sorted(pairs):
        if a in used or b in used:
            continue
        idx = np.concatenate([items[a][0], items[b][0]])
        u = instance_stats(xyz.take(idx, axis=0), ground, config)
        if check(u, config) is None and not is_end_view(u, config):
            used |= {a, b}
            out.append((idx, max(items[a][1], items[b][1]), u))
    return out + [item for k, item in enumerate(items) if k not in used]


def _row_axis(centres: np.ndarray, yaws: np.ndarray, at: np.ndarray) -> float | None:
    """:func:`_row_yaw` of the whole vehicles within 10 m, else within 25 m: where a low
    scanner saw few vehicles whole, the other rows of the level share the axis (a ring seen
    from both aisles was three pieces; on the development sets 3 false instances fewer and
    2 vehicles more found than with 10 m alone)."""
    row = _row_yaw(centres, yaws, at)
    return _row_yaw(centres, yaws, at, radius=25.0) if row is None else row


def _part_across_row(xyz: np.ndarray, items: list[tuple[np.ndarray, float, InstanceStats]], ground: Plane,
                     rot: np.ndarray, config: FilterConfig) -> list[tuple[np.ndarray, float, InstanceStats]]:
    """Part a piece that holds two neighbours where their lower bodies leave a gap.

    Neighbours 0.15–0.4 m apart, joined through their mirrors, glass ghosts or the
    closing, can make one piece no wider than a van (a car and half its neighbour, seen
    at their ends from a low scanner: 2.9 m × 2.4 m), which no size bound refuses. Across
    the row (perpendicular to the axis most whole vehicles around share, :func:`_row_axis`)
    the returns of their lower bodies (:data:`~zvec_core.bev.BODY_BAND`, 0.3–0.85 m: below
    the mirrors and the glass) leave
    the gap between them empty; one car's do not — its bumper or its sides run across. A
    piece of 2 ``n_min`` points or more is cut at the widest run of 5 cm slices at least
    ``row_gap`` wide that hold almost none of its lower-body returns (≤ 0.2 %), with a
    fifth of them and 0.5 m on either side. The join that follows puts back one vehicle's
    two sides if they were parted (their union lies along the row, nothing between them).
    On the development sets (all seven) `row_gap` 0.05 / 0.1 / 0.15 / 0.2 m: found 683 /
    683 / 681 / 680 of 704 vehicles, false instances 15 each; without it 676 and 16."""
    st = [s for _, _, s in items]
    whole, centres, yaws = _whole_vehicles(st, config)

    def pieces(k: int) -> list:  # (reads the statistics above only: each piece in a thread)
        idx, score, stats = items[k]
        if stats.n_points >= 2 * config.n_min and stats.width >= 1.0:
            others = [i for i, w in enumerate(whole) if w != k]
            row = _row_axis(centres[others], yaws[others], np.asarray(stats.center_xy))
            cut = _row_gap_cut(xyz.take(idx, axis=0), ground, rot, row, config) if row is not None else None
            if cut is not None:
                return [(part, score, instance_stats(xyz.take(part, axis=0), ground, config))
                        for part in (idx[cut], idx[~cut])]
        return [items[k]]

    return [t for each in _in_threads(pieces, list(range(len(items)))) for t in each]


def _row_gap_cut(p: np.ndarray, ground: Plane, rot: np.ndarray, row: float, config: FilterConfig,
                 ) -> np.ndarray | None:
    """One side (mask of ``p``) of the widest empty lower-body gap across the row (angle
    ``row``, degrees) that :func:`_part_across_row` cuts at, or None."""
    h = ground.height(p)
    low = (h >= BODY_BAND[0]) & (h <= BODY_BAND[1])
    if low.sum() < config.n_min:
        return None
    a = np.radians(row + 90.0)
    u = (p @ rot) @ np.array([np.cos(a), np.sin(a)])
    ul = u[low]
    lo, hi = np.percentile(ul, [1, 99])
    edges = np.arange(lo, hi + 0.05, 0.05)
    if len(edges) < 6:
        return None
    counts = np.histogram(ul, edges)[0]
    empty = np.r_[False, counts <= max(1, int(0.002 * len(ul))), False]
    starts = np.flatnonzero(~empty[:-1] & empty[1:])  # runs of empty slices [start, stop)
    stops = np.flatnonzero(empty[:-1] & ~empty[1:])
    best = None
    for i, j in zip(starts, stops):
        width = (j - i) * 0.05
        at = (edges[i] + edges[j]) / 2
        share = np.mean(ul < at)
        if (width >= config.row_gap and min(share, 1 - share) >= 0.2 and at - lo >= 0.5 and hi - at >= 0.5
                and (best is None or width > best[0])):
            best = (width, at)
    return None if best is None else u < best[1]


def _row_yaw(centres: np.ndarray, yaws: np.ndarray, at: np.ndarray, radius: float = 10.0) -> float | None:
    """The long-axis angle (degrees, mod 180) most of the whole vehicles within ``radius`` of
    ``at`` share (``centres``/``yaws`` of confidently whole vehicles): the yaw with the most
    others within 15° of it, averaged over those; None if fewer than two agree. (A mean
    would be pulled by a skewed footprint.)"""
    near = np.linalg.norm(centres - at, axis=1) < radius if len(centres) else np.zeros(0, bool)
    y = yaws[near]
    if len(y) < 2:
        return None
    diff = np.abs((y[:, None] - y[None, :] + 90.0) % 180.0 - 90.0)
    support = (diff <= 15.0).sum(1)
    best = int(np.argmax(support))
    if support[best] < 2:
        return None
    a = np.radians(y[diff[best] <= 15.0] * 2.0)
    return float(np.degrees(np.arctan2(np.sin(a).mean(), np.cos(a).mean())) / 2.0)


# the shortest union of two pieces that _join_ends makes one vehicle (the shortest cars are
# 3.4 m; a ring seen from both aisles came in three pieces, two of them spanning 2.9 m of a
# 5.5 m vehicle). On the development sets 3.0 / 2.5 / 2.0 m: found 673 / 676 / 676 of 704,
# false instances 17 / 16 / 17 (at 2.0 two neighbours were joined)
_JOIN_MIN_LENGTH = 2.5


def _join_ends(xyz: np.ndarray, items: list[tuple[np.ndarray, float, InstanceStats]], ground: Plane,
               rot: np.ndarray, config: FilterConfig, bev: BEVImage | None = None,
               ) -> list[tuple[np.ndarray, float, InstanceStats]]:
    """Join two pieces of one vehicle seen at both ends with its middle unseen.

    A vehicle in a middle row is seen from its own aisle at one end and, over the low wall
    between the rows, from the far aisle at the other; its roof above the scanner and its
    sides behind its neighbours are not seen, so the two ends are two pieces, each
    vehicle-shaped enough to pass the filter. Two pieces (each of ``n_min`` points or more)
    are joined when the gap between them is at most ``join_max_gap``, their union passes
    the filter as a full view at least ``_JOIN_MIN_LENGTH`` long, it lies
    along the vehicles around it (its long axis within ``join_max_row_angle`` of the long
    axis most whole vehicles within 10 m share, else within 25 m — pieces passing the
    filter, ≥ 3.8 m long and 1.8 times as long as wide; two neighbours' ends side by side
    lie across the row)
    and the space between them is empty at body height: at most ``join_max_between`` of
    their points' count at 0.3–1.0 m (a vehicle's unseen middle holds no other returns;
    the low wall between two vehicles' ends does). Nearest pair first, again until none
    joins. ``items``: (point indices, score, stats) per piece, returned the same way (a
    joined piece's stats are its union's); ``bev`` (the raster of ``xyz``) finds the
    points near a union without a pass over the whole cloud."""
    from scipy.spatial import cKDTree

    items = list(items)
    st = [s for _, _, s in items]
    alive = [s.n_points >= config.n_min for s in st]
    xy_of, trees, boxes = {}, {}, {}

    def piece(k: int):
        if k not in boxes:
            xy = xyz.take(items[k][0], axis=0) @ rot
            xy_of[k] = xy[:: max(1, len(xy) // 1500)]
            boxes[k] = (column_min(xy), column_max(xy))
        return xy_of[k], boxes[k]

    def gap(a: int, b: int) -> float | None:
        if np.hypot(*np.subtract(st[a].center_xy, st[b].center_xy)) > config.l_max:
            return None
        (_, (lo_a, hi_a)), (xb, (lo_b, hi_b)) = piece(a), piece(b)
        if np.any(np.maximum(lo_a - hi_b, lo_b - hi_a) > config.join_max_gap):
            return None
        # (only b's points in a's box grown by the gap can be within it of a's)
        xb = xb[np.all((xb >= lo_a - config.join_max_gap) & (xb <= hi_a + config.join_max_gap), axis=1)]
        if not len(xb):
            return None
        if a not in trees:  # (built for the pieces a pair needs it of only)
            trees[a] = cKDTree(xy_of[a])
        d, _ = trees[a].query(xb, k=1, distance_upper_bound=config.join_max_gap)
        return float(d.min()) if np.isfinite(d.min()) else None

    pairs = {}
    live = [k for k in range(len(items)) if alive[k]]
    if len(live) >= 2:
        near = cKDTree(np.array([st[k].center_xy for k in live])).query_pairs(config.l_max)
        candidates = [tuple(sorted((live[i], live[j]))) for i, j in near]
        # (in threads: each pair's gap reads the two pieces only; the pieces' points, boxes and
        # trees are cached as they are first needed, the same whichever thread makes them)
        for ab, g in zip(candidates, _in_threads(lambda ab: gap(*ab), candidates)):
            if g is not None:
                pairs[ab] = g

    owner = np.full(len(xyz), -1, np.int32)
    for k, (idx, _, _) in enumerate(items):
        owner[idx] = k

    def between(a: int, b: int, u: InstanceStats) -> int:
        """Points of neither piece inside the union's rectangle at body height."""
        t = np.radians(u.yaw_deg)
        axes = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        half = np.hypot(u.length, u.width) / 2
        if bev is not None:
            lo = (np.asarray(u.center_xy) - half - bev.origin_xy) / bev.resolution
            hi = (np.asarray(u.center_xy) + half - bev.origin_xy) / bev.resolution
            h, w = bev.shape
            c0, r0 = np.clip(np.floor(lo).astype(int), 0, [w - 1, h - 1])
            c1, r1 = np.clip(np.ceil(hi).astype(int), 0, [w - 1, h - 1])
            rr, cc = np.mgrid[r0:r1 + 1, c0:c1 + 1]
            near = gather_csr(bev.indptr, bev.indices, (rr * w + cc).ravel())
        else:
            near = np.arange(len(xyz))
        near = near[(owner[near] != a) & (owner[near] != b)]
        rel = (xyz.take(near, axis=0) @ rot - np.asarray(u.center_xy)) @ axes
        hh = ground.height(xyz.take(near, axis=0))
        inside = ((np.abs(rel[:, 0]) <= u.length / 2) & (np.abs(rel[:, 1]) <= u.width / 2)
                  & (hh >= config.elevated_height - 0.2) & (hh <= 1.0))
        return int(np.count_nonzero(inside))

    tried: dict[tuple[int, int], bool] = {}
    union: dict[tuple[int, int], InstanceStats] = {}
    while True:
        whole = [k for k, s in enumerate(st) if alive[k] and _is_whole(s, config)]
        centres = np.array([st[k].center_xy for k in whole]).reshape(-1, 2)
        yaws = np.array([st[k].yaw_deg for k in whole])
        joined = None
        for (a, b), _ in sorted(pairs.items(), key=lambda t: t[1]):
            if tried.get((a, b)) is False:
                continue
            idx = np.concatenate([items[a][0], items[b][0]])
            if (a, b) not in union:  # a rough rectangle first: most pairs are far too big
                (_, _), (w, h), _ = cv2.minAreaRect(np.concatenate([piece(a)[0], piece(b)[0]]).astype(np.float32))
                if (max(w, h) > config.l_max + 0.5 or min(w, h) > config.w_max + 0.5
                        or max(w, h) < _JOIN_MIN_LENGTH):
                    tried[(a, b)] = False
                    continue
            u = union.get((a, b)) or instance_stats(xyz.take(idx, axis=0), ground, config)
            union[(a, b)] = u
            # a refusal for the shape or what lies between stands until a piece changes; for
            # the row it is asked again after each join (a joined vehicle joins the row)
            if (check(u, config) is not None or is_end_view(u, config) or u.length < _JOIN_MIN_LENGTH
                    or between(a, b, u) > config.join_max_between * len(idx)):
                tried[(a, b)] = False
                continue
            keep = [i for i, k in enumerate(whole) if k not in (a, b)]
            row = _row_axis(centres[keep], yaws[keep], np.array(u.center_xy))
            if row is None or abs((u.yaw_deg - row + 90.0) % 180.0 - 90.0) > config.join_max_row_angle:
                continue
            joined = (a, b, idx, u)
            break
        if joined is None:  # all but the pieces joined into another (small ones never take part)
            return [items[k] for k in range(len(items)) if alive[k] or st[k].n_points < config.n_min]
        a, b, idx, u = joined
        items[a] = (idx, max(items[a][1], items[b][1]), u)
        st[a] = u
        owner[items[b][0]] = a
        for cache in (xy_of, trees, boxes):
            cache.pop(a, None)
        alive[b] = False
        pairs = {k: v for k, v in pairs.items() if a not in k and b not in k}
        tried = {k: v for k, v in tried.items() if a not in k and b not in k}
        union = {k: v for k, v in union.items() if a not in k and b not in k}
        for c in range(len(items)):
            if c != a and alive[c] and (g := gap(min(a, c), max(a, c))) is not None:
                pairs[(min(a, c), max(a, c))] = g
