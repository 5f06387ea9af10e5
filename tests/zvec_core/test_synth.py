"""The synthetic scans are what they claim: labels match geometry, occlusion, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from zvec_core.errors import ConfigError
from zvec_core.io import read_cloud
from zvec_core.synth import (
    BODY_TYPES,
    CLASSES,
    VIEWS,
    GarageConfig,
    load_truth,
    make_garage,
    make_partial_vehicle,
    save_scan,
)

from ..conftest import SMALL


def _in_box(points, vehicle, margin):
    """Points inside a vehicle's oriented box (vehicle frame from its rotation/translation)."""
    r = np.asarray(vehicle["rotation"])
    t = np.asarray(vehicle["translation"])
    local = (points - t) @ r  # scene → vehicle frame
    return (
        (np.abs(local[:, 0]) <= vehicle["length"] / 2 + margin)
        & (np.abs(local[:, 1]) <= vehicle["width"] / 2 + margin)
        & (local[:, 2] >= -margin)
        & (local[:, 2] <= vehicle["height"] + margin)
    )


def test_vehicle_labels_lie_in_their_boxes(small_garage):
    g = small_garage
    xyz = g.cloud.xyz
    assert len(g.vehicles) == 10
    for v in g.vehicles:
        mine = g.label == v["id"]
        assert mine.sum() == v["n_points"] > 200
        assert _in_box(xyz[mine], v, margin=0.05).mean() > 0.999
    # no wall/pillar/duct/ceiling point inside any vehicle box
    hard = np.isin(g.cls, [CLASSES[c] for c in ("wall", "pillar", "duct", "ceiling")])
    for v in g.vehicles:
        assert not _in_box(xyz[hard], v, margin=-0.05).any()


def test_background_classes_lie_on_their_planes(small_garage):
    g = small_garage
    n = np.asarray(g.planes["ground"]["normal"])
    height = g.cloud.xyz @ n - g.planes["ground"]["d"]
    floor = g.cls == CLASSES["floor"]
    ceiling = g.cls == CLASSES["ceiling"]
    noise = g.config.noise
    assert np.abs(height[floor]).max() < 6 * noise
    assert np.abs(height[ceiling] - g.planes["ceiling"]["d"]).max() < 6 * noise
    ducts = g.cls == CLASSES["duct"]
    assert ducts.any() and height[ducts].min() > 2.1  # hang above the 2 m band
    clutter = g.cls == CLASSES["clutter"]
    assert clutter.any() and height[clutter].max() < 1.2 + 6 * noise
    assert (g.cls == CLASSES["pillar"]).any()


def test_outliers_are_labelled_and_injected_at_the_rate(small_garage):
    g = small_garage
    out = g.label == -2
    assert np.array_equal(out, g.cls == CLASSES["outlier"])
    n_returns = len(g.label) - out.sum()
    assert out.sum() == round(g.config.outliers * n_returns)
    # outliers are isolated: most have no scan return within 5 cm
    tree = cKDTree(g.cloud.xyz[~out])
    d, _ = tree.query(g.cloud.xyz[out])
    assert np.median(d) > 0.05


def test_occlusion_leaves_vehicle_surfaces_unseen(small_garage):
    g = small_garage
    tree = cKDTree(g.cloud.xyz[g.label >= 0])
    unseen = []
    for v in g.vehicles:
        surface = g.surfaces[v["id"]]
        d, _ = tree.query(surface, distance_upper_bound=0.05)
        seen = np.isfinite(d).mean()
        assert seen == pytest.approx(v["seen_fraction"], abs=0.02)
        unseen.append(1 - seen)
    assert min(unseen) > 0.05  # every vehicle hides something (underbody is not counted)
    assert max(unseen) > 0.3  # and some hide a lot (ends, neighbours)


def test_surfaces_are_dense_and_outer(small_garage):
    g = small_garage
    for v in g.vehicles:
        s = g.surfaces[v["id"]]
        assert len(s) > 10_000
        assert _in_box(s, v, margin=0.03).all()
        # observed points lie on the true surface: sample spacing (~3 cm at 1000/m²)
        # plus range noise (σ 1 cm)
        d, _ = cKDTree(s).query(g.cloud.xyz[g.label == v["id"]])
        assert np.median(d) < 0.025 and np.quantile(d, 0.99) < 0.06


def test_layout_variety_and_tight_neighbours(small_garage):
    g = small_garage
    styles = {v["bay_style"] for v in g.vehicles}
    assert styles == {"perpendicular", "angled"}
    headings = {round(v["yaw_deg"]) for v in g.vehicles if v["bay_style"] == "perpendicular"}
    assert {90, -90} <= headings  # nose-in and nose-out
    gaps = []
    perp = sorted((v for v in g.vehicles if v["bay_style"] == "perpendicular"),
                  key=lambda v: (v["row"], v["center"][0]))
    for a, b in zip(perp, perp[1:]):
        if a["row"] == b["row"]:
            gaps.append(abs(b["center"][0] - a["center"][0]) - (a["width"] + b["width"]) / 2)
    assert min(gaps) == pytest.approx(g.config.tight_gap, abs=0.02)


def test_many_body_types_on_default_size():
    g = make_garage(GarageConfig(seed=0, points=20_000, surface_density=50))
    assert len(g.vehicles) == 30
    assert len({v["body_type"] for v in g.vehicles}) >= 4
    assert set(v["body_type"] for v in g.vehicles) <= set(BODY_TYPES)
    assert len(g.cloud) > 20_000


