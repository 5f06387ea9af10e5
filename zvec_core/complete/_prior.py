"""The weight-free vehicle-prior completer (default backend, CPU).

Works in the canonical frame (Y up, X along the vehicle, Z across it, unit extent) and
adds points only where the surface was not observed:

1. **Symmetry plane** z = z₀, estimated from the partial itself: the candidate whose
   mirror image best overlaps the observation (median of mirrored points' nearest-
   neighbour distances, only points away from the candidate voting — robust to the part
   that has no counterpart, such as a side seen alone). A view that stops across the roof
   at the roof's full height, fallen off to a shoulder at its other edge, is the half beyond
   the centre line (:func:`crown_edge`): the plane is at that edge (a flat roof mirrors onto
   itself about any plane within it, so the mirror search cannot tell). A mirror image
   narrower than any vehicle of the view's length (:func:`too_narrow`) is no evidence: the
   plane lay inside one half. Without symmetric evidence (residual above
   ``symmetry_max_residual`` plus half the observed spacing), a side seen alone takes the
   plane from its end faces where they were seen across (:func:`end_face_plane`); else
   the plane starts half a typical width inward from the side panel seen
   (:func:`side_panel_edge`) and the body fit places it.
2. **Parametric body** (:mod:`._body`): roof line, cross-section, width, ends and wheels
   fitted to the observation by robust least squares, with the ground plane when the
   pipeline knows it; an end never seen is extended to the length the far wheel gives
   (seen from one end, a tyre often shows through the gap beside the vehicle; the end is
   then closed) or else a typical length for the width (left open); a hidden front gets
   a bonnet, the hidden end behind a short cabin a deck.
3. **Mirroring**: mirrored points that land where nothing was observed are kept; they
   carry the real shape of the far side (wheels, mirrors, details the body lacks).
4. **Fusion**: body samples fill what the observation and its mirror image left
   uncovered, at the observed spacing — but never sparser than a surface of
   ``target_points`` (a 1 % subsample is completed as densely as the whole scan) nor
   denser than one of ``max_points``.
5. **Conforming** (:func:`conform`): body samples near the observation (and its mirror
   image) move along their normal by the offset the observed points show from the body
   there, fading with distance (Gaussian, σ = ``conform_sigma`` × the larger of the
   observed and generated spacings): the fill follows the real surface where the body
   model is only close to it, and the seam between observed and generated points closes.

Limits: the body has no mirrors, handles or wheel-arch gaps; the width of a vehicle
seen from one side only, without an end face seen across, is a prior (length and height
ratios, about ±5 %); the roof line
of an end never seen is a guess (a bonnet when the seen end is upright, else the roof
carried on).
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.spatial import cKDTree

from ..config import PriorConfig
from ..geometry import pca_normals
from . import RULE_BODY, RULE_MIRROR, Completion
from ._body import MAX_LENGTH_PER_WIDTH, MAX_SPAN_PER_LENGTH, _last_slice, fit_body, thin, thin_index
from ._clean import observed_spacing, off_surface

# outer surface of a unit-length car in the canonical frame (sides, roof/hood, ends), ≈
_SURFACE_AREA = 1.6
# half a typical width per length (European cars 1.7–2.0 m wide at 3.8–5.4 m long; the
# body's own length prior, ``_body.LENGTH_PER_WIDTH``, is learnt from real scans instead).
# The bounds on a vehicle's proportions are in :mod:`._body` (``MIN_LENGTH_PER_WIDTH``,
# ``MAX_SPAN_PER_LENGTH``).
_HALF_WIDTH_PER_LENGTH = 0.205


def symmetry_plane(points: np.ndarray, *, quantile: float = 50.0, margin: float = 0.05,
                   ) -> tuple[float, float]:
    """(z₀, residual): the plane z = z₀ whose mirror image overlaps the points best.

    Only points at least ``margin`` from the candidate plane vote (a side panel seen
    alone would otherwise mirror onto itself about its own plane), and at least a fifth
    of the points must vote; otherwise the candidate scores infinity.
    """
    n = len(points)
    rng = np.random.default_rng(1)
    tree = cKDTree(points if n <= 10000 else points[rng.choice(n, 10000, replace=False)])
    sample = points if n <= 1000 else points[rng.choice(n, 1000, replace=False)]
    lo, hi = points[:, 2].min(), points[:, 2].max()
    cap = 0.1  # distances beyond are "no counterpart" (and stop the search early)

    def scores(z0s: np.ndarray) -> np.ndarray:
        """The score of every candidate plane, mirrored images queried in one call."""
        far = np.abs(sample[None, :, 2] - z0s[:, None]) > margin  # (candidates, sample)
        which, rows = np.nonzero(far)
        m = sample[rows].copy()
        m[:, 2] = 2 * z0s[which] - m[:, 2]
        d, _ = tree.query(m, k=1, distance_upper_bound=cap, workers=-1)
        d = np.minimum(d, cap)
        out = np.full(len(z0s), np.inf)
        bounds = np.r_[0, np.cumsum(far.sum(axis=1))]
        for i in np.flatnonzero(far.mean(axis=1) >= 0.2):  # ≤ 41 candidates
            out[i] = np.percentile(d[bounds[i]:bounds[i + 1]], quantile)
        return out

    grid = np.linspace(lo, hi, 41)
    best = float(grid[int(np.argmin(scores(grid)))])
    step = (hi - lo) / 40
    fine = np.linspace(best - step, best + step, 21)
    fs = scores(fine)
    k = int(np.argmin(fs))
    return float(fine[k]), float(fs[k])


def _width_prior_plane(points: np.ndarray) -> float:
    """Symmetry plane for a vehicle seen from one side: half a typical width (0.41 ×
    length) inward from the side panel seen (:func:`side_panel_edge`)."""
    z = points[:, 2]
    lo, hi = z.min(), z.max()
    half = _HALF_WIDTH_PER_LENGTH * np.ptp(points[:, 0])
    return float(lo + half) if side_panel_edge(points) < 0 else float(hi - half)


def side_panel_edge(points: np.ndarray, *, strip: float = 0.1, bins: int = 50) -> int:
    """Which edge across (−1: least z, +1: greatest) is a side of the vehicle: the edge
    whose strip (``strip`` of the view's width) holds low returns (the lower half of the
    height: doors, sills, tyres) along more of the length (``bins`` slices). A side panel
    stands along the whole vehicle; the far edge of a side view, or the cut through the
    middle of half a vehicle, has low returns only at the ends (bumpers). Ties go to the
    edge with more points, as before."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    lo, hi = np.percentile(z, [0.5, 99.5])
    w = max(hi - lo, 1e-9)
    low = y < np.percentile(y, 0.5) + 0.5 * np.ptp(np.percentile(y, [0.5, 99.5]))
    b = np.clip(((x - x.min()) / max(np.ptp(x), 1e-9) * bins).astype(int), 0, bins - 1)
    near_lo, near_hi = z < lo + strip * w, z > hi - strip * w
    cover = [len(np.unique(b[low & near])) for near in (near_lo, near_hi)]
    if cover[0] != cover[1]:
        return -1 if cover[0] > cover[1] else 1
    return -1 if near_lo.sum() >= near_hi.sum() else 1


