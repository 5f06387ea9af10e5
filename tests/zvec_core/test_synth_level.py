"""The second generator (issue 14): its features are real, it is deterministic, and the
tune/report splits are disjoint."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.synth import _fleet as fleet
from zvec_core.synth._level import LEVEL_CLASSES, LevelConfig, make_level
from zvec_core.synth._mesh import triangle_normals
from zvec_core.synth.splits import FAMILIES, split_scenes

SMALL = dict(bays=4, points=400_000, surface_density=150)


@pytest.fixture(scope="module")
def level():
    return make_level(LevelConfig(seed=3, negatives=6, fill=0.6, **SMALL))


def test_every_family_is_a_closed_outward_mesh_with_its_parts():
    rng = np.random.default_rng(0)
    for family in fleet.FAMILIES:
        spec = fleet.random_fleet_spec(rng, family, extras_rate=1.0)
        body = fleet.body_mesh(spec)
        v = body.vertices[body.triangles]
        volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
        assert 0.35 * spec.length * spec.width * spec.height < volume < spec.length * spec.width * spec.height
        names = [n for _, n in fleet.parts(spec, rng)]
        assert names.count("tyre") == 4 and names.count("mirror") == 2
        if family == "pickup":
            assert {"bed", "tailgate"} <= set(names)
        if family == "van":
            assert "door_rail" in names
    # the arches are cut into the body: above each wheel the body's lower edge rises
    spec = fleet.random_fleet_spec(rng, "saloon")
    xw = fleet.wheel_x(spec)
    assert np.all(fleet._bottom(spec, xw) > spec.wheel_radius * 1.8)
    assert fleet._bottom(spec, np.array([0.0]))[0] == pytest.approx(spec.clearance)


def test_the_true_surface_leaves_out_the_underside_inward_of_the_tyres(level):
    """The arches run across the body's whole width; their roofs slope, so the facing-down
    test alone kept them in the truth, under the car, where the scanner does not see."""
    spec = fleet.random_fleet_spec(np.random.default_rng(4), "estate")
    body = fleet.body_mesh(spec)
    under = fleet.underside(spec, body)
    down = triangle_normals(body)[:, 2] < -0.9
    assert (under & ~down).any()  # the arches' sloping roofs: all underside, not facing down
    surf = fleet.outer_surface(spec, 400.0, np.random.default_rng(5))
    over_arch = np.abs(surf[:, 0, None] - fleet.wheel_x(spec)[None]).min(axis=1) < spec.wheel_radius + 0.05
    inward = np.abs(surf[:, 1]) < spec.width / 2 - fleet.TYRE_INSET - 0.01
    low = surf[:, 2] < fleet._bottom(spec, surf[:, 0]) + 0.01
    assert not np.any(over_arch & inward & low)
    assert np.any(over_arch & low & ~inward)  # the wheel wells beside the tyres stay
    # what was left out is what the scanner does not see: of a level's vehicle returns,
    # hardly any lie under the car inward of the tyres, between its ends and below the
    # arches' tops (all the underside there: the floor pan faces down, away from a scanner)
    under_car, total = 0, 0
    for rec in level.vehicles:
        r, t = np.asarray(rec["rotation"]), np.asarray(rec["translation"])
        local = (level.cloud.xyz[level.label == rec["id"]] - t) @ r
        under_car += int(np.count_nonzero((np.abs(local[:, 1]) < rec["width"] / 2 - fleet.TYRE_INSET - 0.05)
                                          & (np.abs(local[:, 0]) < rec["length"] / 2 - 0.3)
                                          & (local[:, 2] < 2 * rec["wheel_radius"])))
        total += len(local)
    assert total > 10_000 and under_car < 0.002 * total


def test_sizes_span_city_cars_to_long_vans_and_pickups():
    rng = np.random.default_rng(1)
    big = [fleet.random_fleet_spec(rng, f, scale=(0.6, 1.0)) for f in ("van", "pickup") for _ in range(40)]
    assert max(s.length for s in big) > 5.8  # vehicles longer than 5.8 m occur
    assert max(s.height for s in big if s.family == "van") > 2.4
    small = [fleet.random_fleet_spec(rng, "city", scale=(0.0, 0.6)) for _ in range(40)]
    assert min(s.length for s in small) < 3.5


def test_negatives_stand_in_the_band_as_background_with_their_class(level):
    h = level.cloud.xyz[:, 2]
    band = (h > 0.05) & (h <= 2.0)
    codes = {LEVEL_CLASSES[k] for k in fleet.NEGATIVES}
    neg = np.isin(level.cls, list(codes))
    assert neg.sum() > 100 and band[neg].mean() > 0.9
    assert np.all(level.label[neg] == -1)
    assert len(set(np.unique(level.cls[neg]))) >= 2
    for name in ("kerb", "ghost"):
        assert np.any(level.cls == LEVEL_CLASSES[name]), name
    assert np.all(level.label[level.cls == LEVEL_CLASSES["ghost"]] == -2)


def test_vehicle_truth_is_consistent(level):
    for v in level.vehicles:
        pts = level.cloud.xyz[level.label == v["id"]]
        assert len(pts) == v["n_points"]
        if len(pts) == 0:
            continue
        r, t = np.asarray(v["rotation"]), np.asarray(v["translation"])
        local = (pts - t) @ r
        assert np.all(np.abs(local[:, 0]) <= v["length"] / 2 + 0.45)  # mirrors, spare wheel
        assert np.all(local[:, 2] <= v["height"] + 0.45)  # roof boxes
        surf = level.surfaces[v["id"]]
        assert len(surf) > 1000 and 0 <= v["roof_seen"] <= 1


def test_lower_scanners_see_less_of_the_roofs():
    roofs = []
    for height in ((2.15, 2.2), (1.2, 1.25)):
        g = make_level(LevelConfig(seed=5, families=("van", "suv", "mpv"), scanner_height=height,
                                   pose_jitter_deg=0.0, negatives=0, **SMALL))
        roofs.append(np.mean([v["roof_seen"] for v in g.vehicles]))
    assert roofs[1] < 0.75 * roofs[0]


def test_deterministic_per_seed():
    a = make_level(LevelConfig(seed=9, **SMALL))
    b = make_level(LevelConfig(seed=9, **SMALL))
    assert np.array_equal(a.cloud.xyz, b.cloud.xyz) and np.array_equal(a.label, b.label)
    c = make_level(LevelConfig(seed=10, **SMALL))
    assert len(c.cloud) != len(a.cloud) or not np.array_equal(c.cloud.xyz, a.cloud.xyz)


def test_the_splits_are_frozen_and_disjoint():
    tune, report = split_scenes("tune"), split_scenes("report")
    assert {s.family for s in tune} == {s.family for s in report} == set(FAMILIES)
    assert not {s.config.seed for s in tune} & {s.config.seed for s in report}
    for key in ("scanner_height", "size_scale", "side_gap", "wall_gap"):
        t_lo = min(getattr(s.config, key)[0] for s in tune)
        t_hi = max(getattr(s.config, key)[1] for s in tune)
        r_lo = min(getattr(s.config, key)[0] for s in report)
        r_hi = max(getattr(s.config, key)[1] for s in report)
        assert r_hi <= t_lo or r_lo >= t_hi, key  # report ranges lie outside tune's
    assert {s.config.layout for s in tune} == {"two_rows"} and {s.config.layout for s in report} == {"four_rows"}
    assert min(s.config.noise for s in report) > max(s.config.noise for s in tune)
    # frozen: the same call gives the same scenes
    assert [s.config for s in split_scenes("report")] == [s.config for s in report]
    with pytest.raises(ValueError, match="unknown split"):
        split_scenes("holdout")


def test_real_scans_are_cut_in_the_cars_own_frame():
    """benchmarks/holes.py: a car standing 10° off its scan's axes (as five of the Waymo
    partials do) is cut in its own frame: the side cut takes one side of its centre plane
    and nothing of the other, where a cut along the scan's axes takes some of both."""
    from benchmarks import holes

    rng = np.random.default_rng(0)
    n = 6000
    # the surface of a box-shaped car, 1.0 long (x), 0.4 high (y), 0.4 wide (z): sides, roof, ends
    u = rng.uniform(-0.5, 0.5, (n, 3)) * [1.0, 0.4, 0.4]
    face = rng.integers(0, 5, n)
    u[face == 0, 2], u[face == 1, 2], u[face == 2, 1] = -0.2, 0.2, 0.2
    u[face == 3, 0], u[face == 4, 0] = -0.5, 0.5
    t = np.radians(10.0)
    turn = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])  # about Y
    pts = u @ turn.T
    side = holes.cut(holes.car_frame(pts), "side", rng)
    assert 0.4 < side.mean() < 0.6
    assert np.all(u[side, 2] > -0.01) or np.all(u[side, 2] < 0.01)  # one side of the centre plane
    oblique = holes.cut(pts, "side", rng)  # along the scan's own x / z
    assert np.any(u[oblique, 2] > 0.05) and np.any(u[oblique, 2] < -0.05)
    end = holes.cut(holes.car_frame(pts), "end", rng)
    assert np.all(u[end, 0] > 0.24) or np.all(u[end, 0] < -0.24)


