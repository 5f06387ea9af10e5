"""Bird's-eye-view rasteriser with a cached pixel → point inverse map.

Paper §Instance Segmentation: the horizontal plane is cut into a grid of resolution Δr;
heights are normalised over the height band (z̄ ∈ [0, 1]) and encoded as a fixed
pseudo-colour R = z̄, G = 0.5, B = 1 − z̄; while rasterising, a sparse inverse mapping
from each pixel to its 3-D point indices is cached so that masks lift back to points.

Heights are measured from the fitted ground plane and the grid lies in the *levelled*
frame (ground normal → +z), so ramps and tilted scans rasterise like flat ones. Per pixel
the image keeps the highest point (what a top-down view sees), the point count and the
mean height. The inverse map is CSR: the points of flat pixel ``p`` are
``indices[indptr[p]:indptr[p + 1]]``, built with one counting sort (as an argsort); lifting a mask gathers the
CSR slices of its pixels with array arithmetic, no loop over pixels or points.

Image convention: row ``i`` covers levelled y ∈ [y0 + iΔr, y0 + (i+1)Δr), column ``j``
covers x likewise; pictures are flipped vertically on save so that +y points up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from .preprocess import Plane, column_max, column_min


def leveling_rotation(normal) -> np.ndarray:
    """Rotation taking unit ``normal`` to +z (Rodrigues; identity if already there)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)
    s, c = np.linalg.norm(v), float(n @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    return np.eye(3) + s * k + (1 - c) * (k @ k)


class _PseudoColour:
    """:attr:`BEVImage.rgb`: the paper's pseudo-colour image (:func:`pseudo_colour`), made
    from the heights on first use unless one was given — the SAM 3 backend and the figures
    read it, the classical segmenter never does (0.05–0.1 s per 10 M points here)."""

    def __set_name__(self, owner, name):
        self.slot = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return None  # (the dataclass field's default: made when read)
        rgb = obj.__dict__.get(self.slot)
        if rgb is None:
            rgb = obj.__dict__[self.slot] = pseudo_colour(obj.height, obj.band)
        return rgb

    def __set__(self, obj, value):
        obj.__dict__[self.slot] = value


@dataclass
class BEVImage:
    """A rasterised cloud: pseudo-colour, per-pixel channels and the inverse map."""

    height: np.ndarray  # (H, W) float32 highest point above ground; NaN where empty
    mean_height: np.ndarray  # (H, W) float32 mean height; NaN where empty
    count: np.ndarray  # (H, W) int32 points per pixel
    resolution: float
    origin_xy: np.ndarray  # (2,) levelled x, y of the grid's lower-left corner
    rotation: np.ndarray  # (3, 3) local → levelled frame
    band: tuple[float, float]  # heights mapped to z̄ = 0 and 1
    pixel_of: np.ndarray  # (N,) int64 flat pixel of each point
    indptr: np.ndarray  # (H·W + 1,) int64
    indices: np.ndarray  # (N,) int64 point indices sorted by pixel
    # (H, W) int32 points per pixel at BODY_BAND heights: a car's lower body, below its
    # mirrors and windows (mirror and glass ghosts bridge the gap between neighbours)
    body_count: np.ndarray | None = None
    # (H, W, 3) uint8 pseudo-colour, empty pixels black: made from ``height`` when first read
    rgb: np.ndarray | None = _PseudoColour()

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape

    @property
    def occupied(self) -> np.ndarray:
        return self.count > 0

    def points_of(self, mask: np.ndarray) -> np.ndarray:
        """Indices (into the rasterised cloud) of all points in the ``mask`` pixels.

        Parameters
        ----------
        mask : (H, W) ndarray of bool

        Returns
        -------
        (K,) ndarray of int64, grouped by pixel in row-major order.
        """
        if mask.shape != self.shape:
            raise ValueError(f"mask shape {mask.shape} != image shape {self.shape}")
        pixels = np.flatnonzero(mask)  # (then the occupied ones: not a whole-image pass per mask)
        pixels = pixels[self.count.ravel()[pixels] > 0]
        return gather_csr(self.indptr, self.indices, pixels)

    def pixel_xy(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Levelled x, y of pixel centres."""
        return self.origin_xy + (np.stack([cols, rows], -1) + 0.5) * self.resolution


def gather_csr(indptr: np.ndarray, indices: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Concatenate ``indices[indptr[r]:indptr[r+1]]`` for every ``r`` in ``rows``, vectorised."""
    starts = indptr[rows]
    counts = indptr[rows + 1] - starts
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.repeat(starts - np.cumsum(counts) + counts, counts)
    return indices[offsets + np.arange(total)]


# heights above ground of a car's lower body: above kerbs and wheel stops (≤ 0.2 m), below
# the side mirrors (their lower edge ≥ 0.85 m on cars; vans' higher) and the windows
BODY_BAND = (0.3, 0.85)


def rasterize(xyz: np.ndarray, ground: Plane, *, resolution: float = 0.05,
              band: tuple[float, float] = (0.05, 2.0), pad: int = 4) -> BEVImage:
    """Rasterise points onto the ground plane.

    Parameters
    ----------
    xyz : (N, 3) ndarray of float64
        Points (usually the preprocessed cloud), local frame.
    ground : Plane
        Fitted ground plane in the same frame.
    resolution : float
        Δr, metres per pixel (default 5 cm).
    band : (float, float)
        Heights above ground normalised to z̄ = 0 and z̄ = 1 (the preprocessing band).
    pad : int
        Empty pixels around the points' bounds.

    Returns
    -------
    BEVImage
    """
    if resolution <= 0:
        raise ValueError(f"resolution must be > 0, got {resolution}")
    n = len(xyz)
    rot = leveling_rotation(ground.normal)
    lev = xyz @ rot[:2].T  # levelled x, y only
    h = ground.height(xyz)
    if n:
        lo = column_min(lev) - pad * resolution
        hi = column_max(lev) + pad * resolution
    else:
        lo, hi = np.zeros(2), np.full(2, resolution)
    width, height_px = (np.floor((hi - lo) / resolution).astype(np.int64) + 1)
    ij = ((lev - lo) * (1.0 / resolution)).astype(np.int64)  # ≥ 0, so truncation = floor
    pixel = ij[:, 1] * width + ij[:, 0]
    npix = int(width * height_px)
    # CSR pixel → points by a counting sort (scipy's COO → CSR), stable within a pixel
    csr = scipy.sparse.csr_matrix((np.ones(n, dtype=np.int8), (pixel, np.arange(n))),
                                  shape=(npix, max(n, 1)))
    indptr = csr.indptr.astype(np.int64)
    order = csr.indices.astype(np.int64)
    count = np.diff(indptr)
    body = np.zeros(npix, dtype=np.int32)
    hmax = np.full(npix, np.nan, dtype=np.float32)
    hmean = np.full(npix, np.nan, dtype=np.float32)
    if n:
        occupied = np.flatnonzero(count)
        hs = h[order]
        hmax[occupied] = np.maximum.reduceat(hs, indptr[occupied])
        in_body = (hs >= BODY_BAND[0]) & (hs <= BODY_BAND[1])
        body[occupied] = np.add.reduceat(in_body, indptr[occupied], dtype=np.int32)
        hmean[occupied] = np.bincount(pixel, weights=h, minlength=npix)[occupied] / count[occupied]
    shape = (int(height_px), int(width))
    hmax, hmean = hmax.reshape(shape), hmean.reshape(shape)
    return BEVImage(
        height=hmax, mean_height=hmean,
        count=count.reshape(shape).astype(np.int32), resolution=float(resolution),
        origin_xy=lo, rotation=rot, band=tuple(band), pixel_of=pixel, indptr=indptr,
        indices=order.astype(np.int64), body_count=body.reshape(shape),
    )


def pseudo_colour(height: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    """The paper's fixed mapping: z̄ = normalised height, (R, G, B) = (z̄, 0.5, 1 − z̄).

    Empty pixels (NaN) are black. Returns (H, W, 3) uint8.
    """
    lo, hi = band
    zbar = np.clip((height - lo) / (hi - lo), 0.0, 1.0)
    rgb = np.stack([zbar, np.full_like(zbar, 0.5), 1.0 - zbar], axis=-1)
    rgb = np.round(rgb * 255.0)
    rgb[~np.isfinite(height)] = 0
    return rgb.astype(np.uint8)
