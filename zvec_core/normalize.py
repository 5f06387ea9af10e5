"""Stage 4 — canonical instance normalisation and its exact inverse.

Paper §Canonical Instance Normalization, step by step (each can be switched off for the
ablation, paper Table 2):

1. Z-up → Y-up: ``p ↦ R_zy p`` with R_zy = [[1,0,0],[0,0,1],[0,-1,0]] (skipped for Y-up input).
2. Centroid centring: ``p ↦ p − c``.
3. Heading: PCA of the ground-plane coordinates (x, z); the dominant axis is turned by 90°
   when the points' extent along it is shorter than across it (the paper's check against
   the longer bounding-box side), its sign fixed to +X, and ``p ↦ R_y(−θ) p`` with
   θ = atan2(v_z, v_x) and the paper's R_y. Optionally (``refine_heading``, ours, on by
   default) the PCA axis is snapped to the nearer side of the points' minimum-area
   rectangle before the 90° and sign rules: PCA of a partial view (an L of side and front,
   a front with part of the roof) is biased by degrees to tens of degrees; the rectangle
   aligns with the vehicle's faces (over 150 synthetic partials: median 0.07° vs 0.98°,
   95th percentile 0.52° vs 18°; tests/zvec_core/test_normalize.py).
4. If l_x < l_z, a further quarter turn about Y (paper: l_x ≥ l_z).
5. Bounding-box recentring: ``p ↦ p − o``, o the AABB centre.
6. Scaling by the largest extent: ``p ↦ p / s``.

The whole forward map is ``p_c = (R (A p − c) − o) / s`` with A the axis change and R
the product of the heading rotations, so the inverse is ``p = Aᵀ (Rᵀ (s p_c + o) + c)``.
(The paper's recomposition formula applies R_y(θ)ᵀ = R_y(−θ) to undo R_y(−θ), which is
the forward rotation again, not its inverse; we use the exact inverse of what we apply.)
Every parameter is stored in :class:`CanonicalTransform` (JSON in the manifest).
"""

from __future__ import annotations

import math
import numpy as np
from pydantic import BaseModel, ConfigDict

from .config import NormalizeConfig

R_ZY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def rot_y(theta: float) -> np.ndarray:
    """The paper's R_y(θ) = [[cos, 0, −sin], [0, 1, 0], [sin, 0, cos]]."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


class CanonicalTransform(BaseModel):
    """Everything :func:`normalize` did: ``p_c = (R (A p − c) − o) / s``."""

    model_config = ConfigDict(frozen=True)

    axis: list[list[float]]  # A (3×3)
    centroid: list[float]  # c
    theta: float  # heading angle of the paper's R_y(−θ), rad (0 when not oriented)
    quarter_turn: bool  # the extra π/2 about Y for l_x ≥ l_z
    rotation: list[list[float]]  # R (3×3), all heading rotations together
    offset: list[float]  # o
    scale: float  # s

    def forward(self, points: np.ndarray) -> np.ndarray:
        a, r = np.asarray(self.axis), np.asarray(self.rotation)
        return (((points @ a.T) - self.centroid) @ r.T - self.offset) / self.scale

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """Exact inverse of :meth:`forward`: canonical → input frame."""
        a, r = np.asarray(self.axis), np.asarray(self.rotation)
        return ((points * self.scale + self.offset) @ r + self.centroid) @ a

    def ground_height(self, points: np.ndarray, normal, d: float) -> float:
        """Canonical y of the plane ``normal · p = d`` (input frame) under the centroid of
        ``points``: where the completer should put the floor."""
        n = np.asarray(normal, dtype=np.float64)
        c = np.asarray(points, dtype=np.float64).mean(axis=0)
        foot = c - (c @ n - d) * n
        return float(self.forward(foot[None])[0, 1])

    def long_axis_input(self) -> np.ndarray:
        """Unit vector of the canonical +X axis expressed in the input frame."""
        a, r = np.asarray(self.axis), np.asarray(self.rotation)
        return (np.array([1.0, 0.0, 0.0]) @ r) @ a


def _heading_pca(q: np.ndarray) -> np.ndarray:
    cov = np.cov(q.T, bias=True)
    w, v = np.linalg.eigh(cov)
    d = v[:, np.argmax(w)]
    # 90° ambiguity: the heading must be the longer side of the box it spans
    perp = np.array([-d[1], d[0]])
    if np.ptp(q @ d) < np.ptp(q @ perp):
        d = perp
    if d[0] < 0:  # sign: positive X
        d = -d
    return d


def _refine_with_rectangle(q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Snap heading ``d`` to the nearer axis of the points' minimum-area rectangle, then
    apply the paper's 90° rule (the heading is the longer side) and the +X sign."""
    import cv2

    (_, _), (_, _), angle = cv2.minAreaRect(q.astype(np.float32))
    a = math.radians(angle)
    axes = [np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])]
    snapped = max(axes, key=lambda e: abs(e @ d))
    other = axes[1] if snapped is axes[0] else axes[0]
    if np.ptp(q @ snapped) < np.ptp(q @ other):
        snapped = other
    return -snapped if snapped[0] < 0 else snapped


