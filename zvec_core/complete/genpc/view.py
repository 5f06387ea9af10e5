"""GenPC stage 1, depth prompting: the view that sees most of the partial, its depth map,
and the map's holes inpainted.

Follows GenPC's ``DepthPrompting.py`` (liannuaa/GenPC, MIT; NOTES.md): cameras on a
Fibonacci sphere at distance 1.6 looking at the centre, Open3D's hidden-point removal on
farthest-point samples of the partial, the camera seeing the most points wins, then the
better of it and its antipode by the summed depth of the points each sees (GenPC's
heuristic). The visible points are projected, their image box rescaled to fill the frame
less ``padding`` (GenPC ``rescale``), splatted as squares of ``point_size`` with near =
bright (0.1 … 0.9, background 0), and the holes — pixels within ``point_size ×
mask_pixel_rate`` of a point that no point painted — inpainted with cv2 (Navier–Stokes by
default).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...config import GenPCViewConfig


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking at the origin. ``rotation`` rows are the camera's right,
    up and forward axes in the canonical frame."""

    eye: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3)
    fov: float  # degrees, vertical

    @classmethod
    def looking_at_origin(cls, eye: np.ndarray, fov: float) -> "Camera":
        eye = np.asarray(eye, dtype=np.float64)
        forward = -eye / np.linalg.norm(eye)
        up = np.array([0.0, 1.0, 0.0])  # canonical frames are Y-up
        if abs(forward @ up) > 0.99:  # looking straight down or up: any horizontal up will do
            up = np.array([0.0, 0.0, 1.0])
        right = np.cross(forward, up)
        right /= np.linalg.norm(right)
        true_up = np.cross(right, forward)
        return cls(eye, np.stack([right, true_up, forward]), float(fov))

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera coordinates: x right, y up, z depth along the view."""
        return (np.asarray(points, dtype=np.float64) - self.eye) @ self.rotation.T

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) image-plane coordinates (tan of the angles, scaled by the focal length)
        and (N,) depths. Points behind the camera get NaN coordinates."""
        c = self.to_camera(points)
        focal = 1.0 / np.tan(np.radians(self.fov) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.where(c[:, 2:3] > 1e-9, focal * c[:, :2] / c[:, 2:3], np.nan)
        return uv, c[:, 2]


def fibonacci_sphere(n: int, radius: float = 1.0) -> np.ndarray:
    """(n, 3) points spread evenly over a sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    y = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return radius * np.column_stack([r * np.cos(phi), y, r * np.sin(phi)])


def visible(points: np.ndarray, eyes: np.ndarray, radius: float) -> np.ndarray:
    """(len(eyes), N) bool: which points each eye sees, by Open3D's hidden-point removal
    (Katz et al. 2007, ``PointCloud.hidden_point_removal(camera, radius)``)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    out = np.zeros((len(eyes), len(points)), bool)
    for i, eye in enumerate(np.asarray(eyes, dtype=np.float64)):
        try:
            _, seen = pcd.hidden_point_removal(eye, radius)
        except RuntimeError:  # a degenerate hull (all points on a line): nothing told apart
            continue
        out[i, np.asarray(seen, dtype=np.int64)] = True
    return out


def farthest_points(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of ``points`` (all of them if fewer)."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if len(points) <= n:
        return np.arange(len(points))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    picked = np.asarray(pcd.farthest_point_down_sample(n).points)
    from scipy.spatial import cKDTree

    return cKDTree(points).query(picked)[1]


def best_view(points: np.ndarray, config: GenPCViewConfig) -> tuple[Camera, np.ndarray]:
    """The camera GenPC prompts from and the (N,) mask of the points it sees.

    The Fibonacci-sphere eye (at or above ``min_elevation``) that sees the most of
    ``hpr_points`` farthest-point samples, or its antipode when that is above
    ``min_elevation`` too and the points it sees sum to a larger depth (GenPC)."""
    points = np.asarray(points, dtype=np.float64)
    eyes = fibonacci_sphere(config.views, config.distance)
    low = np.sin(np.radians(config.min_elevation)) * config.distance
    eyes = eyes[eyes[:, 1] >= low - 1e-9]
    sample = points[farthest_points(points, config.hpr_points)]
    counts = visible(sample, eyes, config.hpr_radius).sum(axis=1)
    eye = eyes[int(np.argmax(counts))]
    best = None
    for e in (eye, -eye) if -eye[1] >= low - 1e-9 else (eye,):
        cam = Camera.looking_at_origin(e, config.fov)
        seen = visible(points, e[None], config.hpr_radius)[0]
        depth_sum = float(cam.to_camera(points[seen])[:, 2].sum())
        if best is None or depth_sum > best[0]:
            best = (depth_sum, cam, seen)
    return best[1], best[2]


@dataclass
class DepthPrompt:
    """What depth prompting hands the image stage, and what fusion reads back from it."""

    camera: Camera
    seen: np.ndarray  # (N,) bool: partial points the camera sees
    pixels: np.ndarray  # (N, 2) float (row, col) of every partial point in the map
    depth: np.ndarray  # (R, R) float32 in [0, 1], raw splatted depth (0: empty)
    holes: np.ndarray  # (R, R) bool: inside the silhouette, painted by no point
    inpainted: np.ndarray  # (R, R) uint8, the depth map handed to the ControlNet

    @property
    def silhouette(self) -> np.ndarray:
        """(R, R) bool: the object's pixels (painted or inpainted)."""
        return (self.depth > 0) | self.holes


def frame(uv: np.ndarray, padding: float) -> tuple[np.ndarray, float]:
    """(centre, scale) that put the box of ``uv`` in the middle of the unit square, its
    longer side ``1 − 2·padding`` long (GenPC ``getUvs(rescale=True)``)."""
    lo, hi = np.nanmin(uv, axis=0), np.nanmax(uv, axis=0)
    span = float(np.max(hi - lo)) or 1.0
    return (lo + hi) / 2, (1.0 - 2.0 * padding) / span


def to_pixels(uv: np.ndarray, centre: np.ndarray, scale: float, resolution: int) -> np.ndarray:
    """(N, 2) float (row, col): image-plane coordinates in a ``resolution``² map, up = up."""
    u = (uv - centre) * scale + 0.5
    return np.column_stack([(1.0 - u[:, 1]) * resolution, u[:, 0] * resolution])


def splat(pixels: np.ndarray, values: np.ndarray, resolution: int, point_size: int,
          nearest: np.ndarray | None = None) -> np.ndarray:
    """(R, R) float32: each point paints a square of side ``2·point_size − 1`` around its
    pixel; where squares overlap the point of smallest ``nearest`` (default: ``values``
    largest) wins. Empty pixels are 0."""
    order_key = -np.asarray(values, float) if nearest is None else np.asarray(nearest, float)
    base = np.floor(pixels).astype(np.int64)
    r = point_size - 1
    offsets = np.array([(dr, dc) for dr in range(-r, r + 1) for dc in range(-r, r + 1)], np.int64)
    cells = (base[:, None, :] + offsets[None]).reshape(-1, 2)
    vals = np.repeat(np.asarray(values, np.float32), len(offsets))
    keys = np.repeat(order_key, len(offsets))
    ok = (cells >= 0).all(axis=1) & (cells < resolution).all(axis=1)
    flat = cells[ok, 0] * resolution + cells[ok, 1]
    vals, keys = vals[ok], keys[ok]
    order = np.lexsort((keys, flat))  # by pixel, then nearest first
    flat, vals = flat[order], vals[order]
    first = np.r_[True, flat[1:] != flat[:-1]]
    image = np.zeros(resolution * resolution, np.float32)
    image[flat[first]] = vals[first]
    return image.reshape(resolution, resolution)


def depth_prompt(points: np.ndarray, config: GenPCViewConfig, camera: Camera | None = None,
                 seen: np.ndarray | None = None) -> DepthPrompt:
    """The depth prompt of a canonical partial: best view (unless ``camera`` and ``seen``
    are given), depth map of the points it sees, holes and the inpainted map."""
    import cv2

    points = np.asarray(points, dtype=np.float64)
    if camera is None or seen is None:
        camera, seen = best_view(points, config)
    uv, depth = camera.project(points)
    centre, scale = frame(uv[seen], config.padding)
    res = config.resolution
    pixels = to_pixels(uv, centre, scale, res)
    d = depth[seen]
    span = float(np.ptp(d)) or 1.0
    near_bright = 0.1 + 0.8 * (1.0 - (d - d.min()) / span)  # GenPC: 0.1 … 0.9, near = bright
    raw = splat(pixels[seen], near_bright, res, config.point_size, nearest=d)
    reach = splat(pixels[seen], np.ones(int(seen.sum())), res, config.point_size * config.mask_pixel_rate)
    holes = (reach > 0) & (raw == 0)
    grey = np.round(raw * 255).astype(np.uint8)
    method = cv2.INPAINT_NS if config.inpaint == "ns" else cv2.INPAINT_TELEA
    inpainted = cv2.inpaint(grey, holes.astype(np.uint8) * 255, config.inpaint_radius, method)
    return DepthPrompt(camera, seen, pixels, raw, holes, inpainted)
