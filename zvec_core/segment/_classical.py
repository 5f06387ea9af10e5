"""Weight-free BEV vehicle segmentation (the default backend).

1. **Elevated mask**: pixels whose highest point is ≥ ``min_height`` above ground.
2. **Closing** with a disk of ``close_radius`` bridges the gaps between sparse returns
   (far from the scanner, returns can be 10–20 cm apart) but never a 0.4 m gap between
   neighbours (closing bridges at most 2r); **hole filling** closes roofs the scanner did
   not see (a 1.95 m van roof is above a 1.8 m scanner).
3. **Distance-transform watershed**: markers at the maxima of the Euclidean distance to the
   background, at least ``peak_min_distance`` apart and ``peak_min_depth`` inside the blob.
   Two cars touching in the image through stray returns are two ridges, so they split;
   a single car's long ridge may split too — on purpose.
4. **Merging**: pieces closer than ``merge_max_gap`` are merged, nearest first, while their
   union's minimum-area rectangle still fits one vehicle (``merge_max_length`` ×
   ``merge_max_width``) and they fill at least ``merge_min_fill`` of it. This puts back a
   car that the watershed or an occlusion shadow (a pillar, a neighbour) cut in two, and
   never joins two neighbours (side by side they are ≥ 3.9 m wide; nose to nose ≥ 8 m long).
"""

from __future__ import annotations

import heapq

import cv2
import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from skimage.feature import peak_local_max
from skimage.segmentation import watershed

from ..bev import BEVImage
from ..config import ClassicalSegmenterConfig
from . import InstanceMask


class ClassicalSegmenter:
    name = "classical"

    def __init__(self, config: ClassicalSegmenterConfig | None = None):
        self.config = config or ClassicalSegmenterConfig()

    def segment(self, bev: BEVImage) -> list[InstanceMask]:
        labels = self.label_image(bev)
        out = []
        # each label read inside its bounding box (a whole-image pass per label was 5 ms,
        # half the stage at 10 M points); the masks handed on are whole-image, as before
        for lab, box in enumerate(ndi.find_objects(labels), start=1):
            if box is None:
                continue
            sub = labels[box] == lab
            mask = np.zeros(labels.shape, bool)
            mask[box] = sub
            out.append(InstanceMask(mask, _fill_score(sub, (box[0].start, box[1].start)), self.name))
        return out

    def label_image(self, bev: BEVImage) -> np.ndarray:
        """(H, W) int32 instance labels (0 = none)."""
        cfg, res = self.config, bev.resolution
        height = np.nan_to_num(bev.height, nan=-np.inf)
        elevated = height >= cfg.min_height
        walls = wall_pixels(elevated, height, res, cfg)  # walls, pipes along walls
        elevated &= ~walls
        pillars = _pillars(bev, res, cfg)  # columns from the floor up, beside a car
        elevated &= ~pillars
        r = int(round(cfg.close_radius / res))
        closed = elevated.astype(np.uint8)
        if r > 0:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            closed = cv2.morphologyEx(closed, cv2.MORPH_CLOSE, kernel)
        closed = closed.astype(bool) & ~_gap_strips(elevated, closed.astype(bool), res, cfg)
        filled = _hull_fill(closed | _roof_holes(closed, res, cfg), res, cfg)
        blobs, n = ndi.label(filled, structure=np.ones((3, 3)))
        if n == 0:
            return np.zeros(bev.shape, np.int32)
        areas = np.bincount(blobs.ravel())
        small = areas * res * res < cfg.min_area
        small[0] = True
        blobs[small[blobs]] = 0
        fg = blobs > 0
        dist = distance_to_background(fg) * res
        peaks = peak_local_max(
            dist, min_distance=max(int(round(cfg.peak_min_distance / res)), 1),
            threshold_abs=cfg.peak_min_depth, labels=blobs, exclude_border=False,
        )
        markers = np.zeros(bev.shape, np.int32)
        markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
        # every blob gets at least one marker (thin blobs have no deep peak)
        has = np.zeros(n + 1, bool)
        has[blobs[tuple(peaks.T)]] = True
        missing = np.flatnonzero(~has[1:] & ~small[1:]) + 1
        if len(missing):
            pos = ndi.maximum_position(dist, blobs, missing)
            for k, p in enumerate(pos):
                markers[p] = len(peaks) + 1 + k
        pieces = watershed(-dist, markers, mask=fg).astype(np.int32)
        return refine_labels(pieces, bev, cfg, pillars=pillars, elevated=elevated, walls=walls)