def test_the_holes_benchmark_reports_each_real_scan(tmp_path):
    """benchmarks/holes.py --per-scan: a line per scan and cut with what the completer chose,
    whose recalls are the ones the summary averages."""
    from benchmarks import holes
    from zvec_core.cloud import PointCloud
    from zvec_core.io import write_cloud

    rng = np.random.default_rng(1)
    for k in range(2):  # two box-shaped "cars" (Y-up, long x), as the Waymo partials are stored
        u = rng.uniform(-0.5, 0.5, (1500, 3)) * [1.0, 0.4, 0.44]
        u[:, 2] = np.where(rng.random(1500) < 0.5, -0.22, u[:, 2])  # one side panel and a roof
        u[u[:, 2] > -0.22, 1] = 0.2
        write_cloud(tmp_path / f"CAR_seg_{k}_obj{k}.ply", PointCloud(u))
    rows: list = []
    res = holes.run(tmp_path, backends=("none", "prior"), per_scan=rows)
    assert res["scans"] == 2 and len(rows) == 2 * len(holes.CUTS)  # the completing backend only
    assert {r["cut"] for r in rows} == set(holes.CUTS) and all(r["backend"] == "prior" for r in rows)
    for kind in holes.CUTS:
        mine = [r["recall@1%"] for r in rows if r["cut"] == kind]
        assert mine == res["rows"][(kind, "prior")]["recall@1%"]
    assert all(isinstance(r["symmetry"], str) and r["kept"] > 0 for r in rows)
    thinned: list = []  # --thin: what each cut leaves at most 300 points, the same every run
    again = holes.run(tmp_path, backends=("prior",), per_scan=thinned, thin=300)
    assert all(r["kept"] <= 300 for r in thinned) and any(r["kept"] < next(
        q["kept"] for q in rows if q["scan"] == r["scan"] and q["cut"] == r["cut"]) for r in thinned)
    np.testing.assert_equal(again["rows"], holes.run(tmp_path, backends=("prior",), thin=300)["rows"])
    text = holes.per_scan_table(rows)
    assert text.count("\n") == len(rows) + 1  # a header, its rule and a line per row
    assert "…0_obj0" in text and "…1_obj1" in text  # the timestamp's end and the object


