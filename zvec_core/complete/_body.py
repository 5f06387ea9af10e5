"""A parametric vehicle body, fitted to a partial observation by robust least squares.

Frame: the completer's canonical frame (X along the vehicle, Y up, Z across it), body
symmetric about the plane z = z₀. Every car, van and pickup shares this first-order shape:

* a **loft** along X of super-elliptic cross-sections ``|Δz/a|ⁿ + |Δy/b|ⁿ = 1`` between
  the body's underside and its **roof line** ``top(u)`` (``K`` knots along the length
  u ∈ [0, 1], piecewise linear: hood, windscreen, cabin, rear window, trunk or bed — the
  profile is free, so sedans, hatchbacks, SUVs, vans and pickups are all in the family);
* a half-width ``W`` narrowed above the belt line (tumblehome τ, the greenhouse is
  narrower than the body) and towards the bumpers (taper);
* an underside at a ground clearance that rises towards the ends (approach and
  departure angles), flat **end caps** (bumpers), and four **wheels** standing out of
  their arches — wheelbase ≈ 0.6 × length and wheel radius ≈ 0.21 × height (typical of
  European cars, e.g. VW Golf 2.63 m / 4.28 m, BMW 3 Series 2.85 m / 4.71 m), placed where
  the observation shows wheels.

The distance of a point to the body is approximated in closed form: along the ray from
the cross-section's centre, ``r (1 − 1/ρ)`` with ρ the super-ellipse's homogeneous
radius, and the axial distance to the end caps. Shape parameters are fitted with
:func:`scipy.optimize.least_squares` (soft-L1 loss: wheels, mirrors and noise are
outliers to the body), with first-difference smoothing of the roof line and weak priors
for what the view cannot constrain (the width of a vehicle seen from one side). The
length of a vehicle seen from one end comes from its far wheel where a tyre shows
(:func:`far_wheel_length`), otherwise from a typical length / width ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

K = 28  # roof-line knots (≈ 18 cm apart on a 5 m vehicle)
WHEELBASE = 0.60  # wheelbase / length
WHEEL_RADIUS = 0.21  # wheel radius / height
WHEEL_WIDTH = 0.24  # tyre width / half-width
HEIGHT_PER_WIDTH = 0.86  # height / width (0.8 sedan … 0.97 van)
# length / width of a typical car, learnt from real scans: the median of the 20 real Waymo
# partials' observed extents (../shared/data/waymo_car; 1.98–2.88; leaving any one out moves
# it by < 0.5 %, so the holes benchmark scores each car with a prior that is as good as
# leave-one-out). It was 2.55, from catalogue figures (2.4 hatchback … 2.85 pickup): on the
# tune split 2.34 reads CD-L1 0.624× → 0.614×, generated P@5 cm 0.616 → 0.662.
LENGTH_PER_WIDTH = 2.34
# shorter than this for its width, a view is of part of a vehicle: city cars are 2.1–2.3
# (Fiat 500 3.57 / 1.63 m, VW up! 3.60 / 1.64 m; only two-seaters such as the Smart
# fortwo, 2.69 / 1.66 m, are shorter); the 20 real Waymo partials' observed extents 2.1–2.6
MIN_LENGTH_PER_WIDTH = 2.0
# longer than this for its width no vehicle is: a long-wheelbase van, the Mercedes Sprinter
# 7.0 m long and 2.02 m wide (3.47; saloons 2.4–2.7, pickups 2.7–3.0, the Ford F-150
# SuperCrew 6.19 / 2.03 m)
MAX_LENGTH_PER_WIDTH = 3.5
# the same proportion bound for a whole view, mirrors included (the body's width above has
# none): no vehicle is wider for its length than the Smart fortwo, 2.69 m long and 1.66 m
# wide, about 1.9 m across its mirrors (0.70)
MAX_SPAN_PER_LENGTH = 0.7
END_ZONE = 0.7  # |2u − 1| beyond which the ends taper and the underside rises
SECTION_OFFSETS = (-0.02, 0.0, 0.02)  # neighbouring sections a distance looks into (Δx)
# weight of the roof line's first differences (× √points): 0.05 flattened a van's steep
# front (windscreen and bonnet 16–18 cm off where seen); at 0.02 the garage vehicles'
# generated points lie within 5 cm of the truth 0.83 → 0.86 (full scans), KL at 1 % 2.11 → 1.90
ROOF_SMOOTHING = 0.02


@dataclass(frozen=True)
class Body:
    x_r: float  # rear end (canonical x)
    x_f: float  # front end
    z0: float  # symmetry plane
    ground: float  # y of the ground (bottom of the wheels)
    half: float  # half-width W
    taper: float  # relative narrowing at the very ends
    clearance: float  # underside above the ground
    rise: float  # extra underside height at the very ends
    exponent: float  # super-ellipse exponent n (2 round … 10 boxy)
    tumblehome: float  # relative narrowing at the roof
    belt: float  # belt line, share of the height above the ground
    tops: tuple  # roof line at K knots (y)
    wheel_x: tuple = ()  # wheel centres along x (rear, front)
    caps: tuple = (True, True)  # sample the (rear, front) end cap: False where never seen
    # x of the first and last roof-line knot; () puts them at the ends. Fixed, the knots
    # stay where their heights were measured when the fit moves an end.
    knots_x: tuple = ()

    # --- profiles ---------------------------------------------------------------
    @property
    def length(self) -> float:
        return self.x_f - self.x_r

    @property
    def height(self) -> float:
        return _highest(self.tops) - self.ground

    @property
    def wheel_radius(self) -> float:
        return WHEEL_RADIUS * self.height

    def u(self, x):
        return np.clip((x - self.x_r) / np.maximum(self.length, 1e-6), 0.0, 1.0)

    def _end(self, u):
        return np.clip((np.abs(2 * u - 1) - END_ZONE) / (1 - END_ZONE), 0.0, 1.0)

    def top(self, u):
        if self.knots_x:
            k0, k1 = self.knots_x
            u = np.clip((self.x_r + u * self.length - k0) / (k1 - k0), 0.0, 1.0)
        return _interp_knots(u, self.tops)

    def bottom(self, u):
        return self.ground + self.clearance + self.rise * self._end(u) ** 2

    def half_width(self, u):
        return self.half * (1 - self.taper * self._end(u) ** 3)

    def _section(self, x, y):
        """Centre height, vertical and (tumblehome-narrowed) horizontal semi-axes."""
        u = self.u(x)
        top = self.top(u)
        bot = np.minimum(self.bottom(u), top - 1e-3)
        yc, b = (top + bot) / 2, (top - bot) / 2
        belt = self.ground + self.belt * self.height
        narrowing = np.clip((y - belt) / np.maximum(self.height + self.ground - belt, 1e-6), 0.0, 1.0)
        a = self.half_width(u) * (1 - self.tumblehome * narrowing)
        return yc, b, np.maximum(a, 1e-4)

    def _rho(self, p):
        """Homogeneous section radius ρ (1 on the skin) and the radial distance r."""
        yc, b, a = self._section(p[:, 0], p[:, 1])
        dz = np.abs(p[:, 2] - self.z0)
        dy = p[:, 1] - yc
        n = self.exponent
        r = np.hypot(dz, dy)
        rho = ((dz / a) ** n + (np.abs(dy) / b) ** n) ** (1 / n)
        return rho, r

    def _section_distance(self, p: np.ndarray) -> np.ndarray:
        """Distance to the skin within the cross-section at each point's own x (radial,
        < 0 inside), and axial distance past the ends."""
        rho, r = self._rho(p)
        s = r * (1 - 1 / np.maximum(rho, 1e-9))
        x = p[:, 0]
        past = np.maximum(np.maximum(x - self.x_f, self.x_r - x), 0.0)
        side = np.hypot(s, past)
        cap = np.hypot(np.minimum(np.abs(x - self.x_f), np.abs(x - self.x_r)),
                       np.maximum(s, 0))
        return np.minimum(side, cap)

    def distance(self, p: np.ndarray, offsets=SECTION_OFFSETS) -> np.ndarray:
        """Approximate unsigned distance of points (N, 3) to the body's surface.

        Within one cross-section the distance misses the surface where the roof line
        slopes (bonnet, windscreen, rear window: the skin is nearer along x than in the
        section); the minimum over nearby sections, ``hypot(in-section distance, Δx)``,
        catches it (each term is the length of a path to a point on the skin).

        A body of parameter arrays of shape (G, 1) (tops (G, K), see :func:`_batch`)
        gives the distances of G bodies at once, shape (G, N)."""
        return self._offset_distances(p, offsets).min(axis=-2)

    def _offset_distances(self, p: np.ndarray, offsets) -> np.ndarray:
        """``hypot(in-section distance at x + Δx, Δx)`` for each offset: (…, offsets, N)."""
        dx = np.asarray(offsets, dtype=np.float64)
        q = np.repeat(p[None], len(dx), axis=0)  # all offsets in one vectorised pass
        q[:, :, 0] += dx[:, None]
        d = self._section_distance(q.reshape(-1, 3))
        d = d.reshape(d.shape[:-1] + (len(dx), len(p)))
        return np.hypot(d, dx[:, None])

    def inside(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        rho, r = self._rho(p)
        return (rho < 1 - margin / np.maximum(r, 1e-9)) & (p[:, 0] > self.x_r + margin) & (p[:, 0] < self.x_f - margin)

    # --- wheels ---------------------------------------------------------------------
    def wheels(self):
        """(centre (3,), outer z, inner z) per wheel: two axles × two sides."""
        r = self.wheel_radius
        xs = self.wheel_x or (self.x_r + self.length * (1 - WHEELBASE) / 2,
                              self.x_f - self.length * (1 - WHEELBASE) / 2)
        out = []
        for x in xs:
            for side in (-1.0, 1.0):
                outer = self.z0 + side * self.half * 1.01
                inner = outer - side * WHEEL_WIDTH * self.half
                out.append((np.array([x, self.ground + r, (outer + inner) / 2]), outer, inner))
        return out

    def in_wheels(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        r = self.wheel_radius
        m = np.zeros(len(p), bool)
        for c, outer, inner in self.wheels():
            lo, hi = min(outer, inner), max(outer, inner)
            m |= ((np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) < r - margin)
                  & (p[:, 2] > lo + margin) & (p[:, 2] < hi - margin))
        return m

    # --- sampling ---------------------------------------------------------------
    def sample(self, spacing: float) -> np.ndarray:
        """Points on the visible outer surface (no underside), about ``spacing`` apart."""
        spacing = max(spacing, 1e-4)
        n_x = int(np.clip(self.length / spacing, 8, 2000))
        xs = np.linspace(self.x_r, self.x_f, n_x)
        u = self.u(xs)
        top = self.top(u)
        bot = np.minimum(self.bottom(u), top - 1e-3)
        yc, b = (top + bot) / 2, (top - bot) / 2
        a0 = self.half_width(u)
        # each section as a fine polyline in the polar angle φ (the parametric angle of a
        # boxy super-ellipse leaves its flat sides nearly empty), tumblehome applied, then
        # resampled at equal arc length
        n = self.exponent
        phi = np.linspace(0, 2 * np.pi, 721)
        c, s_ = np.cos(phi), np.sin(phi)
        radius = (np.abs(c[None] / a0[:, None]) ** n + np.abs(s_[None] / b[:, None]) ** n) ** (-1 / n)
        dz, dy = radius * c[None], radius * s_[None]
        y = yc[:, None] + dy
        _, _, a = self._section(np.broadcast_to(xs[:, None], y.shape).ravel(), y.ravel())
        z = self.z0 + dz * (a.reshape(y.shape) / a0[:, None])
        # outward normal ∝ (sign·|Δz/a|^(n−1)/a, sign·|Δy/b|^(n−1)/b): the underside's points
        # down; it is hidden (and not in the truth), so it is dropped
        ny = np.sign(dy) * np.abs(dy / b[:, None]) ** (n - 1) / b[:, None]
        nz = np.sign(dz) * np.abs(dz / a0[:, None]) ** (n - 1) / a0[:, None]
        down = ny / np.maximum(np.hypot(ny, nz), 1e-12) < -0.9
        seg = np.hypot(np.diff(y, axis=1), np.diff(z, axis=1))
        cum = np.concatenate([np.zeros((len(xs), 1)), np.cumsum(seg, axis=1)], axis=1)
        total = cum[:, -1]
        n_a = int(np.clip(np.max(total) / spacing, 16, 4000))
        q = (np.arange(n_a) + 0.5) / n_a  # shares of each section's perimeter
        rows = np.arange(len(xs))
        flat = (cum / total[:, None] + 2 * rows[:, None]).ravel()  # monotone over all sections
        at = np.searchsorted(flat, (q[None] + 2 * rows[:, None]).ravel(), side="right") - 1
        at = np.clip(at, 0, flat.size - 2)
        w = (q[None] + 2 * rows[:, None]).ravel() - flat[at]
        w = np.clip(w / np.maximum(flat[at + 1] - flat[at], 1e-12), 0, 1)
        yf, zf, df = y.ravel(), z.ravel(), down.ravel()
        ys_ = yf[at] + w * (yf[at + 1] - yf[at])
        zs_ = zf[at] + w * (zf[at + 1] - zf[at])
        keep = ~(df[at] & df[np.minimum(at + 1, flat.size - 1)])
        x = np.repeat(xs, n_a)
        # sections shorter than the longest are sampled denser; thinning evens them out
        skin = thin(np.stack([x, ys_, zs_], 1)[keep], spacing)
        caps = [self._cap(x_end, spacing) for x_end, on in zip((self.x_r, self.x_f), self.caps) if on]
        pts = np.concatenate([skin, *caps])
        pts = pts[~self.in_wheels(pts, margin=0.2 * spacing)]
        return np.concatenate([pts, self._wheel_points(spacing)])

    def _cap(self, x_end: float, spacing: float) -> np.ndarray:
        u = self.u(np.array([x_end]))
        top, bot = float(self.top(u)[0]), float(min(self.bottom(u)[0], self.top(u)[0] - 1e-3))
        w = float(self.half_width(u)[0])
        ys = np.arange(bot, top, spacing)
        zs = np.arange(self.z0 - w, self.z0 + w, spacing)
        yy, zz = np.meshgrid(ys, zs, indexing="ij")
        p = np.stack([np.full(yy.size, x_end), yy.ravel(), zz.ravel()], 1)
        rho, _ = self._rho(p)
        return p[rho <= 1]

    def _wheel_points(self, spacing: float) -> np.ndarray:
        r = self.wheel_radius
        out = []
        for c, outer, inner in self.wheels():
            n_a = int(np.clip(2 * np.pi * r / spacing, 12, 2000))
            a = np.linspace(0, 2 * np.pi, n_a, endpoint=False)
            zs = np.linspace(inner, outer, max(int(abs(outer - inner) / spacing), 2))
            aa, zz = np.meshgrid(a, zs, indexing="ij")
            tread = np.stack([c[0] + r * np.cos(aa.ravel()), c[1] + r * np.sin(aa.ravel()), zz.ravel()], 1)
            tread = tread[np.sin(aa.ravel()) > -0.9]  # the contact patch faces the ground
            rr = np.arange(spacing / 2, r, spacing)
            disc = []
            for ri in rr:  # rings of the two faces (≤ r / spacing rings, not points)
                k = max(int(2 * np.pi * ri / spacing), 6)
                aj = np.linspace(0, 2 * np.pi, k, endpoint=False)
                disc.append(np.stack([c[0] + ri * np.cos(aj), c[1] + ri * np.sin(aj)], 1))
            disc = np.concatenate(disc) if disc else np.zeros((0, 2))
            faces = [np.c_[disc, np.full(len(disc), zf)] for zf in (outer, inner)]
            out.append(np.concatenate([tread, *faces]))
        pts = np.concatenate(out)
        return pts[~self.inside(pts)]


def thin(points: np.ndarray, size: float) -> np.ndarray:
    """One point per voxel of edge ``size`` (the first in each)."""
    return points[thin_index(points, size)]


def thin_index(points: np.ndarray, size: float) -> np.ndarray:
    """Indices (ascending) of :func:`thin`'s points."""
    if len(points) == 0:
        return np.zeros(0, np.intp)
    key = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