# no vehicle is wider than 1.5 × its height (a low sports car: 1.9 m / 1.25 m; saloons
# 1.2–1.3, SUVs and vans 1.0–1.1)
_MAX_SPAN_PER_HEIGHT = 1.5


def crown_edge(points: np.ndarray, *, tol: float = 0.03, need: int = 10) -> float | None:
    """z of the edge where the view stops across the roof at its full height, or None.

    A car's roof is highest on its centre line (its crown; roofs are cambered) and falls
    off to its shoulders. A view whose roof is highest at one edge of its width, while at
    the other the roof has fallen off to a shoulder, stops at or beyond the centre line:
    the rest of the width was hidden (a neighbour, the scanner's own shadow) or cut away.
    Strips 2 % of the length wide across the width, the outermost two reaching in from the
    view's edges (its 0.2nd and 99.8th percentiles across: a few strays are no edge); a
    strip's roof is the 95th percentile of its heights, and only a strip of ``need`` points
    or more (and 0.2 % of the view's) has one: a 95th percentile of fewer is their highest
    stray, a sparse view has none, and an edge where the view thins out is no place where
    it stopped. None unless the edge where it stopped and four in five strips have a roof (the
    far edge may thin out, a shoulder seen at a grazing angle: its fall is read at the first
    strip in from it with a roof; tune side cuts recall@1 % 0.874 → 0.905, judged after: report
    0.760 → 0.789, the real scans unchanged), that edge's is within ``tol`` of the roof the
    strips reach (the 80th percentile of their roofs: a roof bar or box lifts a strip or two
    above the crown) and the other edge's lies below it by more than ``2 tol``
    — or by more than ``tol`` where twice the view's width is no wider than a vehicle of its
    height can be (``_MAX_SPAN_PER_HEIGHT``: such a view cannot be a whole width, so a smaller
    fall to its far shoulder, a flat load bed or a boxy roof, is enough) — and None when twice
    the view's width would be wider than a vehicle of its length and of its height can be
    (``_body.MAX_SPAN_PER_LENGTH``): the view is then of the whole width, its roof flat or a part
    of it cut away (a hole at one shoulder leaves the roof highest at the other edge).
    The smaller fall only for the narrow views: with it for every view (``tol`` throughout),
    whole side views of the first generator whose far shoulder reads 3–6 % lower passed for
    halves (CD-L1 0.15× → 0.25×); with it for the narrow ones, those rows are unchanged and
    tune side cuts read recall@1 % 0.608 → 0.686.
    On the tune split (garage vehicles, a side cut away as the holes benchmark cuts): need
    20 / 10 / 5 → recall@1 % of the cut side 0.53 / 0.61 / 0.65; at 5 and 10 no view of the
    robustness protocol (10 vehicles, 50 … 1 %) fires.
    """
    z, y = points[:, 2], points[:, 1]
    length = float(np.ptp(points[:, 0]))
    w = 0.02 * length
    lo, hi = np.percentile(z, [0.2, 99.8])
    nb = int((hi - lo) / max(w, 1e-9))
    y_lo, y_hi = np.percentile(y, [0.5, 99.5])
    relaxed = 2 * (hi - lo) <= _MAX_SPAN_PER_HEIGHT * (y_hi - y_lo)
    if nb < 5 or (2 * (hi - lo) > MAX_SPAN_PER_LENGTH * length and not relaxed):
        return None
    need = max(need, int(0.002 * len(points)))
    edges = np.r_[lo, lo + w * (np.arange(1, nb) + 0.5 * ((hi - lo) / w - nb)), hi]
    b = np.searchsorted(edges, z, side="right") - 1  # strips [edges[i], edges[i + 1])
    inside = (b >= 0) & (b < nb)
    order = np.argsort(b[inside], kind="stable")
    ys = y[inside][order]
    bounds = np.searchsorted(b[inside][order], np.arange(nb + 1))
    count = np.diff(bounds)
    full = count >= need
    if not (full[0] or full[-1]) or full.mean() < 0.8:
        return None
    tops = np.array([np.percentile(ys[bounds[i]:bounds[i + 1]], 95) if full[i] else -np.inf for i in range(nb)])
    # the roof's height: the strips' 80th percentile, not their highest (a roof bar, a box or a
    # few strays lift a strip or two above the crown). On the tune split's side cuts recall@1 %
    # 0.822 -> 0.874; judged after: report 0.695 -> 0.760, the real scans 0.168 -> 0.193
    peak = float(np.percentile(tops[np.isfinite(tops)], 80))
    roofed = np.flatnonzero(full)
    for edge, z_edge in ((-1, hi), (0, lo)):
        # the far edge may thin out (a shoulder seen at a grazing angle): its fall is read at
        # the first strip in from it with a roof
        other = roofed[0] if edge == -1 else roofed[-1]
        if full[edge] and tops[edge] >= peak - tol and tops[other] < tops[edge] - (tol if relaxed else 2 * tol):
            return float(z_edge)
    return None


