"""Preprocessing: planes on flat/ramp/tilted/no-ceiling scenes, the height band, and
decoupled denoising checked against Open3D and a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from zvec_core.cloud import PointCloud
from zvec_core.config import BandConfig, DenoiseConfig, PreprocessConfig, load_config
from zvec_core.errors import ConfigError
from zvec_core.preprocess import (
    above_band,
    column_max,
    column_min,
    detect_outliers,
    denoise,
    fit_boundary_planes,
    height_band,
    near_outliers,
    preprocess,
    ransac_plane,
    voxel_downsample,
)
from zvec_core.synth import CLASSES, GarageConfig, make_garage
from zvec_core.synth._garage import outer_surface
from zvec_core.synth._mesh import cylinder, quad, sample_surface
from zvec_core.synth._vehicles import VehicleSpec

from ..conftest import SMALL


def _plane_error_cm(g, name, plane, cls):
    pts = g.cloud.xyz[g.cls == CLASSES[cls]]
    true = g.planes[name]
    fit = pts @ np.asarray(plane.normal) - plane.d
    ref = pts @ np.asarray(true["normal"]) - true["d"]
    return 100 * np.abs(fit - ref).max()


@pytest.mark.parametrize("kind", ["flat", "ramp", "tilted", "no_ceiling", "ramp_tilted"])
def test_plane_recovery(kind):
    opts = {"flat": {}, "ramp": {"ramp_slope": 0.03}, "tilted": {"tilt_deg": 4.0},
            "no_ceiling": {"ceiling": False}, "ramp_tilted": {"ramp_slope": -0.03, "tilt_deg": 3.0}}
    g = make_garage(GarageConfig(seed=21, **{**SMALL, "points": 150_000, "cars": 8},
                                 surface_density=20, **opts[kind]))
    ground, ceiling, info = fit_boundary_planes(g.cloud.xyz)
    assert _plane_error_cm(g, "ground", ground, "floor") < 1.0
    true_up = np.asarray(g.planes["ground"]["normal"])
    assert info["tilt_deg"] == pytest.approx(np.degrees(np.arccos(true_up[2])), abs=0.05)
    if "ceiling" in g.planes:
        assert ceiling is not None
        assert _plane_error_cm(g, "ceiling", ceiling, "ceiling") < 1.0
        assert info["ceiling_height"] == pytest.approx(g.config.ceiling_height, abs=0.01)
    else:
        assert ceiling is None and "ceiling_reason" in info


def test_ramp_keeps_cars_at_both_ends_and_no_floor(ramp_garage):
    g = ramp_garage
    ground, ceiling, _ = fit_boundary_planes(g.cloud.xyz)
    kept = height_band(g.cloud.xyz, ground)
    assert ceiling is None
    # no floor survives anywhere on the 3 % slope (the level rises 0.45 m across it)
    assert kept[g.cls == CLASSES["floor"]].mean() < 0.001
    # cars at the low and the high end keep every point above the band floor
    h = g.cloud.xyz @ np.asarray(g.planes["ground"]["normal"])
    for v in g.vehicles:
        mine = (g.label == v["id"]) & (h > 0.06) & (h < 1.99)
        assert kept[mine].all(), v["center"]
    ys = [v["center"][1] for v in g.vehicles]
    assert max(ys) - min(ys) > 5  # they do span the slope


def test_height_band_keeps_a_195_van_drops_a_245_duct(rng):
    van = VehicleSpec("van", length=5.0, width=2.0, height=1.95, wheel_radius=0.36, clearance=0.2)
    van_pts = outer_surface(van, 800, rng) + [5.0, 5.0, 0.0]
    floor, _ = sample_surface(quad([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]]), 600, rng)
    ceiling, _ = sample_surface(quad([[0, 0, 2.7], [0, 10, 2.7], [10, 10, 2.7], [10, 0, 2.7]]), 600, rng)
    duct, _ = sample_surface(cylinder([0, 2, 2.55], [10, 2, 2.55], 0.1, 24), 800, rng)
    pts = np.concatenate([van_pts, floor, ceiling, duct])
    pts += rng.normal(0, 0.003, pts.shape)
    which = np.repeat([0, 1, 2, 3], [len(van_pts), len(floor), len(ceiling), len(duct)])
    no_denoise = PreprocessConfig(denoise=DenoiseConfig(sor=False, ror=False))
    cleaned, record = preprocess(PointCloud(pts), no_denoise)
    kept = np.zeros(len(pts), bool)
    kept[cleaned.index] = True
    van_band = (which == 0) & (pts[:, 2] > 0.06)
    assert kept[van_band].all()  # roof at 1.95 m included
    assert pts[which == 0, 2].max() > 1.94
    assert not kept[which == 3].any()  # the duct's bottom is at 2.45 m
    assert not kept[which == 2].any() and kept[which == 1].mean() < 0.01
    assert record.ceiling_height == pytest.approx(2.7, abs=0.01)


def test_denoise_removes_outliers_keeps_vehicles(small_garage):
    g = small_garage
    h = g.cloud.xyz @ np.asarray(g.planes["ground"]["normal"])
    band = (h > 0.05) & (h <= 2.0)
    keep, info = denoise(g.cloud.xyz[band])
    label = g.label[band]
    out = label == -2
    removed = ~keep
    recall = (removed & out).sum() / out.sum()
    precision = (removed & out).sum() / removed.sum()
    assert recall > 0.8 and precision > 0.8
    assert (removed & (label >= 0)).sum() / (label >= 0).sum() < 0.005
    assert info["removed"] == removed.sum()


def test_sor_and_ror_match_open3d_on_the_downsampled_copy(small_garage):
    import open3d as o3d

    centroids, _ = voxel_downsample(small_garage.cloud.xyz[:200_000], 0.1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centroids))
    for sor, ror in ((True, False), (False, True)):
        cfg = DenoiseConfig(sor=sor, ror=ror, sor_neighbors=12, sor_std_ratio=2.0,
                            ror_radius=0.25, ror_min_points=5)
        ours, _ = detect_outliers(centroids, cfg)
        if sor:
            _, ind = pcd.remove_statistical_outlier(cfg.sor_neighbors, cfg.sor_std_ratio)
        else:
            _, ind = pcd.remove_radius_outlier(cfg.ror_min_points, cfg.ror_radius)
        ref = np.ones(len(centroids), bool)
        ref[np.asarray(ind)] = False
        assert ours.sum() > 0
        # identical up to floating-point ties at the thresholds
        assert (ours != ref).sum() <= max(2, 0.001 * len(ref))


def test_voxel_downsample_matches_brute_force(rng):
    pts = rng.random((2000, 3)) * [2.0, 1.0, 0.5]
    centroids, inverse = voxel_downsample(pts, 0.1)
    assert inverse.shape == (2000,) and inverse.max() == len(centroids) - 1
    keys = np.floor((pts - pts.min(0)) / 0.1).astype(int)
    for v in range(0, len(centroids), 37):
        members = inverse == v
        assert len({tuple(k) for k in keys[members]}) == 1  # one voxel
        np.testing.assert_allclose(centroids[v], pts[members].mean(0))
    assert len(centroids) == len({tuple(k) for k in keys})


def test_bulk_map_back_equals_brute_force(rng):
    pts = np.concatenate([rng.random((3000, 3)), rng.random((30, 3)) * 3 - 1])
    centroids, inverse = voxel_downsample(pts, 0.1)
    outliers = centroids[rng.choice(len(centroids), 40, replace=False)]
    for radius in (0.02, 0.05, 0.12):
        brute = (cdist(pts, outliers) <= radius).any(axis=1)
        fast = near_outliers(pts, outliers, radius, voxel_of=inverse, centroids=centroids,
                             voxel_size=0.1)
        plain = near_outliers(pts, outliers, radius)
        np.testing.assert_array_equal(fast, brute)
        np.testing.assert_array_equal(plain, brute)
        assert brute.any()


def test_ransac_recovers_a_noisy_plane_with_clutter(rng):
    n = np.array([0.05, -0.03, 1.0])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1, 0, 0]); u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ab = rng.uniform(-10, 10, (5000, 2))
    plane = ab[:, :1] * u + ab[:, 1:] * v + 1.5 * n + rng.normal(0, 0.005, (5000, 1)) * n
    clutter = rng.uniform(-10, 10, (3000, 3))
    normal, d, inliers = ransac_plane(np.concatenate([plane, clutter]), threshold=0.02,
                                      iterations=300, sample=5000, rng=rng, hint=[0, 0, 1])
    assert np.degrees(np.arccos(normal @ n)) < 0.1
    assert d == pytest.approx(1.5, abs=0.003)
    assert inliers[:5000].mean() > 0.99


def test_preprocess_keeps_indices_attributes_and_input(small_garage):
    g = small_garage
    before = g.cloud.xyz.copy()
    cleaned, record = preprocess(g.cloud)
    np.testing.assert_array_equal(g.cloud.xyz, before)  # input untouched
    np.testing.assert_array_equal(cleaned.xyz, g.cloud.xyz[cleaned.index])
    for name, values in g.cloud.attributes.items():
        np.testing.assert_array_equal(cleaned.attributes[name], values[cleaned.index])
    c = record.counts
    assert c["output"] == len(cleaned) == c["band"] - c["denoise_removed"]
    assert c["input"] == c["ground_and_below"] + c["above_band"] + c["band"]
    # the points above the band kept for the roofs: above it, below the ceiling's clearance
    above = above_band(g.cloud, record)
    assert c["above_band_for_roofs"] == len(above) > 0
    h = record.ground.height(g.cloud.xyz[above])
    assert h.min() > record.band[1] and h.max() <= record.roof_top == pytest.approx(record.ceiling_height - 0.15)
    assert set(record.seconds) >= {"planes", "band", "denoise_voxel", "denoise_sor_ror",
                                   "denoise_map_back", "total"}
    json_doc = record.model_dump_json()
    assert '"ground"' in json_doc


@pytest.mark.parametrize("data,message", [
    ({"denoise": {"ror_radius": -0.1}}, "denoise.ror_radius"),
    ({"denoise": {"voxel_size": 0}}, "denoise.voxel_size"),
    ({"band": {"min_height": 1.0, "max_height": 0.5}}, "must exceed min_height"),
    ({"planes": {"ransac_iterations": 2}}, "planes.ransac_iterations"),
    ({"denoise": {"radius": 0.1}}, "denoise.radius"),
])
def test_bad_configs_are_rejected(data, message):
    with pytest.raises(ConfigError, match=message):
        load_config(PreprocessConfig, data)


def test_config_defaults_are_documented():
    for model in (BandConfig, DenoiseConfig):
        for name, field in model.model_fields.items():
            assert field.description, f"{model.__name__}.{name} lacks a description"
    assert BandConfig().max_height == 2.0  # the paper's vehicle height


# -------------------------------------------- scans that are not garages (issue 21)

def test_too_few_points_for_a_floor(rng):
    from zvec_core.errors import InputError

    with pytest.raises(InputError, match="too few points to fit a floor: 50 "):
        fit_boundary_planes(rng.uniform(0, 10, (50, 3)))


def test_a_single_object_has_no_floor():
    from zvec_core.errors import InputError
    from zvec_core.synth import make_partial_vehicle

    car = make_partial_vehicle(2, view="orbit", points=3000).points
    with pytest.raises(InputError, match=r"no floor found: the lowest dense slice covers \d+% of "
                                         r"the footprint"):
        fit_boundary_planes(car)


def test_sparse_scan_floor_is_not_a_stray_low_point(rng):
    """1 065 points, a few of them far below the floor (the case that once fitted a plane
    to one point): the floor is still found, at its height."""
    n = 1065
    xyz = np.c_[rng.uniform(0, 20, n), rng.uniform(0, 20, n), rng.normal(0, 0.01, n)]
    xyz[:400, 2] += rng.uniform(0.1, 2.5, 400)  # things standing on it
    xyz[400:403, 2] = [-1.9, -1.2, -0.7]  # stray returns below
    ground, _, info = fit_boundary_planes(xyz)
    assert abs(ground.d) < 0.02 and ground.normal[2] > 0.999
    assert info["floor_coverage"] > 0.5


def test_a_single_plane_runs_to_an_empty_band(rng):
    n = 4000
    plane = PointCloud(np.c_[rng.uniform(0, 20, n), rng.uniform(0, 20, n), rng.normal(0, 0.01, n)])
    cleaned, record = preprocess(plane)
    assert len(cleaned) == 0 and record.counts["ground_and_below"] + record.counts["band"] == n


@pytest.mark.parametrize("shape,dtype", [((1, 3), np.float64), ((1000, 2), np.float32), ((77, 3), np.int64)])
def test_column_bounds_are_numpys_first_axis_min_and_max(shape, dtype):
    # (the BEV bounds, voxel keys and 3-D parts read them: same values, same dtype)
    a = (np.random.default_rng(0).normal(size=shape) * 100).astype(dtype)
    for ours, ref in ((column_min(a), a.min(axis=0)), (column_max(a), a.max(axis=0))):
        assert ours.dtype == ref.dtype and np.array_equal(ours, ref)


def test_without_a_ceiling_the_points_kept_for_roofs_stop_at_the_roof_max_height(rng):
    """An open deck (no ceiling found): above the band, points up to band.roof_max_height
    (3 m) are kept for tall vehicles' roofs, a lamp post's top at 3.5 m is not."""
    floor = np.c_[rng.uniform(0, 20, (60000, 2)), rng.normal(0, 0.005, 60000)]
    van_top = np.c_[rng.uniform(5, 10, (3000, 2)), rng.uniform(2.0, 2.6, 3000)]
    post = np.c_[rng.uniform(15, 15.2, (500, 2)), rng.uniform(0.1, 3.6, 500)]
    cloud = PointCloud(np.concatenate([floor, van_top, post]))
    _, record = preprocess(cloud)
    assert record.ceiling is None and record.roof_top == 3.0
    h = record.ground.height(cloud.xyz)
    above = above_band(cloud, record)
    np.testing.assert_array_equal(above, np.flatnonzero((h > 2.0) & (h <= 3.0)))
    assert record.counts["above_band_for_roofs"] == len(above)
    assert len(np.intersect1d(above, np.arange(63000, 63500))) < 500 * 1.1 / 3.5