def _highest(tops):
    """Highest roof knot: a float, or (G, 1) for a batch of roof lines (G, K)."""
    t = np.asarray(tops, dtype=np.float64)
    return float(t.max()) if t.ndim == 1 else t.max(axis=-1, keepdims=True)


def _interp_knots(u, tops):
    """The roof line, piecewise linear over equally spaced knots, at u ∈ [0, 1]; ``tops``
    (K,) or a batch (G, K) with u (G, N)."""
    t = np.asarray(tops, dtype=np.float64)
    k = t.shape[-1]
    s = np.asarray(u, dtype=np.float64) * (k - 1)
    i = np.clip(np.floor(s).astype(np.intp), 0, k - 2)
    w = s - i
    if t.ndim == 1:
        lo, hi = t[i], t[i + 1]
    else:
        lo, hi = np.take_along_axis(t, i, axis=-1), np.take_along_axis(t, i + 1, axis=-1)
    return lo + w * (hi - lo)


# --- fitting -------------------------------------------------------------------------
_NAMES = ("x_r", "x_f", "z0", "half", "taper", "clearance", "rise", "exponent", "tumblehome", "belt")


def _pack(body: Body) -> np.ndarray:
    return np.array([getattr(body, k) for k in _NAMES] + list(body.tops))


def _batch(V: np.ndarray, template: Body) -> Body:
    """G bodies in one: parameter arrays (G, 1), roof lines (G, K) (for :meth:`Body.distance`)."""
    return replace(template, **{k: V[:, i:i + 1] for i, k in enumerate(_NAMES)}, tops=V[:, len(_NAMES):])