def distance_to_background(mask: np.ndarray) -> np.ndarray:
    """(H, W) float64: each pixel's Euclidean distance (pixels) to the nearest pixel outside
    ``mask``, equal to ``scipy.ndimage.distance_transform_edt``'s, in a fifth of its time
    here (~15 ms against 75 ms at 1105 × 1325 px). OpenCV's exact transform (``DIST_MASK_PRECISE``,
    Felzenszwalb–Huttenlocher) finds the nearest background pixel, but its float32 distances
    are a few ulps off and equal distances may differ: each is the square root of a whole
    squared distance, so that is recovered (round(d²): its error, ~4·10⁻⁷ d², stays under a half
    while d < 1000 px; scipy's beyond) and its root taken in float64, as scipy does — the
    watershed's markers read ties. (A mask without background reads ~1.8·10¹⁹ there: scipy's
    own answer too.)"""
    d = cv2.distanceTransform(np.ascontiguousarray(mask, dtype=np.uint8), cv2.DIST_L2,
                              cv2.DIST_MASK_PRECISE).astype(np.float64)
    if d.max() >= 1000:
        return ndi.distance_transform_edt(mask)
    return np.sqrt(np.rint(d * d))


def wall_pixels(elevated: np.ndarray, height: np.ndarray, res: float, cfg: ClassicalSegmenterConfig,
                ) -> np.ndarray:
    """Pixels of walls (and pipes along them) in the elevated mask: long thin structures
    (:func:`_long_thin`) and the stretches of their lines seen only between vehicles
    (:func:`_wall_lines`). ``height``: the BEV height image, −inf where empty."""
    walls = _long_thin(elevated, res, cfg)
    return walls | _wall_lines(elevated, walls, height, res, cfg)


def refine_labels(pieces: np.ndarray, bev: BEVImage, cfg: ClassicalSegmenterConfig, *,
                  pillars: np.ndarray | None = None, elevated: np.ndarray | None = None,
                  walls: np.ndarray | None = None) -> np.ndarray:
    """What every backend does to its instance labels (H, W; 0 = none): pieces of one vehicle
    merged (:func:`_merge`: the watershed's cuts, a SAM 3 mask split at a tile seam or at a
    roofless waist), strays given to the neighbour their own returns join
    (:func:`_reassign_strays`), a lower body that two instances cut made one instance
    (:func:`_unite_bodies`), pillars and walls taken out (closing and hull filling, or a
    mask, must not give a pillar or the wall a nose touches to a car: :func:`wall_pixels`).
    ``pillars``, ``elevated`` and ``walls`` when the caller has them."""
    res = bev.resolution
    if pillars is None:
        pillars = _pillars(bev, res, cfg)
    if walls is None:
        height = np.nan_to_num(bev.height, nan=-np.inf)
        walls = wall_pixels(height >= cfg.min_height, height, res, cfg)
    labels = _merge(pieces, res, cfg)
    if cfg.reassign_strays or cfg.unite_bodies:
        if bev.body_count is not None:
            body = bev.body_count > 0
        else:
            body = elevated if elevated is not None else np.nan_to_num(bev.height, nan=-np.inf) >= cfg.min_height
        body = body & ~pillars
        if cfg.reassign_strays:
            labels = _reassign_strays(labels, body)
        if cfg.unite_bodies:
            labels = _unite_bodies(labels, body, bev.count > 0, res)
    labels[pillars | walls] = 0
    return labels


def _tally(labels: np.ndarray, body: np.ndarray):
    """The connected pieces of ``body`` inside instances (8-connected) and how many pixels
    of each piece each instance holds: (pieces image, piece count n, label count m, the
    pieces' mask, each such pixel's piece × m + label, the distinct pairs, their counts)."""
    pieces, n = ndi.label(body & (labels > 0), structure=np.ones((3, 3)))
    m = int(labels.max()) + 1
    sel = pieces > 0
    pair = pieces[sel].astype(np.int64) * m + labels[sel]
    keys, counts = np.unique(pair, return_counts=True)
    return pieces, n, m, sel, pair, keys, counts


def _most(group: np.ndarray, member: np.ndarray, counts: np.ndarray, size: int) -> np.ndarray:
    """For each group id below ``size``, the member with the largest count (0 where the
    group has none): the last of each group when sorted by count."""
    out = np.zeros(size, np.int64)
    o = np.lexsort((counts, group))
    out[group[o]] = member[o]
    return out


