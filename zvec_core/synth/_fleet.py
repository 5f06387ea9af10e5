"""A second way to make vehicles, written apart from the completer's body model and from
the first generator (``_vehicles.py``): each body is a stack of chamfered polygon sections
under a randomised side silhouette, with wheel arches cut out of its lower edge, and then
dressed with the parts real cars carry — side mirrors, roof bars and roof boxes, an open
pickup bed with its tailgate, a spare wheel on the back, a tow bar, a sliding-door rail.
Lengths run from 3.4 m city cars to 6.0 m vans 2.6 m tall and 5.2–5.9 m pickups.

Also the things that stand in a garage's 2 m band and are not vehicles (motorcycles,
bicycles, shopping trolleys, people, pallets, stacked tyres, scooters), and kerbs and wheel
stops. Every mesh is in its own frame: x forward, y left, z up, origin on the ground at the
centre of the footprint.

Families and their ranges are data (:data:`FAMILIES`); the splits in :mod:`.splits`
draw from them with different ranges for ``tune`` and ``report``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._mesh import Mesh, box, concat, cylinder, sample_surface, triangle_normals

# family: (length, width, height) ranges in m, silhouette kind, extras that may be added
FAMILIES = {
    "city": ((3.4, 3.9), (1.60, 1.72), (1.45, 1.60), "hatch"),
    "hatch": ((3.9, 4.4), (1.70, 1.82), (1.42, 1.55), "hatch"),
    "saloon": ((4.4, 5.0), (1.78, 1.90), (1.40, 1.50), "notch"),
    "estate": ((4.6, 5.0), (1.78, 1.90), (1.45, 1.58), "estate"),
    "suv": ((4.3, 5.0), (1.82, 2.00), (1.60, 1.85), "estate"),
    "mpv": ((4.4, 4.9), (1.80, 1.95), (1.65, 1.85), "mono"),
    "van": ((5.0, 6.0), (1.95, 2.10), (2.00, 2.60), "van"),
    "pickup": ((5.2, 5.9), (1.85, 2.05), (1.75, 1.95), "pickup"),
}
EXTRAS = ("mirrors", "roof_bars", "roof_box", "spare_wheel", "tow_bar", "door_rail")
TYRE_INSET = 0.20  # the tyres' inner faces stand this far in from the body's side (m)


@dataclass(frozen=True)
class FleetSpec:
    """One vehicle of the second generator (metres)."""

    family: str
    length: float
    width: float
    height: float
    wheel_radius: float
    clearance: float
    wheelbase_frac: float
    nose: float  # bonnet length as a share of the length
    tail: float  # boot / bed length as a share (0 for vans and estates' short overhang)
    roof_drop: float  # how far the bonnet and boot sit below the roof, share of height
    taper: float  # greenhouse narrowing, share of half-width
    extras: tuple[str, ...] = field(default_factory=tuple)

    @property
    def kind(self) -> str:
        return FAMILIES[self.family][3]

    @property
    def wheelbase(self) -> float:
        return self.wheelbase_frac * self.length


def random_fleet_spec(rng: np.random.Generator, family: str | None = None, *,
                      scale: tuple[float, float] = (0.0, 1.0),
                      extras_rate: float = 0.35) -> FleetSpec:
    """A random vehicle; ``scale`` picks the part of each family's size range to draw from
    (``(0, 0.5)``: the smaller half), so that splits can take disjoint proportions."""
    family = family or str(rng.choice(list(FAMILIES)))
    (l0, l1), (w0, w1), (h0, h1), kind = FAMILIES[family]
    lo, hi = scale

    def draw(a, b):
        return float(a + (b - a) * rng.uniform(lo, hi))

    length, width, height = draw(l0, l1), draw(w0, w1), draw(h0, h1)
    wheel = float(np.clip(rng.uniform(0.28, 0.36) + 0.04 * (height > 1.9), 0.27, 0.40))
    nose = {"hatch": (0.16, 0.22), "notch": (0.22, 0.28), "estate": (0.20, 0.26),
            "mono": (0.10, 0.16), "van": (0.06, 0.14), "pickup": (0.18, 0.24)}[kind]
    tail = {"hatch": (0.0, 0.04), "notch": (0.16, 0.22), "estate": (0.0, 0.03),
            "mono": (0.0, 0.03), "van": (0.0, 0.0), "pickup": (0.30, 0.38)}[kind]
    options = [e for e in EXTRAS
               if not (e == "door_rail" and kind != "van")
               and not (e in ("roof_bars", "roof_box") and kind in ("van", "pickup", "notch"))
               and not (e == "spare_wheel" and family not in ("suv", "van"))]
    extras = tuple(e for e in options if e == "mirrors" or rng.random() < extras_rate)
    return FleetSpec(
        family=family, length=length, width=width, height=height, wheel_radius=wheel,
        clearance=float(rng.uniform(0.12, 0.26)),
        wheelbase_frac=float(rng.uniform(0.56, 0.66) if kind != "van" else rng.uniform(0.55, 0.62)),
        nose=float(rng.uniform(*nose)), tail=float(rng.uniform(*tail)),
        roof_drop=float(rng.uniform(0.30, 0.42)), taper=float(rng.uniform(0.10, 0.30)),
        extras=extras)


def silhouette(spec: FleetSpec, x: np.ndarray) -> np.ndarray:
    """Top of the body at ``x`` (m from the centre, nose at +x): a polyline through the
    family's key heights (bumpers, bonnet, screen, roof, rear screen, boot or bed)."""
    L, H = spec.length, spec.height
    deck = H * (1 - spec.roof_drop)
    u = (x + L / 2) / L  # 0 at the rear bumper, 1 at the front
    f, t = 1 - spec.nose, spec.tail
    kind = spec.kind
    if kind == "van":
        keys = [(0, 0.93 * H), (0.015, H), (f - 0.06, H), (f + 0.02, 0.72 * H), (1, 0.62 * H)]
    elif kind == "pickup":
        bed = 0.55 * H
        keys = [(0, bed), (t, bed), (t + 0.01, 0.96 * H), (t + 0.03, H), (f - 0.12, H),
                (f - 0.02, deck), (0.985, deck * 0.96), (1, 0.5 * H)]
    elif kind == "notch":
        keys = [(0, 0.55 * H), (0.03, deck), (t, deck), (t + 0.12, H), (f - 0.17, H),
                (f - 0.02, deck), (0.985, deck * 0.95), (1, 0.5 * H)]
    elif kind == "mono":
        keys = [(0, 0.6 * H), (0.03, 0.97 * H), (0.07, H), (f - 0.16, H), (f, deck * 1.05),
                (0.985, deck), (1, 0.55 * H)]
    else:  # hatch, estate: a steep back
        back = 0.05 if kind == "estate" else 0.10
        keys = [(0, 0.56 * H), (0.02, 0.90 * H), (back, H), (f - 0.16, H), (f - 0.02, deck),
                (0.985, deck * 0.95), (1, 0.5 * H)]
    ku, kz = np.array(keys).T
    return np.interp(u, ku, kz)


