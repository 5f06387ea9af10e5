"""Parametric vehicle bodies: sedan, hatchback, SUV, van, pickup.

A body is lofted along its length: at each station the cross-section is a super-ellipse
between the underbody and the roof-line profile of its body type, narrowed above the belt
line (tumblehome) and at the bumpers; four wheels stick out below and beside it. The mesh
is in the vehicle frame: x forward (nose at +x), y left, z up, origin on the ground at the
centre of the footprint. Dimensions are drawn per type from ranges typical of European
cars (length/width/height in metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._mesh import Mesh, concat, cylinder

BODY_TYPES = ("sedan", "hatchback", "suv", "van", "pickup")

# (length, width, height) ranges in metres per type.
_DIMENSIONS = {
    "sedan": ((4.40, 4.90), (1.75, 1.86), (1.38, 1.50)),
    "hatchback": ((3.80, 4.30), (1.68, 1.80), (1.42, 1.56)),
    "suv": ((4.40, 4.90), (1.82, 1.96), (1.62, 1.80)),
    "van": ((4.80, 5.30), (1.90, 2.05), (1.85, 1.97)),
    "pickup": ((5.00, 5.40), (1.85, 2.00), (1.75, 1.90)),
}
# Roof-line profile: (u, z/H) from the rear bumper (u=0) to the front bumper (u=1).
_PROFILES = {
    "sedan": [(0, .50), (.04, .68), (.22, .70), (.36, .96), (.42, 1), (.62, 1), (.74, .70),
              (.80, .64), (.97, .60), (1, .45)],
    "hatchback": [(0, .52), (.03, .76), (.10, .96), (.18, 1), (.60, 1), (.75, .68),
                  (.82, .62), (.97, .58), (1, .45)],
    "suv": [(0, .55), (.03, .94), (.08, 1), (.66, 1), (.78, .72), (.84, .66), (.97, .63),
            (1, .50)],
    "van": [(0, .60), (.02, .97), (.05, 1), (.78, 1), (.90, .62), (.97, .55), (1, .45)],
    "pickup": [(0, .50), (.02, .56), (.36, .56), (.37, .97), (.40, 1), (.62, 1), (.72, .72),
               (.78, .66), (.97, .62), (1, .48)],
}
_CLEARANCE = {"sedan": 0.16, "hatchback": 0.16, "suv": 0.22, "van": 0.20, "pickup": 0.24}
_BELT = 0.62  # belt line as a fraction of H: the greenhouse above it narrows
_TUMBLEHOME = 0.22  # fraction by which the roof is narrower than the body
_N_STATIONS, _N_SECTION, _EXPONENT = 48, 32, 6.0


@dataclass(frozen=True)
class VehicleSpec:
    """Shape parameters of one vehicle (metres)."""

    body_type: str
    length: float
    width: float
    height: float
    wheel_radius: float
    clearance: float

    @property
    def wheelbase(self) -> float:
        return 0.6 * self.length


def random_spec(rng: np.random.Generator, body_type: str | None = None,
                types: tuple[str, ...] = BODY_TYPES) -> VehicleSpec:
    """Draw a vehicle of ``body_type`` (random among ``types`` if None)."""
    body_type = body_type or str(rng.choice(types))
    (l0, l1), (w0, w1), (h0, h1) = _DIMENSIONS[body_type]
    height = float(rng.uniform(h0, h1))
    return VehicleSpec(
        body_type=body_type,
        length=float(rng.uniform(l0, l1)),
        width=float(rng.uniform(w0, w1)),
        height=height,
        wheel_radius=float(np.clip(0.2 * height + rng.uniform(-0.01, 0.03), 0.29, 0.40)),
        clearance=_CLEARANCE[body_type],
    )


def body_mesh(spec: VehicleSpec) -> Mesh:
    """Closed lofted body (no wheels) in the vehicle frame."""
    u = np.linspace(0.0, 1.0, _N_STATIONS)
    prof = np.array(_PROFILES[spec.body_type])
    z_top = np.interp(u, prof[:, 0], prof[:, 1]) * spec.height
    ends = np.clip((np.abs(2 * u - 1) - 0.7) / 0.3, 0, 1)
    z_bot = spec.clearance + 0.16 * ends**2
    z_top = np.maximum(z_top, z_bot + 0.15)
    half_w = spec.width / 2 * (1 - 0.12 * ends**3)
    x = (u - 0.5) * spec.length
    t = np.linspace(0, 2 * np.pi, _N_SECTION, endpoint=False)
    ct, st = np.cos(t), np.sin(t)
    ey = np.sign(ct) * np.abs(ct) ** (2 / _EXPONENT)
    ez = np.sign(st) * np.abs(st) ** (2 / _EXPONENT)
    zc, hh = (z_top + z_bot) / 2, (z_top - z_bot) / 2
    z = zc[:, None] + hh[:, None] * ez[None, :]
    belt = _BELT * spec.height
    narrowing = np.clip((z - belt) / np.maximum(spec.height - belt, 1e-6), 0, 1)
    y = half_w[:, None] * ey[None, :] * (1 - _TUMBLEHOME * narrowing)
    xs = np.broadcast_to(x[:, None], z.shape)
    vertices = np.stack([xs, y, z], axis=-1).reshape(-1, 3)
    m = _N_SECTION
    i = np.arange(_N_STATIONS - 1)[:, None] * m
    j = np.arange(m)[None, :]
    a, b = i + j, i + (j + 1) % m
    c, d = a + m, b + m
    # Cross-section runs counter-clockwise seen from +x, so (a, b, d) faces outward.
    side = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    rear_c = len(vertices)
    front_c = rear_c + 1
    centres = np.array([[x[0], 0, zc[0]], [x[-1], 0, zc[-1]]])
    last = (_N_STATIONS - 1) * m
    jj = np.arange(m)
    rear = np.stack([np.full(m, rear_c), (jj + 1) % m, jj], 1)
    front = np.stack([np.full(m, front_c), last + jj, last + (jj + 1) % m], 1)
    return Mesh(np.concatenate([vertices, centres]),
                np.concatenate([side, rear, front]).astype(np.int32))


def wheel_centres(spec: VehicleSpec) -> np.ndarray:
    """(4, 3) wheel centres in the vehicle frame (front left, front right, rear ...)."""
    x = spec.wheelbase / 2
    y = spec.width / 2 - 0.09
    r = spec.wheel_radius
    return np.array([[x, y, r], [x, -y, r], [-x, y, r], [-x, -y, r]])


WHEEL_WIDTH = 0.22


def wheel_meshes(spec: VehicleSpec) -> list[Mesh]:
    out = []
    for c in wheel_centres(spec):
        half = np.array([0, WHEEL_WIDTH / 2, 0])
        out.append(cylinder(c - half, c + half, spec.wheel_radius, segments=20))
    return out


def vehicle_mesh(spec: VehicleSpec) -> tuple[Mesh, np.ndarray]:
    """Body and wheels; also a per-triangle part code (0 body, 1 wheel)."""
    body = body_mesh(spec)
    wheels = wheel_meshes(spec)
    mesh = concat([body, *wheels])
    part = np.zeros(mesh.n_triangles, np.uint8)
    part[body.n_triangles :] = 1
    return mesh, part


def inside_wheels(spec: VehicleSpec, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Mask of vehicle-frame ``points`` strictly inside any wheel cylinder."""
    inside = np.zeros(len(points), bool)
    for c in wheel_centres(spec):
        d = points - c
        radial = np.hypot(d[:, 0], d[:, 2])
        inside |= (radial < spec.wheel_radius - margin) & (np.abs(d[:, 1]) < WHEEL_WIDTH / 2 - margin)
    return inside


def glass_mask(spec: VehicleSpec, points: np.ndarray) -> np.ndarray:
    """Points of the body above the belt line and below the roof skin: windows (low return)."""
    return (points[:, 2] > _BELT * spec.height + 0.05) & (points[:, 2] < spec.height * 0.96)