def _unpack(v: np.ndarray, template: Body) -> Body:
    return replace(template, **{k: float(v[i]) for i, k in enumerate(_NAMES)},
                   tops=tuple(float(t) for t in v[len(_NAMES):]))


def far_wheel_length(points: np.ndarray, ground: float, height: float, x_seen: float, direction: int,
                     z0: float | None = None, half: float | None = None, min_points: int = 3) -> float | None:
    """Length of a vehicle seen from one end, from the far wheel, or None.

    Seen from one end (an aisle), the far tyres show through the gaps between parked
    vehicles at the bottom, their near side first: the low points (below 0.4 r) beyond
    mid-length follow the tread's arc, whose centre is the far axle (:func:`_arc_centre`;
    put 0.8 r behind the nearest of them, as before, the length read 0.5 % long on
    average in the aisle views of the completion benchmark, now 0.07 %). The far axle
    lies (1 + wheelbase) / 2 of the length from the seen end (wheelbase / length about 0.58–0.62 for cars, vans and pickups alike, e.g. Golf
    2.64/4.28 m, Passat 2.79/4.77 m, Transit Custom 2.93/4.97 m: ±1.3 % of the length,
    against ±12 % for the length from the width). ``direction``: +1 if the hidden end is
    at larger x. With the symmetry plane ``z0`` and half-width ``half``, tyres must stand
    at the sides: low points in the middle half of the width (a wheel stop, a kerb, floor
    left over — under a vehicle the floor is hidden) refuse the estimate when they are as
    many as half the outer ones. None without ``min_points`` such points or when the
    length would be shorter than the observation or over 1.4 × it (clutter, not a tyre)."""
    r = WHEEL_RADIUS * height
    low = points[points[:, 1] < ground + 0.4 * r]
    t = direction * (low[:, 0] - x_seen)  # distance from the seen end
    span = float(np.ptp(points[:, 0]))
    keep = t > 0.5 * span  # beyond mid-length
    if z0 is not None and half is not None:
        middle = keep & (np.abs(low[:, 2] - z0) < 0.5 * half)
        if middle.sum() >= max(min_points, 0.5 * (keep & ~middle).sum()):
            return None
        keep &= ~middle
    if keep.sum() < min_points:
        return None
    # the tyre's near edge (the 5th percentile: a few strays nearer do not count); the
    # axle lies at most 0.8 r beyond it, on the circle the tread arc follows
    edge = float(np.percentile(t[keep], 5))
    axle = _arc_centre(t[keep], low[keep, 1], edge, edge + 1.6 * r, r, ground)
    length = axle / ((1 + WHEELBASE) / 2)
    return length if span <= length <= 1.4 * span else None


