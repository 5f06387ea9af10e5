"""The in-memory point cloud every stage passes around.

Scans come in UTM-like coordinates (~5e6 m). float32 there loses half a metre, and even
float64 arithmetic is easier to reason about near zero, so a cloud holds *local*
coordinates ``xyz`` (float64) plus a float64 ``origin``: world = origin + xyz.
``index`` is each point's row in the file it was read from; it survives every stage so
any output point can be traced back to the input. ``attributes`` are named 1-D arrays
(intensity, gps_time, red, ..., extra dimensions), one value per point, dtype kept.
``meta`` carries what a writer needs to write the cloud back faithfully (for LAS: version,
point format, scale, offset; see :mod:`zvec_core.io`); it is JSON-serialisable.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np


@dataclass(eq=False)
class PointCloud:
    """Points in local float64 coordinates with a world origin and per-point attributes.

    Parameters
    ----------
    xyz : (N, 3) ndarray of float64
        Local coordinates; world coordinates are ``origin + xyz``.
    origin : (3,) ndarray of float64
        World position of the local frame's origin.
    index : (N,) ndarray of int64, optional
        Original point index; ``arange(N)`` when omitted.
    attributes : dict of str to (N,) or (N, k) ndarray, optional
        Per-point attributes, any numeric dtype; (N, k) for array dimensions.
    meta : dict, optional
        JSON-serialisable format details for faithful write-back.
    """

    xyz: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    index: np.ndarray | None = None
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float64)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"xyz must have shape (N, 3), got {self.xyz.shape}")
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        n = len(self.xyz)
        if self.index is None:
            self.index = np.arange(n, dtype=np.int64)
        else:
            self.index = np.asarray(self.index, dtype=np.int64)
            if self.index.shape != (n,):
                raise ValueError(f"index must have shape ({n},), got {self.index.shape}")
        for name, values in self.attributes.items():
            values = np.asarray(values)
            if values.ndim not in (1, 2) or values.shape[0] != n:
                raise ValueError(
                    f"attribute {name!r} must have shape ({n},) or ({n}, k), got {values.shape}"
                )
            self.attributes[name] = values

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def world(self) -> np.ndarray:
        """(N, 3) ndarray of float64: world coordinates ``origin + xyz``."""
        return self.xyz + self.origin

    @classmethod
    def from_world(
        cls,
        world: np.ndarray,
        *,
        origin: np.ndarray | None = None,
        index: np.ndarray | None = None,
        attributes: dict[str, np.ndarray] | None = None,
        meta: dict | None = None,
    ) -> "PointCloud":
        """Build a cloud from world coordinates, choosing ``origin = floor(min)`` if not given."""
        world = np.asarray(world, dtype=np.float64)
        if origin is None:
            origin = default_origin(world)
        return cls(
            world - origin,
            origin=origin,
            index=index,
            attributes=dict(attributes or {}),
            meta=dict(meta or {}),
        )

    def subset(self, selection: np.ndarray) -> "PointCloud":
        """A new cloud of the selected points (boolean mask or integer indices)."""
        return PointCloud(
            self.xyz[selection],
            origin=self.origin.copy(),
            index=self.index[selection],
            attributes={k: v[selection] for k, v in self.attributes.items()},
            meta=copy.deepcopy(self.meta),
        )

    def with_origin(self, origin: np.ndarray) -> "PointCloud":
        """The same points expressed relative to another origin."""
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        return PointCloud(
            self.xyz + (self.origin - origin),
            origin=origin,
            index=self.index.copy(),
            attributes={k: v.copy() for k, v in self.attributes.items()},
            meta=copy.deepcopy(self.meta),
        )


def default_origin(world: np.ndarray) -> np.ndarray:
    """Whole-metre origin at the lower corner of the points' bounds (zeros if empty)."""
    if len(world) == 0:
        return np.zeros(3)
    lo = np.min(world, axis=0)
    return np.where(np.isfinite(lo), np.floor(lo), 0.0)