def test_determinism_per_seed():
    cfg = GarageConfig(seed=11, size=(12.0, 10.0), cars=3, points=20_000, surface_density=100)
    a, b = make_garage(cfg), make_garage(cfg)
    np.testing.assert_array_equal(a.cloud.xyz, b.cloud.xyz)
    np.testing.assert_array_equal(a.label, b.label)
    np.testing.assert_array_equal(a.cloud.attributes["intensity"], b.cloud.attributes["intensity"])
    assert a.vehicles == b.vehicles
    c = make_garage(cfg.model_copy(update={"seed": 12}))
    assert len(c.cloud) != len(a.cloud) or not np.array_equal(c.cloud.xyz, a.cloud.xyz)


def test_ramp_tilts_the_whole_level(ramp_garage):
    g = ramp_garage
    n = np.asarray(g.planes["ground"]["normal"])
    assert n[1] == pytest.approx(-0.03 / np.hypot(1, 0.03), abs=1e-9)
    floor = g.cloud.xyz[g.cls == CLASSES["floor"]]
    # least-squares z = a x + b y + c over the floor gives the slope back
    a, b, c = np.linalg.lstsq(np.c_[floor[:, :2], np.ones(len(floor))], floor[:, 2], rcond=None)[0]
    assert b == pytest.approx(0.03, abs=1e-3) and abs(a) < 1e-3
    assert not (g.cls == CLASSES["ceiling"]).any()
    assert "ceiling" not in g.planes


def test_tilt_and_attributes():
    g = make_garage(GarageConfig(seed=2, tilt_deg=3.0, points=30_000, surface_density=50, **{
        k: v for k, v in SMALL.items() if k != "points"}))
    n = np.asarray(g.planes["ground"]["normal"])
    assert np.degrees(np.arccos(n[2])) == pytest.approx(3.0, abs=1e-6)
    gps = g.cloud.attributes["gps_time"]
    assert np.all(np.diff(gps) >= 0)  # acquisition order
    assert g.cloud.attributes["intensity"].dtype == np.uint16
    np.testing.assert_array_equal(g.cloud.origin, g.config.offset)


def test_bad_settings_are_rejected():
    with pytest.raises(ConfigError, match="too small"):
        make_garage(size=(5.0, 5.0))
    with pytest.raises(ConfigError, match="body types"):
        make_garage(body_types=("tank",))
    with pytest.raises(ConfigError, match="unknown view"):
        make_partial_vehicle(0, view="sideways")


def test_save_and_load_truth(tmp_path):
    g = make_garage(GarageConfig(seed=5, size=(12.0, 10.0), cars=3, points=20_000,
                                 surface_density=100))
    paths = save_scan(g, tmp_path / "g.laz")
    scan = read_cloud(paths["scan"])
    truth = load_truth(paths["scan"])
    assert len(scan) == len(truth.label) == len(g.cloud)
    np.testing.assert_allclose(scan.world, g.cloud.world, atol=0.0005 + 1e-9)
    np.testing.assert_array_equal(truth.label, g.label)
    assert truth.vehicles == g.vehicles
    for vid, s in g.surfaces.items():
        np.testing.assert_array_equal(truth.surfaces[vid], s)
    assert load_truth(paths["json"]).planes == g.planes


@pytest.mark.parametrize("view", VIEWS)
def test_partial_vehicle_views(view):
    pv = make_partial_vehicle(4, view=view, points=5000)
    assert len(pv.points) == 5000
    d, _ = cKDTree(pv.surface).query(pv.points)
    # observed points lie on the complete surface (spacing ~2.6 cm at 1500/m², σ 5 mm)
    assert np.median(d) < 0.02 and np.quantile(d, 0.99) < 0.04
    assert 0.1 < pv.seen_fraction < 0.95
    again = make_partial_vehicle(4, view=view, points=5000)
    np.testing.assert_array_equal(pv.points, again.points)


def test_partial_views_hide_what_they_should():
    front = make_partial_vehicle(1, view="front", points=5000)
    orbit = make_partial_vehicle(1, view="orbit", points=5000)
    assert front.seen_fraction < orbit.seen_fraction
    roof = make_partial_vehicle(2, view="roof", points=5000)
    local_z = roof.points[:, 2] - roof.center[2]
    assert np.median(local_z) > 0.6 * roof.height  # roof-heavy


def test_outdoor_tile_is_sloped_open_and_cluttered():
    from zvec_core.synth._outdoor import make_outdoor

    a, b = make_outdoor(3, size=40.0, density=10.0), make_outdoor(3, size=40.0, density=10.0)
    assert np.array_equal(a.xyz, b.xyz)  # deterministic per seed
    cls = a.attributes["classification"]
    assert set(np.unique(cls)) == {2, 5, 6}  # ground, trees, buildings
    ground = a.xyz[cls == 2]
    slope = np.polyfit(ground[:, 0], ground[:, 2], 1)[0]
    assert 0.02 < slope < 0.06  # the terrain rises along x
    assert np.ptp(a.xyz[:, 2]) > 5  # buildings and trees stand well above it
    assert a.origin[2] == 210.0 and len(a) > 10_000