def wheel_x(spec: FleetSpec) -> np.ndarray:
    """x of the rear and front axles (the wheelbase sits a little forward of centre)."""
    shift = 0.02 * spec.length
    return np.array([-spec.wheelbase / 2 + shift, spec.wheelbase / 2 + shift])


def _bottom(spec: FleetSpec, x: np.ndarray) -> np.ndarray:
    """Lower edge of the body: the clearance, cut up into an arch over each wheel."""
    z = np.full_like(x, spec.clearance)
    r_arch = spec.wheel_radius + 0.05
    for xw in wheel_x(spec):
        d = np.abs(x - xw)
        inside = d < r_arch
        z[inside] = np.maximum(z[inside], spec.wheel_radius + np.sqrt(r_arch**2 - d[inside] ** 2))
    return np.minimum(z, silhouette(spec, x) - 0.05)


def _half_width(spec: FleetSpec, zeta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Half-width at relative height ``zeta`` (0 bottom, 1 top) of the section at ``x``:
    full below the shoulder, tapering above it; chamfered at the bottom and at the ends."""
    half = spec.width / 2
    shoulder = 0.55
    w = np.where(zeta <= shoulder, 1.0, 1.0 - spec.taper * (zeta - shoulder) / (1 - shoulder))
    w = np.where(zeta < 0.08, 0.93 + 0.07 * zeta / 0.08, w)
    w = np.where(zeta > 0.97, w - 0.10 * (zeta - 0.97) / 0.03, w)
    u = np.abs(x) / (spec.length / 2)
    end = np.clip((u - 0.90) / 0.10, 0, 1)  # rounded corners in plan view
    return half * w * (1 - 0.18 * end**2)


def body_mesh(spec: FleetSpec, stations: int = 60, levels: int = 14) -> Mesh:
    """The closed body: polygon sections (``levels`` heights up each side) lofted along x."""
    L = spec.length
    x = np.linspace(-L / 2, L / 2, stations)
    zb, zt = _bottom(spec, x), silhouette(spec, x)
    zeta = np.linspace(0, 1, levels)
    ring = []
    for i in range(stations):
        z = zb[i] + zeta * (zt[i] - zb[i])
        hw = _half_width(spec, zeta, np.full(levels, x[i]))
        left = np.stack([np.full(levels, x[i]), hw, z], 1)
        right = np.stack([np.full(levels, x[i]), -hw[::-1], z[::-1]], 1)
        ring.append(np.concatenate([left, right]))
    verts = np.concatenate(ring)
    m = 2 * levels
    tris = []
    for i in range(stations - 1):
        a, b = i * m, (i + 1) * m
        k = np.arange(m)
        k1 = (k + 1) % m
        tris.append(np.stack([a + k, b + k, b + k1], 1))
        tris.append(np.stack([a + k, b + k1, a + k1], 1))
    side = np.concatenate(tris)
    v = verts[side]
    if np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() < 0:
        side = side[:, [0, 2, 1]]  # outward winding (positive enclosed volume)
    caps = []
    for end, sign in ((0, -1.0), (stations - 1, 1.0)):
        c = len(verts) + len(caps)
        k = np.arange(m)
        fan = np.stack([np.full(m, c), end * m + k, end * m + (k + 1) % m], 1)
        caps.append((verts[end * m:(end + 1) * m].mean(axis=0), fan, sign))
    verts = np.concatenate([verts, np.array([c for c, _, _ in caps])])
    faces = [side]
    for _, fan, sign in caps:
        n = triangle_normals(Mesh(verts, fan))[:, 0]
        faces.append(fan if np.sum(n) * sign > 0 else fan[:, [0, 2, 1]])
    return Mesh(verts, np.concatenate(faces).astype(np.int32))


def parts(spec: FleetSpec, rng: np.random.Generator | None = None) -> list[tuple[Mesh, str]]:
    """The vehicle as named parts: body, wheels (tyres), and its extras."""
    rng = rng or np.random.default_rng(0)
    out = [(body_mesh(spec), "body")]
    r, half = spec.wheel_radius, spec.width / 2
    for xw in wheel_x(spec):
        for side in (-1, 1):
            y0 = side * (half - TYRE_INSET)
            out.append((cylinder((xw, y0, r), (xw, side * (half - 0.01), r), r, segments=20), "tyre"))
    top = lambda x: float(silhouette(spec, np.array([x]))[0])  # noqa: E731
    f = spec.length / 2 - spec.nose * spec.length
    if "mirrors" in spec.extras:
        zm = top(f) - 0.05 if spec.kind != "van" else 0.7 * spec.height
        for side in (-1, 1):
            out.append((box((f - 0.05, side * (half + 0.09), zm), (0.12, 0.18, 0.11)), "mirror"))
    roof_x = np.linspace(-spec.length / 2, spec.length / 2, 200)
    on_roof = roof_x[silhouette(spec, roof_x) > 0.985 * spec.height]
    if len(on_roof) > 2:
        rx0, rx1 = on_roof[0] + 0.1, on_roof[-1] - 0.1
        rl = max(rx1 - rx0, 0.3)
        if "roof_bars" in spec.extras:
            for side in (-1, 1):
                out.append((box(((rx0 + rx1) / 2, side * 0.8 * half * (1 - spec.taper),
                                 spec.height + 0.04), (rl, 0.04, 0.06)), "roof_bar"))
        if "roof_box" in spec.extras:
            out.append((box(((rx0 + rx1) / 2, 0.0, spec.height + 0.22),
                            (min(rl, 1.9), 0.8, 0.36)), "roof_box"))
    if spec.kind == "pickup":  # the open bed: side walls and a tailgate over the bed floor
        t = spec.tail * spec.length
        bed_floor = 0.55 * spec.height
        rim = bed_floor + 0.45
        x0 = -spec.length / 2
        for side in (-1, 1):
            out.append((box((x0 + t / 2, side * (half - 0.04), (bed_floor + rim) / 2),
                            (t, 0.06, rim - bed_floor)), "bed"))
        out.append((box((x0 + 0.03, 0, (bed_floor + rim) / 2), (0.06, spec.width - 0.08,
                                                                rim - bed_floor)), "tailgate"))
    if "spare_wheel" in spec.extras:
        zc = 0.5 * spec.height
        out.append((cylinder((-spec.length / 2 - 0.22, 0, zc), (-spec.length / 2, 0, zc), r,
                             segments=20), "spare_wheel"))
    if "tow_bar" in spec.extras:
        out.append((cylinder((-spec.length / 2 - 0.12, 0, 0.42), (-spec.length / 2 + 0.05, 0, 0.42),
                             0.035, segments=8), "tow_bar"))
    if "door_rail" in spec.extras:
        out.append((box((-0.15 * spec.length, half + 0.015, 0.62 * spec.height),
                        (0.35 * spec.length, 0.03, 0.05)), "door_rail"))
    return out


def is_glass(spec: FleetSpec, points: np.ndarray) -> np.ndarray:
    """Body points in the greenhouse (windows): above the shoulder, below the roof."""
    top = silhouette(spec, points[:, 0])
    bot = _bottom(spec, points[:, 0])
    zeta = (points[:, 2] - bot) / np.maximum(top - bot, 1e-6)
    return (zeta > 0.62) & (zeta < 0.95)


def underside(spec: FleetSpec, body: Mesh) -> np.ndarray:
    """Triangles of the body's underside (all three corners on its lower edge, the closing
    side of every section): the floor pan and, over each axle, the arch, which
    :func:`_bottom` cuts across the body's whole width."""
    v = body.vertices
    on_edge = v[:, 2] <= _bottom(spec, v[:, 0]) + 1e-9
    return on_edge[body.triangles].all(axis=1)