# Past a faded end whose reach is short, the first 1.5 % of the view's length is still
# generated: the last returns before an end come at a grazing angle, and the body goes on a
# little past them (tune, label-cut, 2026-12-25: the points generated there 0.47 within
# 5 cm, farther 0.30 → 0.03; at reach 0.25, with the margin 0 / 0.015 / 0.03: F@5 cm 0.791 /
# 0.794 / 0.794, generated P@5 cm 0.734 / 0.722 / 0.716, CD-L1 0.60× / 0.58× / 0.57×;
# segmented F 0.734 / 0.735 / 0.735).
FADED_END_MARGIN = 0.015


def _not_beyond_faded_ends(generated: np.ndarray, observed: np.ndarray, reach: float) -> np.ndarray:
    """Mask of the generated points that lie within the measured extent along X, or beyond it
    at an end where the view stops abruptly (``_body._last_slice``: cut off by an occluder,
    or a part cut away), or beyond a faded end where they reach at least ``reach`` × the
    view's length past its last point, or within ``FADED_END_MARGIN`` of it. Where a view
    fades out towards an end, the end is close or far: a short extension past a fade is a
    guess at where the end is (on the tune split's garage vehicles, label-cut, the points
    generated past a faded end were 18 % of all generated, 0.2–0.3 of them within 5 cm of
    the truth, at any reach); a long one says much of the vehicle is unseen — segmented
    vehicles whose sparse far part preprocessing or the segmenter left off, where the truth
    goes on a median 0.35 L past a faded end (label-cut: 0.06 L) and the extension is most
    of the vehicle's recall. Reach chosen on tune (2026-12-25, no margin; 0 / 0.1 / 0.15 /
    0.25 / never): label-cut F@5 cm 0.782 / 0.787 / 0.789 / 0.791 / 0.791, generated P@5 cm 0.659 /
    0.713 / 0.718 / 0.734 / 0.749, CD-L1 0.56× / 0.60× / 0.60× / 0.60× / 0.60× (a Chamfer
    counts an end left out as much as a wrong one); segmented F 0.737 / 0.735 / 0.735 /
    0.734 / 0.719 (means 0.687 / 0.690 / 0.692 / 0.693 / 0.693), generated P 0.595 / 0.638 /
    0.642 / 0.672 / 0.696."""
    x = observed[:, 0]
    keep = np.ones(len(generated), bool)
    for end in (-1, 1):
        if _last_slice(observed, end):
            continue
        beyond = end * (generated[:, 0] - (x.max() if end > 0 else x.min()))
        if len(beyond) and 0 < beyond.max() < reach * np.ptp(x):
            keep &= ~(beyond > FADED_END_MARGIN * np.ptp(x))
    return keep