def _reassign_strays(labels: np.ndarray, body: np.ndarray) -> np.ndarray:
    """Give each stray part of an instance to the neighbour its own returns join it to.

    Closing bridges the 0.15–0.3 m between neighbours, so the side of a car seen through
    the gap beside it — a thin line of returns, continuous with its own end at the corner
    — can end in the instance of the car beside it. In the returns of the lower body
    (``body``: pixels with returns at :data:`~zvec_core.bev.BODY_BAND` heights, below the
    mirrors and the glass whose ghosts bridge the gap; not closed) the side is one piece
    with its own end and none with its neighbour. So each connected piece of ``body`` that
    lies in several instances is, in each instance whose own largest piece it is not,
    given to the instance it belongs to most — only where that instance's largest piece it
    is (the body of a car, not a fragment). An instance's largest piece never moves, so two
    neighbours joined through their lower bodies stay as the segmenter left them."""
    pieces, n, m, sel, pair, keys, counts = _tally(labels, body)
    if n < 2:
        return labels
    piece_of, lab_of = keys // m, keys % m
    # each label's largest piece, and each piece's label holding most of it
    main_piece = _most(lab_of, piece_of, counts, m)
    owner = _most(piece_of, lab_of, counts, n + 1)
    go = (owner[piece_of] != lab_of) & (main_piece[lab_of] != piece_of) & (main_piece[owner[piece_of]] == piece_of)
    if not go.any():
        return labels
    out = labels.copy()
    hit = np.zeros(labels.shape, bool)
    hit[sel] = go[np.searchsorted(keys, pair)]
    dest = np.zeros(labels.shape, np.int64)
    dest[hit] = owner[pieces[hit]]
    # the rest of each stray (its returns above the body band, the closing's fill) goes
    # with it: every pixel of the instance nearer to a moved piece than to what stays
    boxes = ndi.find_objects(labels)
    for lab in np.unique(labels[hit]):
        box = boxes[lab - 1]
        region = labels[box] == lab
        gone = hit[box] & region
        kept = sel[box] & region & ~gone
        if not kept.any():
            continue
        d_gone, (iy, ix) = ndi.distance_transform_edt(~gone, return_indices=True)
        d_kept = ndi.distance_transform_edt(~kept)
        take = region & (d_gone < d_kept)
        sub = out[box]
        sub[take] = dest[box][iy[take], ix[take]]
    return out


def _unite_bodies(labels: np.ndarray, body: np.ndarray, returns: np.ndarray, res: float, share: float = 0.25,
                  min_pixels: int = 15, own_share: float = 0.5,
                  max_size: tuple[float, float] = (2.6, 6.5)) -> np.ndarray:
    """Give each lower body that two instances cut an instance of its own.

    A car seen only at its end and through the gaps beside it (a low scanner never sees the
    roof) is a U of returns; the watershed's pieces of neighbouring U's can cross the car
    rather than the gap, leaving an instance of one car's right half and its neighbour's
    left half. The lower body (``body``: pixels with returns at
    :data:`~zvec_core.bev.BODY_BAND` heights, not closed) of each car is one connected piece,
    joined to its neighbour's only where they touch. A piece is *cut* when two instances
    each hold ≥ ``share`` of it (and ≥ ``min_pixels``), it is under ``own_share`` of the
    lower body of one of them at least (an instance that is mostly something else), and
    that instance is mixed: the piece is minor in two instances, or the instance holds
    parts of two such pieces. On the development sets (tune's ranges with scanners at
    1.3–1.5 m, two and four rows, and the 0.15–0.2 m gaps), 36 of the 40 pieces two
    instances shared held one vehicle; each of the other 4 (two neighbours split where they
    touch) held ≥ 60 % of both its instances' lower bodies. Acting on every piece minor in
    one instance found more there but made a false vehicle of a middle-row vehicle's far
    end, which a small fragment shared with the vehicle's own instance (that fragment the
    filter rejects). A cut piece no larger than one vehicle (its rectangle
    within ``max_size`` m) becomes a new instance; the instances it was cut from keep their
    largest uncut lower body; every other pixel of theirs grows from the nearest of these
    through pixels with ``returns`` (a car's upper part is joined to its own lower body, not
    across the empty gap to its neighbour's), and what that leaves (closing's fill) goes to
    the nearest grown pixel. Labels stay 1…K."""
    comps, n, m, _, _, keys, counts = _tally(labels, body)
    if n < 1:
        return labels
    comp_of, lab_of = keys // m, keys % m
    size = np.bincount(comp_of, weights=counts, minlength=n + 1)
    holds = (counts >= share * size[comp_of]) & (counts >= min_pixels)
    # a piece that each of its holders has most of its own lower body in is two neighbours
    # split where they touch (on the development sets 4 of 4 such pieces held two vehicles)
    body_of = np.bincount(lab_of, weights=counts, minlength=m)
    minor = holds & (counts < own_share * body_of[lab_of])
    shared = ((np.bincount(comp_of[holds], minlength=n + 1) >= 2)
              & (np.bincount(comp_of[minor], minlength=n + 1) >= 1))
    # … and mixed: minor in two instances, or in one that holds parts of two such pieces
    cand = holds & shared[comp_of]
    pieces_of = np.bincount(lab_of[cand], minlength=m)
    mixed = minor & cand & (pieces_of[lab_of] >= 2)
    cut = np.flatnonzero(shared & ((np.bincount(comp_of[minor & cand], minlength=n + 1) >= 2)
                                   | (np.bincount(comp_of[mixed], minlength=n + 1) >= 1)))
    if len(cut) == 0:
        return labels
    boxes = ndi.find_objects(comps)
    new = []
    for c in cut:
        yx = _row_ends(np.argwhere(comps[boxes[c - 1]] == c)).astype(np.float32)
        (_, _), (w, h), _ = cv2.minAreaRect(yx)
        if min(w, h) * res <= max_size[0] and max(w, h) * res <= max_size[1]:
            new.append(c)
    if not new:
        return labels
    touched = np.unique(lab_of[np.isin(comp_of, new)])
    region = np.isin(labels, touched)
    # what each instance it was cut from keeps: its largest lower body that is not cut
    seeds = np.zeros(labels.shape, np.int64)
    is_cut = np.zeros(n + 1, bool)
    is_cut[new] = True
    stays = ~is_cut[comp_of] & np.isin(lab_of, touched)
    main = _most(lab_of[stays], comp_of[stays], counts[stays], m)
    kept_body = region & (comps > 0) & (main[labels] == comps)
    seeds[kept_body] = labels[kept_body]
    fresh = region & is_cut[comps]
    ids = np.zeros(n + 1, np.int64)
    ids[new] = m + np.arange(len(new))
    seeds[fresh] = ids[comps[fresh]]
    if not (seeds > 0).any():
        return labels
    box = ndi.find_objects(region.astype(np.int32))[0]
    sub_seeds = seeds[box]
    grown = watershed(np.zeros(sub_seeds.shape), sub_seeds.astype(np.int32),
                      mask=region[box] & (returns[box] | (sub_seeds > 0)))
    _, (iy, ix) = ndi.distance_transform_edt(grown == 0, return_indices=True)
    out = labels.copy()
    sub = out[box]
    r = region[box]
    sub[r] = grown[iy[r], ix[r]]
    used = np.unique(out[out > 0])
    lut = np.zeros(int(out.max()) + 1, np.int32)
    lut[used] = np.arange(1, len(used) + 1)
    return lut[out]