def _arc_centre(x: np.ndarray, y: np.ndarray, lo: float, hi: float, r: float, ground: float) -> float:
    """x in [lo, hi] of the centre (one radius above ``ground``) of the circle of radius
    ``r`` whose arc the points (x, y) follow best: each point counts its distance from the
    circle up to 0.2 r (robust to the tyre's side wall, sills, strays); steps of r / 40."""
    grid = np.linspace(lo, hi, int(round((hi - lo) / (0.025 * r))) + 1)
    d = np.hypot(x[None] - grid[:, None], y[None] - (ground + r))
    return float(grid[int(np.argmin(np.minimum(np.abs(d - r), 0.2 * r).sum(axis=1)))])


def _from_end(x: np.ndarray, end: int) -> np.ndarray:
    """How far each point lies along X from the view's extreme at ``end`` (−1: the least x,
    +1: the greatest); an end's last slice of depth d is ``_from_end(x, end) < d``."""
    return x.max() - x if end > 0 else x - x.min()


def cut_end(points: np.ndarray, ground: float, height: float, depth: float = 0.03) -> int:
    """Of a view too short to be a whole vehicle, the end where it was cut off (−1 or +1):
    the one whose extreme slice stands as high as the slice behind it. A real end drops
    towards its bumper (bonnet, boot, the rounding of an upright tail); a view cut off by an
    obstacle ends in a section as tall as the one before it."""
    x = points[:, 0]
    ratio = {}
    for end in (-1, 1):
        t = _from_end(x, end)
        last, inner = points[t < depth, 1], points[(t >= depth) & (t < 3 * depth), 1]
        if len(last) < 5 or len(inner) < 5:
            ratio[end] = 0.0
            continue
        ratio[end] = (np.percentile(last, 95) - ground) / max(np.percentile(inner, 95) - ground, 1e-9 * height)
    return 1 if ratio[1] >= ratio[-1] else -1