def too_narrow(points: np.ndarray, z0: float) -> bool:
    """Whether the points and their mirror image about z = z₀ span less across than any
    vehicle as long as the view (``_body.MAX_LENGTH_PER_WIDTH``): twice the 99.5th percentile
    of the distances from the plane against the view's length. A view short of the vehicle's
    length only reads wider for it, so a whole vehicle never fails; a plane found inside one
    half of it (half a roof is flat, a side panel mirrors onto itself about its own middle)
    does."""
    across = 2.0 * float(np.percentile(np.abs(points[:, 2] - z0), 99.5))
    return across * MAX_LENGTH_PER_WIDTH < float(np.ptp(points[:, 0]))


def end_face_plane(points: np.ndarray, *, depth: float = 0.004, min_points: int = 20,
                   ) -> float | None:
    """Symmetry plane of a vehicle seen from one side, from its end faces, or None.

    Walking along one side, a scanner sees the bumpers head-on from beyond each end:
    the thin slab at an end (``depth`` along X, ≈ 2 cm on a 5 m vehicle) is a face
    symmetric about the plane, and its observed extremes across (Z) are its two edges;
    the plane lies midway. Only a slab that reaches well past the middle counts (its
    span at least 0.7 of a typical width, 0.41 × the length): a face seen only on its
    near half, or a rounded nose that the slab cuts near its tip, says nothing. With two
    such ends the wider-spanning one leads, the other averages in when they agree.
    (Far edges are seen at grazing angles and read a little short: over 30 synthetic
    side views the midpoint lies 0.5 % ± 0.3 % of the width towards the seen side.)
    """
    x = points[:, 0]
    need = 0.7 * 2 * _HALF_WIDTH_PER_LENGTH * np.ptp(x)
    found = []
    for sel in (x < x.min() + depth, x > x.max() - depth):
        z = points[sel, 2]
        if len(z) >= min_points and np.ptp(z) >= need:
            found.append((float(np.ptp(z)), float((z.min() + z.max()) / 2)))
    if not found:
        return None
    found.sort(reverse=True)
    z0 = found[0][1]
    if len(found) == 2 and abs(found[1][1] - z0) < 0.02 * found[0][0]:
        z0 = (z0 + found[1][1]) / 2
    return z0