def _gap_strips(elevated: np.ndarray, closed: np.ndarray, res: float,
                cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """What closing bridged that is the gap between two neighbours, to be cut open again:
    connected runs of bridged pixels (empty in the scan, filled by closing) at least
    ``gap_min_length`` long and no wider than the closing can bridge. Sparse returns leave
    small holes, and a scan line's gap across a roof that is cut by mistake is merged back
    (its pieces fit one vehicle); two neighbours side by side never are."""
    out = np.zeros(closed.shape, bool)
    if cfg.gap_min_length <= 0:
        return out
    bridged = closed & ~elevated
    labels, n = ndi.label(bridged)
    long_px = cfg.gap_min_length / res
    wide_px = 2 * cfg.close_radius / res + 2
    boxes = ndi.find_objects(labels)
    # (a run spanning k pixels holds k of them at least: the few large enough are looked at)
    for lab in np.flatnonzero(np.bincount(labels.ravel(), minlength=n + 1)[1:] >= 0.7 * long_px) + 1:
        box = boxes[lab - 1]
        if box is None or max(box[0].stop - box[0].start, box[1].stop - box[1].start) < 0.7 * long_px:
            continue
        sub = labels[box] == lab
        pts = _outline_xy(sub)
        (_, _), (w, h), _ = cv2.minAreaRect(pts)
        if max(w, h) + 1 >= long_px and min(w, h) + 1 <= wide_px:
            out[box] |= sub
    return out


def _roof_holes(mask: np.ndarray, res: float, cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """Holes of ``mask`` that could be one unseen roof: area ≤ ``max_hole_area`` and a
    footprint that fits one vehicle (the walls' hole is the whole level; the hole of two
    neighbours whose facing sides were hidden is two vehicles wide) and is not a long
    narrow strip (the 0.4 m gap between neighbours, closed at its ends by their wheels)."""
    holes, n = ndi.label(ndi.binary_fill_holes(mask) & ~mask)
    out = np.zeros(mask.shape, bool)
    if n == 0:
        return out
    area = np.bincount(holes.ravel()) * res * res
    for lab, box in enumerate(ndi.find_objects(holes), start=1):
        if box is None or area[lab] > cfg.max_hole_area:
            continue
        sub = holes[box] == lab
        pts = _outline_xy(sub)
        if len(pts) >= 3:
            (_, _), (w, h), _ = cv2.minAreaRect(pts)
            length, wide = (max(w, h) + 1) * res, (min(w, h) + 1) * res
            if length > cfg.merge_max_length or wide > cfg.merge_max_width:
                continue
            if wide < cfg.min_roof_width and length > cfg.min_roof_width:
                continue  # a long narrow hole is the gap between two neighbours
        out[box] |= sub
    return out


def _hull_fill(mask: np.ndarray, res: float, cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """Blobs that fit one vehicle's footprint become their convex hull: a van whose roof
    the scanner could not see is an open outline (its far side hidden), not a ring."""
    labels, n = ndi.label(mask, structure=np.ones((3, 3)))
    out = mask.copy()
    for lab, box in enumerate(ndi.find_objects(labels), start=1):
        if box is None:
            continue
        sub = labels[box] == lab
        pts = _outline_xy(sub, np.int32)
        if len(pts) < 3:
            continue
        (_, _), (w, h), _ = cv2.minAreaRect(pts.astype(np.float32))
        if (max(w, h) + 1) * res > cfg.merge_max_length or (min(w, h) + 1) * res > cfg.merge_max_width:
            continue
        hull = np.zeros(sub.shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
        out[box] |= hull.astype(bool)
    return out


def _long_thin(mask: np.ndarray, res: float, cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """Pixels of long thin structures: what an opening of ``open_radius`` removes (from the
    mask closed by ``thin_close_radius``), where the removed part is longer than any vehicle
    (walls, pipes and cable runs along them) — and of such a part only its straight runs
    longer than a vehicle along its own axis or across it (:func:`_straight_runs`): a car
    whose nose touches the wall, its outline thin where the roof was not seen, is one thin
    part with the wall, and must not go with it."""
    r = int(round(cfg.open_radius / res))
    if r <= 0 or not mask.any():
        return np.zeros(mask.shape, bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    solid = mask.astype(np.uint8)
    rc = int(round(cfg.thin_close_radius / res))
    if rc > 0:  # a sparse vehicle's speckle is a solid footprint, not thin (a wall stays a line)
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rc + 1, 2 * rc + 1))
        solid = cv2.morphologyEx(solid, cv2.MORPH_CLOSE, disk)
    thin = mask & ~cv2.morphologyEx(solid, cv2.MORPH_OPEN, kernel).astype(bool)
    labels, n = ndi.label(thin, structure=np.ones((3, 3)))
    out = np.zeros(mask.shape, bool)
    boxes = ndi.find_objects(labels)
    # (a part spanning k pixels holds k of them at least: the few large enough are looked at)
    for lab in np.flatnonzero(np.bincount(labels.ravel(), minlength=n + 1)[1:] * res > cfg.merge_max_length) + 1:
        box = boxes[lab - 1]
        if box is None:
            continue
        extent = max(box[0].stop - box[0].start, box[1].stop - box[1].start) * res
        if extent <= cfg.merge_max_length:
            continue
        sub = labels[box] == lab
        pts = _outline_xy(sub)
        (_, _), (w, h), angle = cv2.minAreaRect(pts)
        if (max(w, h) + 1) * res > cfg.merge_max_length:
            length = int(round(cfg.merge_max_length / res))
            runs = _straight_runs(sub, angle, length)
            if not runs.any():  # the rectangle tilted by what hangs off the wall: its line's own angle
                line = _strongest_line(sub, length)
                if line is not None:
                    runs = _straight_runs(sub, line, length)
            out[box] |= runs
    return out


def _strongest_line(sub: np.ndarray, votes: int) -> float | None:
    """Angle (degrees, image x towards y, as :func:`cv2.minAreaRect` gives) of the straight
    line through the most pixels of ``sub`` (standard Hough transform, 1 px × 1°), if at
    least ``votes`` pixels lie on it; else None. A wall's free stretch with the corner of a
    vehicle's outline hanging off one end has a rectangle tilted by several degrees, along
    which no straight run of a vehicle's length lies (the middle wall of a four-row layout,
    noses on it: 7° on a development set); its line does not tilt."""
    lines = cv2.HoughLines(sub.astype(np.uint8), 1, np.pi / 180.0, votes)
    if lines is None or len(lines) == 0:
        return None
    theta = float(lines[0][0][1])  # the line's normal; OpenCV sorts by votes, most first
    return float(np.degrees(theta)) - 90.0


def _wall_lines(mask: np.ndarray, walls: np.ndarray, height: np.ndarray, res: float,
                cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """Pixels of ``mask`` on the line of a wall found by :func:`_long_thin` (``walls``) but
    not found there: the same line, as thick, and no higher than the wall's top (+10 cm).
    The low wall between the halves of a middle double row is seen only in the gaps
    between the vehicles in front of it — short stretches, each shorter than a vehicle,
    each joined to the nose beside it by closing; the long free stretch at the row's end
    gives its line. A vehicle's pixels above the wall's top stay. Only straight stretches
    (at most 0.35 m either side of their line) longer than ``merge_max_length`` count."""
    out = np.zeros(mask.shape, bool)
    if not walls.any():
        return out
    rows, cols = np.nonzero(mask)
    pix = np.stack([cols, rows], 1).astype(np.float64)
    top_of = height[rows, cols]
    for r, c in _lines_of(walls, int(round(cfg.merge_max_length / res))):
        if len(r) < 20:
            continue
        pts = np.stack([c, r], 1).astype(np.float64)
        centre = pts.mean(0)
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        along = (pts - centre) @ vt[0]
        if (along.max() - along.min()) * res < cfg.merge_max_length:
            continue
        half = np.percentile(np.abs((pts - centre) @ vt[1]), 97) + 1.0
        if half * res > 0.35:  # not a line
            continue
        top = float(np.median(height[pts[:, 1].astype(int), pts[:, 0].astype(int)]))
        on = (np.abs((pix - centre) @ vt[1]) <= half) & (top_of <= top + 0.1)
        out[rows[on], cols[on]] = True
    return out


def _lines_of(walls: np.ndarray, length: int):
    """(rows, cols) of each straight stretch of ``walls``: the straight runs of ``length``
    pixels of each connected part along either axis of its rectangle, apart — two walls
    meeting at a corner (an L, or a U with the walls either side) are two or three lines."""
    labels, _ = ndi.label(walls, structure=np.ones((3, 3)))
    for lab, box in enumerate(ndi.find_objects(labels), start=1):
        if box is None:
            continue
        sub = labels[box] == lab
        r, c = np.nonzero(sub)
        if len(r) < 20:
            continue
        (_, _), (_, _), angle = cv2.minAreaRect(np.stack([c, r], 1).astype(np.float32))
        for run in _axis_runs(sub, angle, length):
            arms, _ = ndi.label(run, structure=np.ones((3, 3)))
            for k, arm in enumerate(ndi.find_objects(arms), start=1):
                r, c = np.nonzero(arms[arm] == k)
                yield r + box[0].start + arm[0].start, c + box[1].start + arm[1].start


def _line_kernel(length: int, angle: float) -> np.ndarray:
    """A one-pixel line of ``length`` at ``angle`` (degrees, image x towards y). Along an
    image axis — walls mostly are — it is a 1 × L rectangle, which OpenCV's morphology runs
    in time independent of L (a tilted line costs L operations per pixel)."""
    a = angle % 180.0
    if min(a, 180.0 - a) < 1.0:
        return np.ones((1, length), np.uint8)
    if abs(a - 90.0) < 1.0:
        return np.ones((length, 1), np.uint8)
    t = np.radians(angle)
    kernel = np.zeros((length | 1, length | 1), np.uint8)
    c, half = (length | 1) // 2, (length - 1) / 2
    p0 = (int(round(c - half * np.cos(t))), int(round(c - half * np.sin(t))))
    p1 = (int(round(c + half * np.cos(t))), int(round(c + half * np.sin(t))))
    cv2.line(kernel, p0, p1, 1, 1)
    return kernel


def _straight_runs(sub: np.ndarray, angle: float, length: int) -> np.ndarray:
    """Pixels of ``sub`` on a straight run of ``length`` pixels at ``angle`` or ``angle``
    + 90° (the two axes of its rectangle: a wall and a wall meeting it) — breaks of up to 5
    pixels along the run bridged (a wall's scan shadows) — each thickened by one pixel
    within ``sub``."""
    a, b = _axis_runs(sub, angle, length)
    return a | b


def _axis_runs(sub: np.ndarray, angle: float, length: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_straight_runs` along ``angle`` and along ``angle`` + 90°, apart."""
    img = np.pad(sub.astype(np.uint8), length)
    out = []
    for a in (angle, angle + 90.0):
        bridged = cv2.morphologyEx(img, cv2.MORPH_CLOSE, _line_kernel(7, a))
        opened = cv2.morphologyEx(bridged, cv2.MORPH_OPEN, _line_kernel(length, a))
        keep = cv2.dilate(opened[length:-length, length:-length], np.ones((3, 3), np.uint8))
        out.append(keep.astype(bool) & sub)
    return out[0], out[1]


# a pillar's faces found apart from a larger group of columns: 20 pixels or more, and an L
# (two faces) at least 0.2 m across its rectangle's narrow side — a stretch of a sparsely
# seen van's side, broken into pieces a metre long, is a line (on a development set two
# vans were cut in two where such stretches were taken for pillars)
_PILLAR_MIN_PIECE = 20
_PILLAR_MIN_ACROSS = 0.2


def _pillars(bev: BEVImage, res: float, cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """Pixels of pillars (and other free-standing columns): pixels whose points reach
    ``pillar_height`` with a mean height 8 % or more below it (points down the column —
    half of it hidden by a car beside it — not a flat roof), in a group no larger than
    ``pillar_max_size`` across (the pixels closed by one first, joining a pillar's broken
    faces; in a closed group too large, its own unclosed L-shaped groups: a pillar the closing
    joined to a van's end beside it, see ``_PILLAR_MIN_PIECE``). From the
    aisle a pillar shows one or two faces: a short line or an L of such pixels, where a
    van's side is a line of them as long as the van. Returned grown by one pixel."""
    if cfg.pillar_max_size <= 0:
        return np.zeros(bev.shape, bool)
    top = np.nan_to_num(bev.height, nan=-np.inf)
    mean = np.nan_to_num(bev.mean_height, nan=np.inf)
    raw = (top >= cfg.pillar_height) & (mean < 0.92 * top)
    column = cv2.morphologyEx(raw.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    labels, n = ndi.label(column, structure=np.ones((3, 3)))
    out = np.zeros(bev.shape, bool)
    limit = cfg.pillar_max_size / res
    for lab, box in enumerate(ndi.find_objects(labels), start=1):
        if box is None:
            continue
        sub = labels[box] == lab
        if max(box[0].stop - box[0].start, box[1].stop - box[1].start) <= limit:
            if sub.sum() >= 4:
                out[box] |= sub
            continue
        # too large: the closing may have joined a pillar to the columns of a tall vehicle's
        # end beside it (a van's roof, ghosts below it, reads as columns); its own pixels,
        # unclosed, are a group of their own
        parts, _ = ndi.label(sub & raw[box], structure=np.ones((3, 3)))
        for k, pbox in enumerate(ndi.find_objects(parts), start=1):
            if pbox is None:
                continue
            piece = parts[pbox] == k
            if (piece.sum() < _PILLAR_MIN_PIECE
                    or max(pbox[0].stop - pbox[0].start, pbox[1].stop - pbox[1].start) > limit):
                continue
            (_, _), (w, h), _ = cv2.minAreaRect(_outline_xy(piece))
            if (min(w, h) + 1) * res >= _PILLAR_MIN_ACROSS:  # two faces, an L: not a stretch of a side
                out[box][pbox] |= piece
    if out.any():
        out = cv2.dilate(out.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return out


def _outline_xy(mask: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(x, y) of the pixels of ``mask`` that hold its convex hull (:func:`_row_ends`): what
    ``cv2.minAreaRect`` and ``cv2.convexHull`` are given."""
    return _row_ends(np.argwhere(mask))[:, ::-1].astype(dtype)


def _row_ends(rc: np.ndarray) -> np.ndarray:
    """Of pixels (row, column) in row-major order (as ``np.argwhere`` gives them), the first
    and the last of each row: every vertex of their convex hull is one (a pixel between two
    of its row lies on the segment that joins them), so the hull and the minimum-area
    rectangle of these few are those of all (OpenCV's hull is the dearest part of both)."""
    if len(rc) < 3:
        return rc
    change = rc[1:, 0] != rc[:-1, 0]  # (between i and i + 1)
    keep = np.ones(len(rc), bool)
    keep[1:-1] = change[:-1] | change[1:]  # the first of its row, or the last
    return rc[keep]


def _fill_score(mask: np.ndarray, origin: tuple[int, int] = (0, 0)) -> float:
    """Share of the mask's minimum-area rectangle it fills; ``origin``: the (row, column) of
    the mask's first pixel in the image (the rectangle is fitted in image coordinates)."""
    pts = (_row_ends(np.argwhere(mask)) + origin)[:, ::-1].astype(np.float32)
    if len(pts) < 3:
        return 0.0
    (_, _), (w, h), _ = cv2.minAreaRect(pts)
    return float(min(1.0, mask.sum() / max((w + 1) * (h + 1), 1.0)))


class _Piece:
    __slots__ = ("label", "hull", "area")

    def __init__(self, label, hull, area):
        self.label, self.hull, self.area = label, hull, area


def _shared_boundaries(labels: np.ndarray) -> dict[tuple[int, int], int]:
    """Length (in pixel adjacencies, 8-neighbourhood) of the boundary between touching labels."""
    keys = []
    h, w = labels.shape
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = labels[: h - dy, max(0, -dx) : w - max(0, dx)]
        b = labels[dy:, max(0, dx) : w - max(0, -dx) if dx < 0 else w]
        b = b[:, : a.shape[1]]
        sel = (a != b) & (a > 0) & (b > 0)
        lo, hi = np.minimum(a[sel], b[sel]), np.maximum(a[sel], b[sel])
        keys.append(lo.astype(np.int64) * (int(labels.max()) + 1) + hi)
    if not keys:
        return {}
    k, c = np.unique(np.concatenate(keys), return_counts=True)
    m = int(labels.max()) + 1
    return {(int(x // m), int(x % m)): int(n) for x, n in zip(k, c)}


def _merge(pieces: np.ndarray, res: float, cfg: ClassicalSegmenterConfig) -> np.ndarray:
    """Merge watershed pieces that still fit one vehicle.

    Touching pieces go first, longest shared boundary first (pieces of one car share a
    long cut; two cars joined by stray returns share a short bridge); then separate
    pieces, nearest first, up to ``merge_max_gap``. A merge happens only if the union's
    minimum-area rectangle fits one vehicle and is filled enough.
    """
    flat = pieces.ravel()
    order = np.argsort(flat, kind="stable")
    labs, start, count = np.unique(flat[order], return_index=True, return_counts=True)
    width = pieces.shape[1]
    items: dict[int, _Piece] = {}
    for lab, s0, c in zip(labs, start, count):
        if lab == 0:
            continue
        idx = order[s0 : s0 + c]
        pts = _row_ends(np.stack([idx // width, idx % width], 1))[:, ::-1].astype(np.float32)
        hull = cv2.convexHull(pts).reshape(-1, 2) if len(pts) >= 3 else pts
        items[int(lab)] = _Piece(int(lab), hull, int(c))
    if len(items) < 2:
        return pieces
    max_gap = cfg.merge_max_gap / res
    reach = cfg.merge_max_length / res + max_gap
    parent = {lab: lab for lab in items}
    shared = _shared_boundaries(pieces)
    neighbours: dict[int, set[int]] = {lab: set() for lab in items}
    for a, b in shared:
        neighbours[a].add(b)
        neighbours[b].add(a)

    def width_of(hull: np.ndarray) -> float:
        if len(hull) < 3:
            return res
        (_, _), (w, h), _ = cv2.minAreaRect(hull.astype(np.float32))
        return (min(w, h) + 1) * res

    def fits(a: _Piece, b: _Piece) -> bool:
        pts = np.concatenate([a.hull, b.hull]).astype(np.float32)
        (_, _), (w, h), _ = cv2.minAreaRect(pts)
        length, wide = (max(w, h) + 1) * res, (min(w, h) + 1) * res
        fill = (a.area + b.area) / max((w + 1) * (h + 1), 1.0)
        if not (length <= cfg.merge_max_length and wide <= cfg.merge_max_width
                and fill >= cfg.merge_min_fill):
            return False
        # up to a car's width anything goes; wider, end to end (one vehicle cut across) the
        # union is as wide as its wider piece, side by side it is wider — allowed only for
        # two slivers (the sides of a van whose roof was not seen)
        if wide <= cfg.merge_free_width:
            return True
        wa, wb = width_of(a.hull), width_of(b.hull)
        return wide <= max(wa, wb) + cfg.merge_max_widen or max(wa, wb) < cfg.merge_sliver_width

    def gap(a: _Piece, b: _Piece) -> float:  # (hulls of tens of vertices: all pairs beat a KD-tree)
        return float(cdist(a.hull, b.hull).min())

    def key(a: int, b: int) -> tuple[int, float]:
        k = shared.get((min(a, b), max(a, b)), 0)
        return (0, -float(k)) if k else (1, gap(items[a], items[b]))

    heap: list[tuple[int, float, int, int]] = []
    for (a, b) in shared:
        heapq.heappush(heap, (*key(a, b), a, b))
    labs_list = list(items)
    # each piece's hull centre and whether it is still a piece of its own (not merged into
    # another), in label order
    centres = np.array([items[lab].hull.mean(axis=0) for lab in labs_list])
    alive = np.ones(len(labs_list), bool)
    slot = {lab: i for i, lab in enumerate(labs_list)}
    tree = cKDTree(centres)
    for i, j in tree.query_pairs(reach):
        a, b = labs_list[i], labs_list[j]
        if (min(a, b), max(a, b)) not in shared:
            g = gap(items[a], items[b])
            if g <= max_gap:
                heapq.heappush(heap, (1, g, a, b))
    while heap:
        stage, k, la, lb = heapq.heappop(heap)
        a, b = items[la], items[lb]
        if not (alive[slot[la]] and alive[slot[lb]]) or (stage, k) != key(la, lb) or not fits(a, b):
            continue
        a.hull = cv2.convexHull(np.concatenate([a.hull, b.hull]).astype(np.float32)).reshape(-1, 2)
        a.area += b.area
        alive[slot[lb]] = False
        parent[lb] = la
        for c in neighbours.pop(lb):  # b's boundaries become a's
            if c == la or not alive[slot[c]]:
                continue
            pab = (min(lb, c), max(lb, c))
            pac = (min(la, c), max(la, c))
            shared[pac] = shared.get(pac, 0) + shared.pop(pab, 0)
            neighbours[la].add(c)
            neighbours[c].discard(lb)
            neighbours[c].add(la)
        neighbours[la].discard(lb)
        centre = a.hull.mean(axis=0)
        centres[slot[la]] = centre
        near = alive & (np.hypot(*(centres - centre).T) <= reach)
        near[slot[la]] = False
        for i in np.flatnonzero(near):
            st, kk = key(la, labs_list[i])
            if st == 0 or kk <= max_gap:
                heapq.heappush(heap, (st, kk, la, labs_list[i]))

    def root(lab: int) -> int:
        while parent[lab] != lab:
            lab = parent[lab]
        return lab

    lut = np.zeros(int(pieces.max()) + 1, np.int32)
    roots = sorted({root(lab) for lab in items})
    renumber = {r: k + 1 for k, r in enumerate(roots)}
    for lab in items:
        lut[lab] = renumber[root(lab)]
    return lut[pieces]