def outer_surface(spec: FleetSpec, density: float, rng: np.random.Generator) -> np.ndarray:
    """Samples of everything a sensor could see of the vehicle: all parts, less the faces
    pointing straight down, what lies inside the closed body, and the underside inward
    of the tyres' inner faces.

    The last: the body's arches run across its whole width (a tunnel from one wheel to the
    other, :func:`_bottom`), and their sloping roofs pass the facing-down test; inward of
    the tyres they lie under the car, where a scanner carried at 1.2–2.2 m never sees and a
    real car has its floor pan (its wheel wells' liners reach in as far as the tyre). They
    were 10 % of every vehicle's true surface before 2026-12-24, and no completion reached
    them (``benchmarks.generalise``, label-cut completions' median F@5 cm: tune 0.735 with
    them, 0.782 without; report 0.711, 0.754)."""
    import open3d as o3d

    pieces = parts(spec, rng)
    body = pieces[0][0]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(body.vertices.astype(np.float32)),
                        o3d.core.Tensor(body.triangles.astype(np.uint32)))
    out = []
    for mesh, name in pieces:
        down = triangle_normals(mesh)[:, 2] < -0.9
        pts, tri = sample_surface(mesh, density, rng, ~down)
        if name == "body" and len(pts):
            pts = pts[~(underside(spec, mesh)[tri] & (np.abs(pts[:, 1]) < spec.width / 2 - TYRE_INSET))]
        elif len(pts):
            occ = scene.compute_occupancy(o3d.core.Tensor(pts.astype(np.float32))).numpy()
            pts = pts[occ == 0]
        out.append(pts)
    return np.concatenate(out)