# confidence of a generated point: the share of such points near the true surface, by the
# rule that made it and its distance d (canonical units; 0.1 ≈ 46 cm on a 4.6 m car) to the
# nearest observed point, linear between the knots (d, share) and constant beyond the last.
# Measured on the tune split (2026-12-17): its 76 garage vehicles cut by their labels (within
# 5 cm of the true surface) and 71 of them with an end, a ball or a side cut away as the
# holes benchmark cuts (within 1 % of the length). Body samples: 0.90 at d < 0.02, 0.76 at
# 0.02–0.05, 0.55 at 0.05–0.1, 0.36–0.41 at 0.1–0.2, 0.20–0.26 at 0.2–0.4, 0–0.14 beyond.
# Mirrored points hardly depend on d: where the mirror search found the plane, 0.99 on the
# garage vehicles at every d and 0.84–0.95 on the cut ones; where the crown gave it, 0.96
# near the evidence and 0.62 at 0.2–0.4 (a plane a little off moves the far side more the
# farther it is). A plane guessed from the width prior or the end faces gives them about
# half that (0.13–0.93 by cut, 0.46 overall): :data:`_GUESSED_PLANE`.
_CONFIDENCE = {
    RULE_BODY: ((0.0, 0.92), (0.035, 0.76), (0.075, 0.55), (0.15, 0.38), (0.3, 0.22), (0.6, 0.05), (1.0, 0.0)),
    RULE_MIRROR: ((0.0, 0.96), (0.075, 0.9), (0.15, 0.8), (0.3, 0.65), (0.6, 0.5)),
}
_GUESSED_PLANE = 0.5


def point_confidence(distance: np.ndarray, rule: np.ndarray, plane_found: bool = True) -> np.ndarray:
    """Confidence in [0, 1) of generated points from their distance (canonical units) to the
    nearest observed point and the rule that made them (:data:`_CONFIDENCE`); mirrored
    points about a plane that was guessed (``plane_found`` False) have ``_GUESSED_PLANE`` of it."""
    out = np.zeros(len(distance))
    for r, knots in _CONFIDENCE.items():
        m = rule == r
        d, share = np.array(knots).T
        out[m] = np.interp(distance[m], d, share)
        if r == RULE_MIRROR and not plane_found:
            out[m] *= _GUESSED_PLANE
    return out