# the sharpness search's bin: 1 cm on a 4.6 m car, as a share of the points' largest extent
# so that a view in metres and the same view scaled to unit length (the Waymo partials,
# GenPC's inputs) get one heading
_BIN_PER_EXTENT = 0.01 / 4.6


def _sharpness(q: np.ndarray, angles: np.ndarray, bin_size: float) -> np.ndarray:
    """Per angle: the sum of squared counts of ``bin_size`` bins of the points' projections on
    the direction at that angle and across it (vectorised: every angle's bins in one
    bincount)."""
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    score = np.zeros(len(angles))
    for proj in (c * q[None, :, 0] + s * q[None, :, 1], -s * q[None, :, 0] + c * q[None, :, 1]):
        b = np.floor((proj - proj.min(axis=1, keepdims=True)) / bin_size).astype(np.int64)
        width = int(b.max()) + 1
        keys = (b + width * np.arange(len(angles))[:, None]).ravel()
        if width > 4 * len(q):  # far more bins than points (a long object, few points): count the filled ones
            filled, counts = np.unique(keys, return_counts=True)
            score += np.bincount(filled // width, weights=counts.astype(np.float64) ** 2, minlength=len(angles))
        else:
            counts = np.bincount(keys, minlength=width * len(angles)).reshape(len(angles), width)
            score += (counts.astype(np.float64) ** 2).sum(axis=1)
    return score


def _refine_by_sharpness(q: np.ndarray, d: np.ndarray, *, span_deg: float = 15.0,
                         near_deg: float = 6.0, far_gain: float = 0.05, coarse_deg: float = 0.25,
                         step_deg: float = 0.05, bin_per_extent: float = _BIN_PER_EXTENT,
                         max_points: int = 20000) -> np.ndarray:
    """Turn heading ``d`` by the angle within ±``span_deg`` at which the points' projections
    on the heading and across it are sharpest (the largest sum of squared counts of bins
    ``bin_per_extent`` of the points' largest extent wide): a vehicle's sides and end faces
    are planes along and across it, and each projects onto a narrow peak only when aligned.
    An angle more than ``near_deg`` from ``d`` is taken only when it is sharper by more
    than ``far_gain`` than the sharpest within ``near_deg``: a few hundred noisy points
    (sparse, σ 1.2 cm) project onto no peak at any angle, and their sharpness varies by
    ± 3 % at random (on the tune split's halves with such noise, one sparse estate's end
    view went 8.6° off without this rule, 2.0° with it; 2 / 5 / 10 % alike). Searched every
    ``coarse_deg``, then every ``step_deg`` within one coarse step of the best. Then the
    90° and +X rules.

    The minimum-area rectangle (:func:`_refine_with_rectangle`) is set by a few hull points
    (a mirror, a ghost, a wheel stop): on the second generator's tune split its heading was
    off by a median 1.45° (p80 2.8°) from the truth's long axis — 6 cm across at the ends of
    a 4.6 m car, which the mirror image and the body then double; this peak search: 0.17°
    (p80 0.34°). Half a vehicle (one side cut away at its centre line, as
    ``benchmarks.holes`` cuts) puts the rectangle off by up to 12° (a van's half: its
    principal axes 11° off): searched within ±6° every 0.1°, the tune split's 71 such halves
    were off by up to 5.5° (p90 0.64°; a van's far wall then lands 10 cm off), within ±15°
    coarse to fine 0.69° (p90 0.42°), whole garage vehicles median 0.089° → 0.065°, in about
    two thirds of the time (report split, judged after: halves up to 14.7° → 5.5°, p90
    3.7° → 0.70°; whole vehicles median 0.073° → 0.079°, p90 0.26° → 0.23°). The bin was
    1 cm in input units before: 4.6 cm on a car scaled to unit length. With the tune
    halves noised (σ 1.2 cm, as the Waymo partials' local-plane residuals, 0.0015–0.0041 of
    the length) and thinned to 2 000 / 600 points, the median error of the side halves
    with the 1 cm-share bin 0.22° / 0.41° (4.6 cm and ±6°: 1.13° / 1.00°); the worst end
    half at 600 points 5.4° (6.0°). On the sparsest real halves it is no better: views of
    200–600 points of the real side cuts moved 0.5–0.7° (README, Completion)."""
    n = len(q)
    if n > max_points:
        q = q[np.random.default_rng(0).choice(n, max_points, replace=False)]
    q = q - q.mean(axis=0)
    bin_size = bin_per_extent * max(float(np.ptp(q, axis=0).max()), 1e-12)
    base = math.atan2(d[1], d[0])
    coarse = base + np.radians(np.arange(-span_deg, span_deg + 1e-9, coarse_deg))
    score = _sharpness(q, coarse, bin_size)
    near = np.abs(coarse - base) <= math.radians(near_deg)
    i_near = int(np.flatnonzero(near)[np.argmax(score[near])])
    i_all = int(np.argmax(score))
    a = float(coarse[i_all if score[i_all] > (1 + far_gain) * score[i_near] else i_near])
    k = math.ceil(coarse_deg / step_deg - 1e-9)
    fine = a + np.radians(step_deg * np.arange(-k, k + 1))
    a = float(fine[int(np.argmax(_sharpness(q, fine, bin_size)))])
    best, other = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    if np.ptp(q @ best) < np.ptp(q @ other):
        best = other
    return -best if best[0] < 0 else best


def normalize(points: np.ndarray, config: NormalizeConfig | None = None, *,
              heading: np.ndarray | None = None) -> tuple[np.ndarray, CanonicalTransform]:
    """Map an instance into the canonical frame.

    Parameters
    ----------
    points : (N, 3) ndarray of float64
        The instance in its input frame (Z-up unless ``config.input_frame == "y_up"``).
    config : NormalizeConfig
    heading : (3,) array, optional
        The vehicle's long axis in the input frame, when the caller knows it better than
        the points' extent can say: a vehicle seen at one end only is wider than it is
        deep, and the paper's l_x ≥ l_z rule would take its width for its length. Given,
        it replaces steps 3 and 4 (only its sign is fixed to +X; no quarter turn).

    Returns
    -------
    canonical : (N, 3) ndarray of float64
        With the full chain: Y-up, bounding-box centred, unit largest extent, l_x ≥ l_z.
    transform : CanonicalTransform
    """
    cfg = config or NormalizeConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"points must be (N ≥ 3, 3), got {pts.shape}")
    axis = R_ZY if (cfg.axis_change and cfg.input_frame == "z_up") else np.eye(3)
    p = pts @ axis.T
    up = 1 if (cfg.axis_change or cfg.input_frame == "y_up") else 2
    ground = [i for i in range(3) if i != up]  # (x, z) in Y-up, (x, y) in Z-up
    c = p.mean(axis=0) if cfg.center else np.zeros(3)
    p = p - c
    theta, quarter, rotation = 0.0, False, np.eye(3)
    if cfg.orient and heading is not None:
        h = (axis @ np.asarray(heading, dtype=np.float64).reshape(3))[ground]
        if not np.linalg.norm(h) > 1e-9:
            raise ValueError(f"heading {heading} has no component in the ground plane")
        d = h / np.linalg.norm(h)
        d = -d if d[0] < 0 else d
        theta = math.atan2(d[1], d[0])
        rotation = _heading_rotation(theta, up)
    elif cfg.orient:
        q = p[:, ground]
        d = _heading_pca(q)
        if cfg.refine_heading:
            d = _refine_by_sharpness(q, _refine_with_rectangle(q, d))
        theta = math.atan2(d[1], d[0])
        rotation = _heading_rotation(theta, up)
        p_rot = p @ rotation.T
        lx, lz = np.ptp(p_rot[:, ground[0]]), np.ptp(p_rot[:, ground[1]])
        if lx < lz:
            quarter = True
            rotation = _heading_rotation(math.pi / 2, up) @ rotation
    p = p @ rotation.T
    o = (p.max(axis=0) + p.min(axis=0)) / 2 if cfg.recenter else np.zeros(3)
    p = p - o
    s = float(np.ptp(p, axis=0).max()) if cfg.scale else 1.0
    if s <= 0:
        raise ValueError("points have zero extent")
    p = p / s
    t = CanonicalTransform(axis=axis.tolist(), centroid=c.tolist(), theta=theta,
                           quarter_turn=quarter, rotation=rotation.tolist(), offset=o.tolist(),
                           scale=s)
    return p, t


def _heading_rotation(theta: float, up: int) -> np.ndarray:
    """Rotation taking heading angle θ (in the ground plane) to +X about the up axis:
    the paper's R_y(−θ) in the Y-up frame; the matching rotation about Z otherwise."""
    if up == 1:
        return rot_y(-theta)
    c, s = math.cos(-theta), math.sin(-theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def heading_error_deg(transform: CanonicalTransform, true_heading_xy: np.ndarray) -> float:
    """Angle (°, modulo 180) between the canonical +X axis, taken back to the Z-up input
    frame, and a true heading vector (x, y) of the vehicle."""
    x = transform.long_axis_input()
    est = math.atan2(x[1], x[0])
    true = math.atan2(true_heading_xy[1], true_heading_xy[0])
    d = (est - true) % math.pi
    return math.degrees(min(d, math.pi - d))