def end_seen(points: np.ndarray, ground: float, height: float, end: int, depth: float = 0.03) -> bool:
    """Whether an end face was observed: its extreme slice holds a share of the points,
    reaches down to bumper height, spans a fifth of the height (bumper to bonnet; a roof
    or bonnet edge cut off by occlusion does not) and is a face (:func:`face_fill`: a body
    cut off by an occluder, or by the end of the view, shows its side panels and roof edge
    in its last slice and nothing between them), where the slice holds enough points to
    tell (``FACE_MIN_POINTS``)."""
    sel = _from_end(points[:, 0], end) < depth
    y = points[sel, 1]
    return bool(len(y) >= max(5, 0.002 * len(points)) and np.percentile(y, 5) < ground + 0.4 * height
                and np.ptp(np.percentile(y, [5, 95])) > 0.2 * height
                and (len(y) < FACE_MIN_POINTS or face_fill(points, sel, ground, height) >= FACE_FILL))


# share of the middle of an end's lower half that an end face seen fills (:func:`face_fill`).
# On the tune split's garage vehicles (71, end faces seen from the aisle, and the same
# vehicles with their seen end cut away): seen faces 0.66 at the 5th percentile (1.0 median),
# the slices where a cut left the body 0 median, 0.12 at the 90th
FACE_FILL = 0.25
# a last slice of fewer points is too sparse to tell a face from a section (a 1 % input's
# end face holds a handful): there the other tests decide alone. On the tune split's
# robustness protocol (10 garage vehicles) the face test on every slice read F@5 cm from
# 1 % 0.650 → 0.641; from 30 points on 0.649 (cut ends recall@1 % 0.149 → 0.143)
FACE_MIN_POINTS = 30


def face_fill(points: np.ndarray, sel: np.ndarray, ground: float, height: float) -> float:
    """Share of the cells of a 4 × 4 grid over the middle half of the width (the observed
    width above 0.35 of the height) and the lower half of the height (0.1–0.55: bumper,
    number plate, lights) that the points ``sel`` of an end slice fall in."""
    above = points[points[:, 1] > ground + 0.35 * height]
    if len(above) < 2:
        return 0.0
    z_lo, z_hi = np.percentile(above[:, 2], [1, 99])
    sl = points[sel]
    zb = np.floor((sl[:, 2] - z_lo) / max(z_hi - z_lo, 1e-9) * 8).astype(np.int64) - 2
    yb = np.floor((sl[:, 1] - ground - 0.1 * height) / (0.9 * height) * 8).astype(np.int64)
    ok = (zb >= 0) & (zb < 4) & (yb >= 0) & (yb < 4)
    return float(len(np.unique(zb[ok] * 4 + yb[ok])) / 16)


# share of a view's points in an end's last slice (3 % of the extent) from which the view
# stops abruptly there. On the tune split's 71 garage vehicles with their seen end cut away:
# the cut ends 2.4–15 % (5th percentile 3.7 %), the unseen far ends 0.05–1.2 %; a rounded
# nose that failed the end-face test holds 0.1–0.3 % at its tip
ABRUPT = 0.015


def _last_slice(points: np.ndarray, end: int, depth: float = 0.03) -> int:
    """Points in a view's last slice (``depth`` along X) at ``end``, when it stops abruptly
    there (≥ ``ABRUPT`` of its points: a full section, cut off by an occluder or where a part
    was cut away); 0 where it fades out towards that end."""
    k = int(np.count_nonzero(_from_end(points[:, 0], end) < depth))
    return k if k >= ABRUPT * len(points) else 0


def _abrupt_share(points: np.ndarray, end: int, depth: float = 0.03) -> float:
    """Of an extension at two unseen ends, the share that goes to ``end``. A view cut off
    by an occluder (or where a part was cut away) stops in a full section, ≥ ``ABRUPT`` of
    its points in the last slice; a view that fades out towards an end it never saw holds
    few there. Ends that stop abruptly share the extension in proportion to their last
    slices' points; with none, or no difference, half each."""
    n = {e: _last_slice(points, e, depth) for e in (-1, 1)}
    total = n[-1] + n[1]
    return 0.5 if total == 0 else n[end] / total