# ------------------------------------------------------------------- what is not a vehicle

NEGATIVES = ("motorcycle", "bicycle", "trolley", "person", "pallet", "tyres", "scooter")


def negative_mesh(kind: str, rng: np.random.Generator) -> Mesh:
    """A thing that stands in the band and must not be taken for a vehicle."""
    if kind in ("motorcycle", "scooter"):
        L = rng.uniform(1.9, 2.2) if kind == "motorcycle" else rng.uniform(1.6, 1.9)
        r = 0.32 if kind == "motorcycle" else 0.22
        h = rng.uniform(1.05, 1.25)
        return concat([cylinder((-L / 2 + r, -0.07, r), (-L / 2 + r, 0.07, r), r, 16),
                       cylinder((L / 2 - r, -0.07, r), (L / 2 - r, 0.07, r), r, 16),
                       box((0, 0, 0.65 * h), (L * 0.55, 0.40, 0.45 * h)),
                       box((L / 2 - r - 0.1, 0, h - 0.08), (0.08, 0.75, 0.06))])
    if kind == "bicycle":
        return concat([cylinder((-0.5, -0.02, 0.34), (-0.5, 0.02, 0.34), 0.34, 16),
                       cylinder((0.55, -0.02, 0.34), (0.55, 0.02, 0.34), 0.34, 16),
                       cylinder((-0.5, 0, 0.34), (0.3, 0, 0.9), 0.02, 6),
                       cylinder((0.55, 0, 0.34), (0.45, 0, 1.05), 0.02, 6),
                       box((0.45, 0, 1.05), (0.04, 0.6, 0.03))])
    if kind == "trolley":
        bars = [box((0, s * 0.27, 0.6), (0.9, 0.02, 0.6)) for s in (-1, 1)]
        bars += [box((0, 0, 0.32), (0.9, 0.55, 0.02)), box((0.45, 0, 0.6), (0.02, 0.55, 0.6)),
                 box((-0.5, 0, 1.0), (0.03, 0.55, 0.03))]
        return concat(bars)
    if kind == "person":
        h = rng.uniform(1.6, 1.9)
        return concat([cylinder((0, 0, 0), (0, 0, 0.82 * h), 0.17, 12, radius1=0.2),
                       cylinder((0, 0, 0.84 * h), (0, 0, h), 0.11, 12)])
    if kind == "pallet":
        n = int(rng.integers(0, 3))
        pieces = [box((0, 0, 0.075), (1.2, 0.8, 0.15))]
        pieces += [box((0, 0, 0.15 + 0.3 * k + 0.15), (1.1, 0.7, 0.3)) for k in range(n)]
        return concat(pieces)
    if kind == "tyres":
        n = int(rng.integers(3, 6))
        return concat([cylinder((0, 0, 0.22 * k), (0, 0, 0.22 * (k + 1) - 0.01), 0.33, 20)
                       for k in range(n)])
    raise ValueError(f"unknown negative {kind!r}")