def surface_normals(points: np.ndarray, which: np.ndarray | None = None, k: int = 10,
                    tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals (unsigned) of a sampled surface at ``points[which]`` (all when None):
    the smallest principal axis of each one's ``k`` nearest neighbours."""
    tree = tree or cKDTree(points)
    at = points if which is None else points[which]
    _, nb = tree.query(at, k=min(k, len(points)), workers=-1)
    return pca_normals(points, nb)[0]


def conform(points: np.ndarray, skin: np.ndarray, anchors: np.ndarray, *, sigma: float,
            cap: float, k: int = 12, shrink: float = 0.2) -> np.ndarray:
    """Move samples of a fitted surface along its normal onto the surface the observation
    shows nearby.

    ``skin`` samples the fitted surface densely enough for normals (``points`` lie on it,
    typically a subset); each anchor (an observed point) measures its offset from the
    skin along the skin's normal, and anchors more than ``cap`` off it do not count
    (details the surface lacks: mirrors, clutter). A point moves along the normal of its
    nearest skin sample by the Gaussian-weighted (σ = ``sigma``) mean offset of its ``k``
    nearest anchors within 3σ, shrunk towards zero where they are few (a weight
    ``shrink`` of zero offset), so that away from the observation the fitted surface
    stays as it is. Normals are unsigned: each anchor's offset is read against the
    point's normal turned to agree with the anchor's.
    """
    if len(points) == 0 or len(anchors) == 0 or len(skin) < 3:
        return points
    skin_tree = cKDTree(skin)
    _, at = skin_tree.query(anchors, k=1, workers=-1)
    _, own = skin_tree.query(points, k=1, workers=-1)
    used, inverse = np.unique(np.r_[at, own], return_inverse=True)
    normal = surface_normals(skin, used, tree=skin_tree)
    a_normal, p_normal = normal[inverse[:len(at)]], normal[inverse[len(at):]]
    offset = np.einsum("ij,ij->i", anchors - skin[at], a_normal)
    ok = np.abs(offset) <= cap
    anchors, offset, a_normal = anchors[ok], offset[ok], a_normal[ok]
    if len(anchors) == 0:
        return points
    d, idx = cKDTree(anchors).query(points, k=min(k, len(anchors)), distance_upper_bound=3 * sigma, workers=-1)
    d, idx = d.reshape(len(points), -1), idx.reshape(len(points), -1)
    near = np.isfinite(d)
    idx = np.where(near, idx, 0)
    w = np.where(near, np.exp(-(d / sigma) ** 2), 0.0)
    agree = np.sign(np.einsum("nki,ni->nk", a_normal[idx], p_normal))
    shift = np.sum(w * agree * offset[idx], axis=1) / (w.sum(axis=1) + shrink)
    return points + shift[:, None] * p_normal


class PriorCompleter:
    name = "prior"

    def __init__(self, config: PriorConfig | None = None):
        self.config = config or PriorConfig()

    def complete(self, partial: np.ndarray, ground: float | None = None) -> Completion:
        cfg = self.config
        t0 = time.perf_counter()
        p = np.asarray(partial, dtype=np.float64)
        info: dict = {}
        if len(p) < 20:
            return Completion(p.copy(), np.zeros(len(p), bool), {"skipped": "fewer than 20 points"})
        tree = cKDTree(p)
        observed = observed_spacing(p, cfg.density_k, tree)
        # returns off the surface (ghosts behind glass) take no part in the symmetry plane,
        # the body fit and the mirror image (:mod:`._clean`); every measured point is still
        # in the output, and all of them count as observed where generated points may go and
        # which surface the body conforms to (flagged edges carry the shape there: on the tune
        # split's segmented vehicles, anchoring on the clean points only read F@5 cm −0.010).
        # Not on a sparse observation: a ghost stands out when it lies more than two spacings
        # off its neighbours' plane, and where that is farther than ghosts lie (a median 16 cm
        # ≈ 0.035 of a 4.6 m car, tune split) the pass finds few of them and flags real points
        # on the curved patches its 16 neighbours span (`clean_max_spacing`)
        fit = p
        if cfg.clean and observed <= cfg.clean_max_spacing:
            off = off_surface(p, observed, k=cfg.clean_k, off_plane=cfg.clean_off_plane,
                              isolation=cfg.clean_isolation, tree=tree)
            if len(p) - off.sum() >= 20:
                fit = p[~off]
            info["outliers_ignored"] = int(len(p) - len(fit))
        # generated points follow the observed spacing, but never sparser than a surface of
        # ``target_points``, nor denser than one of ``max_points``. A sparse observation
        # covers only what lies within one generated spacing of its points: the body fills
        # between them, so the completion of a 1 % subsample looks like that of the whole
        spacing = min(observed, math.sqrt(_SURFACE_AREA / cfg.target_points))
        spacing = max(spacing, math.sqrt(_SURFACE_AREA / cfg.max_points))
        cover = spacing if observed > 1.5 * spacing else max(cfg.coverage_radius, 1.5 * spacing)
        crown = crown_edge(fit) if cfg.crown_edge else None
        # the plane was found (mirror search, crown), not guessed (end faces, width prior):
        # its mirrored points' confidence depends on it
        plane_found = True
        if crown is not None:
            info["symmetry"] = "crown at the view's edge"
            z0, residual = crown, 0.0
        else:
            z0, residual = symmetry_plane(fit)
        # the residual of a sparse observation is at least about half its spacing
        symmetric = residual <= cfg.symmetry_max_residual + 0.5 * observed
        if symmetric and crown is None and too_narrow(fit, z0):
            # a plane inside one half of the vehicle (its flat half roof, its side panel mirror
            # onto themselves): the mirror image is narrower than any vehicle of the view's length
            symmetric = False
            info["symmetry_refused"] = "mirror image narrower than a vehicle of this length"
        # a clean mirror image (residual ≤ 0.5 % of the length) pins the plane; a rougher
        # one only guides the body, whose two sides then place it
        z0_weight = 5.0 * min(1.0, (0.005 / max(residual, 1e-9)) ** 2)
        if not symmetric:
            by_ends = end_face_plane(fit) if cfg.end_faces else None
            plane_found = False
            if by_ends is not None:
                # held like a clean mirror image (the side views score the same with
                # weights from 0.3 to 20)
                z0, symmetric, z0_weight = by_ends, True, 5.0
                info["symmetry"] = "end faces"
            else:
                z0 = _width_prior_plane(fit)
                info["symmetry"] = "fallback: width prior from the seen side"
        body = None
        if cfg.body:
            body, fit_info = fit_body(fit, z0, symmetric, ground=ground, seed=cfg.seed,
                                      max_evaluations=cfg.fit_iterations, z0_weight=z0_weight,
                                      evidence=p)
            info.update(fit_info)
            z0 = body.z0
        info.update(z0=z0, symmetry_residual=residual, spacing=spacing, observed_spacing=observed)
        generated, rules = [], []
        mirrored = np.zeros((0, 3))
        if cfg.symmetry:
            m = thin(fit, spacing)  # one mirrored point per generated-spacing voxel
            m[:, 2] = 2 * z0 - m[:, 2]
            d, _ = tree.query(m, k=1, distance_upper_bound=cover, workers=-1)
            mirrored = m[~np.isfinite(d)]
            generated.append(mirrored)
            rules.append(RULE_MIRROR)
        if body is not None:
            skin = body.sample(spacing)
            d, _ = tree.query(skin, k=1, distance_upper_bound=cover, workers=-1)
            surf = skin[~np.isfinite(d)]
            if len(mirrored) and len(surf):
                dm, _ = cKDTree(mirrored).query(surf, k=1, distance_upper_bound=cover)
                surf = surf[~np.isfinite(dm)]
            if cfg.conform and len(surf):
                sigma = min(cfg.conform_sigma * max(observed, spacing), cfg.conform_max_sigma)
                anchors = thin(p, sigma / 3)
                if cfg.symmetry:
                    mirror = anchors.copy()
                    mirror[:, 2] = 2 * z0 - mirror[:, 2]
                    anchors = np.concatenate([anchors, mirror])
                surf = conform(surf, skin, anchors, sigma=sigma, cap=cfg.conform_cap)
            generated.append(surf)
            rules.append(RULE_BODY)
        gen = np.concatenate(generated) if generated else np.zeros((0, 3))
        rule = np.concatenate([np.full(len(g), r, np.uint8) for g, r in zip(generated, rules)]) \
            if generated else np.zeros(0, np.uint8)
        if len(gen):
            inside = _not_beyond_faded_ends(gen, p, cfg.faded_end_reach)
            info["beyond_faded_ends"] = int(len(gen) - inside.sum())
            gen, rule = gen[inside], rule[inside]
        keep = thin_index(gen, spacing)
        if len(keep) > cfg.max_points:
            keep = np.sort(np.random.default_rng(cfg.seed).choice(keep, cfg.max_points, replace=False))
        gen, rule = gen[keep], rule[keep]
        # beyond the tables' last knot the confidence no longer changes: a bounded query
        # (unbounded, a point far from the evidence visits much of the tree)
        reach = max(knots[-1][0] for knots in _CONFIDENCE.values())
        dist = tree.query(gen, k=1, distance_upper_bound=reach, workers=-1)[0] if len(gen) else np.zeros(0)
        conf = point_confidence(dist, rule, plane_found)
        if cfg.min_confidence > 0:
            trusted = conf >= cfg.min_confidence
            gen, rule, conf = gen[trusted], rule[trusted], conf[trusted]
        info["seconds"] = time.perf_counter() - t0
        points = np.concatenate([p, gen])
        flags = np.r_[np.zeros(len(p), bool), np.ones(len(gen), bool)]
        return Completion(points, flags, info, rule=np.r_[np.zeros(len(p), np.uint8), rule],
                          confidence=np.r_[np.ones(len(p)), conf].astype(np.float32))