def fit_body(points: np.ndarray, z0: float, symmetric: bool, *, ground: float | None = None,
             z0_weight: float = 5.0, seed: int = 0, max_evaluations: int = 60, max_points: int = 600,
             evidence: np.ndarray | None = None) -> tuple[Body, dict]:
    """Fit a :class:`Body` to canonical points (N, 3) with symmetry plane estimate z0.

    ``evidence``: every measured point, when ``points`` are those the surface is fitted to
    (returns off the surface left out): the ends seen and the wheels are read from it — a
    tyre seen through the gap beside the vehicle is a handful of isolated returns, just
    what an outlier pass flags; and the body spans at least every measured point.

    ``symmetric``: z0 comes from mirror evidence (held near it with ``z0_weight``);
    otherwise it is a guess from a width prior and the fit may move it. ``ground``: the
    canonical y of the ground when known.
    """
    rng = np.random.default_rng(seed)
    p = points if len(points) <= max_points else points[rng.choice(len(points), max_points, replace=False)]
    roof = float(np.percentile(points[:, 1], 99.5))
    # the lowest point bar a few (noise): tyres touch the ground, and a view that reaches
    # down shows a handful of points of their contact; the 0.5th percentile used before
    # lay 0.08 of the height up in the aisle views, 0.13 in the front views
    k = min(max(3, len(points) // 20000), len(points) - 1)
    lowest = float(np.partition(points[:, 1], k)[k])
    ev = points if evidence is None else evidence
    x_lo, x_hi = float(ev[:, 0].min()), float(ev[:, 0].max())  # the extent measured
    above = points[:, 1] > lowest + 0.35 * (roof - lowest)
    dz = np.abs(points[above, 2] - z0) if above.any() else np.abs(points[:, 2] - z0)
    half = float(np.percentile(dz, 99))
    if not symmetric:
        half = max(half, (x_hi - x_lo) / (2 * LENGTH_PER_WIDTH))
    if ground is None:
        # a view from above never reaches the ground: a vehicle is about as high as
        # 0.86 × its width (0.8 sedan … 0.97 van); a view that saw less was cut off
        ground = lowest if roof - lowest > 0.7 * 2 * half else roof - HEIGHT_PER_WIDTH * 2 * half
    # a degenerate observation (a plane, a line) still gets a well-posed fit
    height = max(roof - ground, 0.05 * (x_hi - x_lo), 1e-3)
    half = max(half, 1e-3)
    if not symmetric:  # one side seen: the width is a prior from length and height
        half = max(half, 0.25 * ((x_hi - x_lo) / LENGTH_PER_WIDTH + height / HEIGHT_PER_WIDTH))
    # unseen ends: extend to the length the far wheel gives, else a typical one for the width
    seen = {e: end_seen(ev, ground, height, e) for e in (-1, 1)}
    truncated = None
    zs = points[above, 2] if above.any() else points[:, 2]
    seen_width = float(np.ptp(np.percentile(zs, [0.5, 99.5])))  # about a lower bound of the width
    if seen[-1] and seen[1] and x_hi - x_lo < MIN_LENGTH_PER_WIDTH * seen_width:
        # both ends look seen, but no car is this short for its (measured) width: the view
        # was cut off at one end (a neighbour, a pillar) and the section there, standing
        # full height to the last slice, passed for an end face
        truncated = cut_end(ev, ground, height)
        seen[truncated] = False
    length = max(x_hi - x_lo, 2 * half * LENGTH_PER_WIDTH)
    length_from = "width"  # of an end never seen
    if seen[-1] != seen[1]:  # one end seen: the far wheel, when it shows, gives the length
        by_wheel = far_wheel_length(ev, ground, height, x_hi if seen[1] else x_lo, -1 if seen[1] else 1,
                                    z0=z0, half=half)
        if by_wheel is not None:
            length, length_from = max(x_hi - x_lo, by_wheel), "far wheel"
    extra = length - (x_hi - x_lo)
    if extra <= 0 or (seen[-1] and seen[1]):
        length_from = "observed"
    x_r, x_f = x_lo, x_hi
    if extra > 0 and not (seen[-1] and seen[1]):
        if seen[1]:
            x_r -= extra
        elif seen[-1]:
            x_f += extra
        else:  # neither end seen: the view stops abruptly where it was cut off
            rear = _abrupt_share(ev, -1)
            x_r, x_f = x_r - extra * rear, x_f + extra * (1 - rear)
    n_knots = K  # (fewer knots for sparse inputs make their roof line differ more, not less)
    knots = np.linspace(x_r, x_f, n_knots)
    tops = np.full(n_knots, np.nan)
    step = (x_f - x_r) / (n_knots - 1)
    order = np.argsort(points[:, 0])
    xs = points[order, 0]
    central = np.zeros(n_knots, bool)  # the roof's middle seen at this knot
    for i, xk in enumerate(knots):  # ≤ K knots, each a slice of the sorted points
        a, b = np.searchsorted(xs, [xk - step / 2, xk + step / 2])
        if b - a >= 5:
            sl = points[order[a:b]]
            tops[i] = np.percentile(sl[:, 1], 98)
            central[i] = np.count_nonzero(np.abs(sl[:, 2] - z0) < 0.5 * half) >= 5
    ok = np.isfinite(tops)
    measured = ok.copy()
    tops = np.interp(knots, knots[ok], tops[ok]) if ok.any() else np.full(n_knots, ground + height)
    prior_tops, prior_mask = _far_end_prior(tops, central, measured, ground, height, seen)
    tops = np.where(prior_mask, prior_tops, tops)
    body = Body(x_r=x_r, x_f=x_f, z0=z0, ground=ground, half=half, taper=0.1,
                clearance=0.12 * height, rise=0.08 * height, exponent=5.0, tumblehome=0.15,
                belt=0.6, tops=tuple(tops), knots_x=(x_r, x_f))

    free_r, free_f = seen[-1] or extra <= 0, seen[1] or extra <= 0
    v0 = _pack(body)
    # ground clearance of cars is 0.10–0.13 × their height (0.13–0.25 m); wheel points
    # would pull the sills down to the ground, so it stays near that
    lo = np.r_[x_r - 0.05, x_f - 0.05, z0 - 0.1, 0.5 * half, 0.0, 0.105 * height, 0.0, 2.0, 0.0, 0.35,
               np.full(n_knots, ground + 0.15 * height)]
    # nothing of the vehicle is much higher than its highest observed point
    hi = np.r_[x_r + 0.05, x_f + 0.05, z0 + 0.1, 1.5 * half + 1e-3, 0.3, 0.135 * height, 0.2 * height,
               12.0, 0.45, 0.85, np.full(n_knots, ground + 1.03 * height)]
    if not free_r:
        lo[0], hi[0] = x_r - 1e-9, x_r + 1e-9
    if not free_f:
        lo[1], hi[1] = x_f - 1e-9, x_f + 1e-9
    v0 = np.clip(v0, lo + 1e-9, hi - 1e-9)
    sqrt_n = math.sqrt(len(p))
    # width from the length and from the height (mean of the two typical ratios)
    prior_half = 0.25 * ((x_f - x_r) / LENGTH_PER_WIDTH + height / HEIGHT_PER_WIDTH)
    f_scale = 0.004

    # the priors are linear in the parameters: rows A v − c
    n_g, n_v = len(_NAMES), len(v0)
    rows_a, rows_c = [], []

    def prior(cols, weights, target):
        r = np.zeros(n_v)
        r[cols] = weights
        rows_a.append(r)
        rows_c.append(target)

    s = ROOF_SMOOTHING * sqrt_n
    for j in range(n_knots - 1):  # first-difference smoothing of the roof line
        prior([n_g + j, n_g + j + 1], [-s, s], 0.0)
    w = (0.5 if symmetric else 0.3) * sqrt_n * f_scale / max(prior_half, 1e-6)
    prior([_NAMES.index("half")], [w], w * prior_half)  # width
    if symmetric:  # the mirror evidence holds the plane
        prior([_NAMES.index("z0")], [z0_weight * sqrt_n], z0_weight * sqrt_n * z0)
    for j in np.flatnonzero(prior_mask):  # the roof line of a hidden end
        prior([n_g + j], [0.3 * sqrt_n], 0.3 * sqrt_n * prior_tops[j])
    obj = _Objective(body, p, np.array(rows_a), np.array(rows_c), lo, hi, f_scale)
    res = least_squares(obj.residuals, v0, jac=obj.jacobian, bounds=(lo, hi), max_nfev=max_evaluations,
                        # lsmr rather than the exact (SVD) trust-region step: same speed here, and on
                        # the 60-vehicle benchmark F@5 cm 0.866 vs 0.858, KL at 1 % 2.1 vs 2.5
                        ftol=1e-4, xtol=1e-4, tr_solver="lsmr", x_scale="jac")
    fitted = _unpack(res.x, body)
    # an end never seen stays open when its length is a guess from the width (a wrong cap
    # costs more than none), and is closed when the far wheel placed it (aisle views of
    # the completion benchmark: CD-L1 0.041 → 0.037 m)
    placed = length_from == "far wheel"
    fitted = replace(fitted, wheel_x=_wheel_positions(ev, fitted),
                     caps=(seen[-1] or placed, seen[1] or placed))
    d = fitted.distance(p)
    return fitted, {"body_residual_median": float(np.median(d)), "ends_seen": [seen[-1], seen[1]],
                    "fit_evaluations": int(res.nfev), "exponent": fitted.exponent,
                    "tumblehome": fitted.tumblehome, "half_width": fitted.half,
                    "length": fitted.length, "length_from": length_from,
                    "cut_off_end": truncated}


class _Objective:
    """Residuals and forward-difference Jacobian of the body fit.

    Data residuals are robust (soft-L1 on the data only: wheels, mirrors and noise are
    outliers to the body; the priors stay quadratic): r = √(2 f² (√(1 + (d/f)²) − 1)),
    r² the soft-L1 cost. The priors are linear in the parameters, rows ``A v − c``.

    The Jacobian perturbs every parameter in one array pass over G bodies (scipy's own
    finite differences call the residuals once per column group: many small numpy calls
    holding the GIL, so that two task threads could not fit two vehicles at once). A
    point's distance is a minimum over neighbouring sections (:meth:`Body.distance`);
    its derivative is that of the nearest one, so the perturbed bodies are evaluated at
    that section only (a third of the work; equal to differencing the minimum except
    where a step of 10⁻³ changes which section is nearest).
    """

    def __init__(self, body: Body, p: np.ndarray, A: np.ndarray, c: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, f_scale: float):
        self.body, self.p, self.A, self.c, self.lo, self.hi, self.f_scale = body, p, A, c, lo, hi, f_scale

    def _robust(self, d: np.ndarray) -> np.ndarray:
        f = self.f_scale
        return f * np.sqrt(2 * (np.sqrt(1 + (d / f) ** 2) - 1))

    def residuals(self, v: np.ndarray) -> np.ndarray:
        d = _batch(v[None], self.body).distance(self.p, SECTION_OFFSETS)[0]
        return np.r_[self._robust(d), self.A @ v - self.c]

    def jacobian(self, v: np.ndarray) -> np.ndarray:
        h = 1e-3 * np.where(v >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(v))
        h = np.where(v + h > self.hi, -h, h)  # step back from an upper bound
        fixed = (v + h > self.hi) | (v + h < self.lo)
        h = np.where(fixed, 1.0, h)  # a parameter pinned by its bounds gets a zero column
        all_dx = _batch(v[None], self.body)._offset_distances(self.p, SECTION_OFFSETS)[0]
        nearest = np.asarray(SECTION_OFFSETS)[np.argmin(all_dx, axis=0)]
        q = self.p.copy()
        q[:, 0] += nearest
        bodies = _batch(v + np.diag(np.where(fixed, 0.0, h)), self.body)
        d = np.hypot(bodies._section_distance(q), nearest)
        f0 = self._robust(all_dx.min(axis=0))
        return np.vstack([((self._robust(d) - f0) / h[:, None]).T, self.A])


def _far_end_prior(tops: np.ndarray, central: np.ndarray, measured: np.ndarray, ground: float,
                   height: float, seen: dict) -> tuple[np.ndarray, np.ndarray]:
    """Roof line for the knots of an end whose roof was never seen.

    * When the seen end is tall (≥ 0.85 of the height: the upright rear of a van, SUV or
      hatchback), the hidden end is a front: a bonnet at 0.62 of the height over the last
      18 % of the length and a windscreen rising over the next 14 % (typical proportions
      of cars: bonnet 0.55–0.66 of the height over 16–22 % of the length).
    * When the seen end is low, the roof's top (≥ 0.9 of the height) was measured over
      less than 35 % of the length and the roof was seen to drop (a knot measured past it,
      towards the hidden end, below 0.8 of the height; a van seen from in front shows
      only the start of its roof), the cabin is short — a saloon's or a pickup's (roof
      about 0.25–0.3 of the length; hatchbacks, SUVs and vans 0.4–0.75): past the roof's
      end the line drops over 12 % of the length to a deck at 0.63 of the height and stays
      there, whichever the hidden end is — a boot (≈ 0.7), a pickup's bed (0.56 in our
      generator, about 0.7 on real ones) or a bonnet (≈ 0.62). (A longer roof seen
      carries on: an estate, hatchback, SUV or van.)

    Where a knot's slice was measured (the bonnet's or the wings' edges), its measured
    top is a lower bound. Returns (prior heights, which knots)."""
    k = len(tops)
    mask = np.zeros(k, bool)
    prior = tops.copy()
    if central.sum() < 3:
        return prior, mask
    first, last = int(np.argmax(central)), int(k - 1 - np.argmax(central[::-1]))
    roof = float(np.max(tops[central]))
    u = np.linspace(0, 1, k)
    idx = np.flatnonzero(central)
    # the roof's top as far as any slice saw it (off-centre too: a sparse scan's slices
    # rarely hold enough points near the centre line)
    top_knots = np.flatnonzero(measured & (tops >= ground + 0.9 * height))
    short_cabin = len(top_knots) > 0 and u[top_knots[-1]] - u[top_knots[0]] < 0.35
    for hidden, dist in ((1, 1 - u), (-1, u)):
        # the hidden end is at +x (index k−1) when the roof is seen only towards −x
        run = np.arange(last + 1, k) if hidden > 0 else np.arange(0, first)
        if len(run) < 2 or seen[hidden]:
            continue
        seen_end_top = float(np.max(tops[idx[:3]] if hidden > 0 else tops[idx[-3:]]))
        if seen_end_top >= ground + 0.85 * height:
            bonnet = ground + 0.62 * height
            shape = np.where(dist < 0.18, bonnet,
                             np.where(dist < 0.32, bonnet + (roof - bonnet) * (dist - 0.18) / 0.14, roof))
        elif short_cabin and _drop_seen(tops, measured, top_knots, hidden, ground + 0.8 * height):
            end = u[top_knots[-1]] if hidden > 0 else u[top_knots[0]]
            beyond = (u - end) * hidden  # from the roof's end towards the hidden end
            deck = ground + 0.63 * height
            shape = np.where(beyond < 0.12, roof + (deck - roof) * beyond / 0.12, deck)
            run = np.flatnonzero(beyond > 0)
        else:
            continue
        shape = np.where(measured, np.maximum(shape, tops), shape)
        prior[run] = shape[run]
        mask[run] = True
    return prior, mask


def _drop_seen(tops, measured, top_knots, hidden: int, below: float) -> bool:
    """Whether a knot measured past the roof's top, towards the hidden end, lies lower than
    ``below``: the roof was seen to end (rear window, tailgate of a cabin). A view that stops
    on the roof (a van seen from in front) says nothing of the cabin's length."""
    edge = top_knots[-1] if hidden > 0 else top_knots[0]
    k = np.arange(len(tops))
    past = measured & ((k > edge) if hidden > 0 else (k < edge))
    return bool(np.any(tops[past] < below))


def _wheel_positions(points: np.ndarray, body: Body) -> tuple:
    """Wheel centres along x, near the prior wheelbase: the centre (at one radius above
    the ground) of the circle that the low points' tread arc follows best (robust: each
    point counts its distance from the circle up to 0.2 r). Seen from one end, only the
    near half of a tyre shows; the median x of its points, used before, lay about half a
    radius off (aisle views of the completion benchmark: 14.5 → 1.3 cm mean error)."""
    r = body.wheel_radius
    low = points[points[:, 1] < body.ground + 0.6 * r]
    out = []
    for x in (body.x_r + body.length * (1 - WHEELBASE) / 2, body.x_f - body.length * (1 - WHEELBASE) / 2):
        near = low[np.abs(low[:, 0] - x) < 1.2 * r]
        if len(near) < 20 or np.ptp(near[:, 0]) < 0.4 * r:  # no arc to go by
            out.append(x)
            continue
        out.append(_arc_centre(near[:, 0], near[:, 1], x - 1.2 * r, x + 1.2 * r, r, body.ground))
    return tuple(out)