def test_hole_cuts_and_scores_on_a_known_cloud():
    """benchmarks/holes.py: each cut takes what it says, and the scores are right at the
    extremes (a completion that is the uncut scan recalls everything)."""
    from benchmarks import holes

    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.5, -0.2, -0.22], [0.5, 0.2, 0.22], (4000, 3))  # Y-up, long x
    assert holes.axes(pts) == (0, 2)
    end = holes.cut(pts, "end", rng)
    assert 0.2 < end.mean() < 0.3 and (np.all(pts[end, 0] > 0.24) or np.all(pts[end, 0] < -0.24))
    side = holes.cut(pts, "side", rng)
    assert 0.4 < side.mean() < 0.6 and (np.all(pts[side, 2] > -0.01) or np.all(pts[side, 2] < 0.01))
    ball = holes.cut(pts, "ball", rng)
    assert 0 < ball.mean() < 0.2
    gen = np.zeros(len(pts), bool)
    gen[end] = True
    recall, precision = holes.score(pts, end, pts, gen, 0.01)  # the cut put back exactly
    assert recall == 1.0 and precision == 1.0
    recall, precision = holes.score(pts, end, pts[~end], np.zeros((~end).sum(), bool), 0.01)
    assert recall < 0.2 and np.isnan(precision)  # nothing generated near the cut
