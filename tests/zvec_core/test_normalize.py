"""Canonical normalisation: exact inverse, canonical-frame properties, heading accuracy;
recomposition keeps every measured point and puts completed points in the vehicle."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.ablation import VARIANTS
from zvec_core.normalize import R_ZY, NormalizeConfig, heading_error_deg, normalize, rot_y
from zvec_core.recompose import RestoredInstance, recompose
from zvec_core.synth import VIEWS, make_partial_vehicle


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("frame", ["z_up", "y_up"])
def test_inverse_is_exact_for_random_poses_and_shapes(rng, frame):
    for _ in range(20):
        shape = rng.normal(size=(int(rng.integers(10, 400)), 3)) * rng.uniform(0.1, 5, 3)
        pts = shape @ _random_rotation(rng).T * rng.uniform(0.01, 100) + rng.uniform(-5e5, 5e5, 3)
        for cfg in (NormalizeConfig(input_frame=frame), *VARIANTS.values()):
            canonical, t = normalize(pts, cfg)
            np.testing.assert_allclose(t.inverse(canonical), pts, rtol=0, atol=1e-9 * max(1, np.abs(pts).max() / 1e5))
            np.testing.assert_allclose(t.forward(pts), canonical, atol=1e-12 * max(1.0, np.abs(pts).max()))


def test_inverse_is_exact_to_a_nanometre_on_a_vehicle(rng):
    pv = make_partial_vehicle(3, view="side", points=3000)
    pts = pv.points + [537210.0, 4813650.0, 100.0]  # UTM-sized, as a scan's world coordinates
    canonical, t = normalize(pts)
    assert np.abs(t.inverse(canonical) - pts).max() < 1e-9


def test_canonical_frame_properties(rng):
    for seed in range(40):
        pv = make_partial_vehicle(seed, view=VIEWS[seed % len(VIEWS)], points=3000)
        canonical, t = normalize(pv.points)
        ext = np.ptp(canonical, axis=0)
        assert ext.max() == pytest.approx(1.0)  # unit extent
        np.testing.assert_allclose((canonical.max(0) + canonical.min(0)) / 2, 0, atol=1e-12)  # bbox-centred
        assert ext[0] >= ext[2]  # l_x ≥ l_z
        # Y-up: canonical y is the input's height, scaled
        z = pv.points[:, 2]
        np.testing.assert_allclose(canonical[:, 1], (z - (z.max() + z.min()) / 2) / t.scale, atol=1e-9)
        assert np.linalg.det(np.asarray(t.rotation)) == pytest.approx(1.0)


def test_axis_change_and_paper_rotation():
    assert np.linalg.det(R_ZY) == 1 and R_ZY @ np.array([0, 0, 1.0]) @ [0, 1, 0] == 1
    theta = 0.3
    v = np.array([np.cos(theta), 0, np.sin(theta)])
    np.testing.assert_allclose(rot_y(-theta) @ v, [1, 0, 0], atol=1e-15)  # R_y(−θ) takes the heading to +X


def test_heading_error_on_partial_vehicles():
    errors, paper_pca = [], []
    for seed in range(120):
        pv = make_partial_vehicle(seed, view=VIEWS[seed % len(VIEWS)], points=4000)
        true = np.array([np.cos(pv.yaw), np.sin(pv.yaw)])
        errors.append(heading_error_deg(normalize(pv.points)[1], true))
        paper_pca.append(heading_error_deg(normalize(pv.points, NormalizeConfig(refine_heading=False))[1], true))
    assert np.median(errors) <= 2.0 and np.percentile(errors, 95) <= 5.0, (np.median(errors), np.percentile(errors, 95))
    assert np.percentile(errors, 95) < np.percentile(paper_pca, 95)  # the refinement earns its place


def test_recompose_keeps_measured_points_and_places_completed_in_the_box(small_garage):
    from zvec_core.preprocess import preprocess

    g = small_garage
    scan = g.cloud
    cleaned, _ = preprocess(scan)
    restored, used = [], set()
    for v in g.vehicles[:4]:
        measured = cleaned.index[g.label[cleaned.index] == v["id"]]
        canonical, t = normalize(scan.xyz[measured])
        # the completer's output: the true complete surface, in the canonical frame
        generated = t.forward(g.surfaces[v["id"]][::7])
        restored.append(RestoredInstance(v["id"], measured, t.inverse(generated)))
        used.update(measured.tolist())
    background = np.setdiff1d(cleaned.index, np.fromiter(used, np.int64))
    scene = recompose(scan, background, restored)
    measured_rows = scene.index[scene.attributes["completed"] == 0]
    np.testing.assert_array_equal(np.sort(measured_rows), np.sort(cleaned.index))  # each once
    keep = scene.attributes["completed"] == 0
    for name, values in scan.attributes.items():
        np.testing.assert_array_equal(scene.attributes[name][keep], values[scene.index[keep]])
    np.testing.assert_array_equal(scene.xyz[keep], scan.xyz[scene.index[keep]])
    for inst in restored:
        v = g.vehicles[inst.id]
        gen = scene.xyz[(scene.attributes["instance_id"] == inst.id) & ~keep]
        local = (gen - np.asarray(v["translation"])) @ np.asarray(v["rotation"])
        assert np.all(np.abs(local[:, 0]) <= v["length"] / 2 + 1e-6)
        assert np.all(np.abs(local[:, 1]) <= v["width"] / 2 + 0.03)  # wheels stand out 2 cm
        assert np.all((local[:, 2] >= -1e-6) & (local[:, 2] <= v["height"] + 1e-6))
    gen_rows = ~keep
    assert np.all(scene.index[gen_rows] == -1)
    assert np.isfinite(scene.attributes["gps_time"]).all()
    assert set(np.unique(scene.attributes["instance_id"])) == {-1} | {r.id for r in restored}


@pytest.fixture(scope="module")
def tune_level():
    """The tune split's first scene with 6 bays per row (built once: ~4 s)."""
    from zvec_core.synth._level import make_level
    from zvec_core.synth.splits import split_scenes

    return make_level(split_scenes("tune", 1, bays=6)[0].config)


def test_heading_refined_on_garage_partials_of_the_second_generator(tune_level):
    """Partials as the garage scanner sees them (ends and sides, mirrors, ghosts, wheel stops):
    the projection-peak search beats the minimum-area rectangle it starts from, which a few
    hull points set (the mirror image and the body double a heading error across the ends)."""
    from zvec_core.normalize import _heading_pca, _refine_with_rectangle

    g = tune_level
    errors, rectangle = [], []
    for v in g.vehicles:
        if v["n_points"] < 300:
            continue
        pts = g.cloud.xyz[g.label == v["id"]]
        true = np.asarray(v["heading"], dtype=float)[:2]
        errors.append(heading_error_deg(normalize(pts)[1], true))
        q = (pts - pts.mean(axis=0))[:, :2]
        d = _refine_with_rectangle(q, _heading_pca(q))
        rectangle.append(np.degrees(min(abs(np.arctan2(d[1], d[0]) - np.arctan2(true[1], true[0])) % np.pi,
                                        np.pi - abs(np.arctan2(d[1], d[0]) - np.arctan2(true[1], true[0])) % np.pi)))
    assert len(errors) >= 8
    print(f"\nheading error: median {np.median(errors):.2f}° (rectangle {np.median(rectangle):.2f}°)")
    assert np.median(errors) <= 0.5 and max(errors) <= 2.0, errors
    assert np.median(errors) < 0.5 * np.median(rectangle), (np.median(errors), np.median(rectangle))


def test_half_a_garage_vehicle_keeps_its_heading_in_metres_and_at_unit_length(tune_level):
    """Garage vehicles with one side cut away at their centre line (as ``benchmarks.holes``
    cuts; a neighbour or the scanner's shadow hides it): half a vehicle's principal axes and
    rectangle can be 10° off, and the peak search, within ±15° of them, still finds the long
    axis (within ±6° one estate's half was 2.1° off). The same half in metres and scaled to
    unit length (as the Waymo partials come) gets the same heading: the bins are a share of
    its extent."""
    from benchmarks.holes import cut

    g = tune_level
    rng = np.random.default_rng(0)
    errors = []
    for v in g.vehicles:
        if v["n_points"] < 2000:
            continue
        whole, t0 = normalize(g.cloud.xyz[g.label == v["id"]])
        half = whole[~cut(whole, "side", rng)]
        angles = []
        for scale in (1.0, t0.scale):
            _, t = normalize(half * scale, NormalizeConfig(input_frame="y_up"))
            x = t.forward(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
            angles.append(np.degrees(np.arctan2(*(x[1] - x[0])[[2, 0]])))
        assert abs(angles[0] - angles[1]) < 0.1, angles
        errors.append(abs((angles[0] + 90) % 180 - 90))
    assert len(errors) >= 6 and max(errors) < 1.0, errors


def test_ground_height_and_long_axis_in_both_frames(rng):
    """The floor under a vehicle in canonical y, and canonical +X in the input frame, checked
    against the transform itself on a tilted floor."""
    pv = make_partial_vehicle(4, view="side", points=3000)
    tilt = np.radians(4.0)
    normal = np.array([0.0, np.sin(tilt), np.cos(tilt)])
    d = 0.3
    pts = pv.points + [2.0, -1.0, 0.3]
    canonical, t = normalize(pts)
    c = pts.mean(axis=0)
    foot = c - (c @ normal - d) * normal
    assert foot @ normal == pytest.approx(d)
    assert t.ground_height(pts, normal, d) == pytest.approx(t.forward(foot[None])[0, 1], abs=1e-12)
    lower = t.ground_height(pts, normal, d - 0.5)
    assert lower == pytest.approx(t.ground_height(pts, normal, d) - 0.5 * np.cos(tilt) / t.scale, rel=0.05)
    axis = t.long_axis_input()
    assert np.linalg.norm(axis) == pytest.approx(1.0)
    x0, x1 = t.inverse(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(axis, (x1 - x0) / np.linalg.norm(x1 - x0), atol=1e-12)
    yup = normalize(pts[:, [0, 2, 1]], NormalizeConfig(input_frame="y_up"))[1]
    a0, a1 = yup.inverse(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(yup.long_axis_input(), (a1 - a0) / np.linalg.norm(a1 - a0), atol=1e-12)


def test_pca_heading_is_the_long_side_pointing_to_positive_x():
    from zvec_core.normalize import _heading_pca

    rng = np.random.default_rng(5)
    for deg in (0.0, 20.0, 80.0, 100.0, 170.0, -60.0):
        a = np.radians(deg)
        box = rng.uniform([-2.3, -0.9], [2.3, 0.9], (3000, 2))
        q = box @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        d = _heading_pca(q - q.mean(axis=0))
        want = np.array([np.cos(a), np.sin(a)]) * (1 if np.cos(a) >= 0 else -1)
        assert d[0] >= 0 and np.linalg.norm(d) == pytest.approx(1.0)
        assert abs(d @ want) == pytest.approx(1.0, abs=2e-3), deg
    # most points at the two long edges: the variance is largest across the box, but the
    # heading is its longer side (the paper's 90° rule)
    q = np.r_[rng.uniform([-1.0, -0.5], [1.0, 0.5], (200, 2)), [[0.0, 0.95]] * 400, [[0.0, -0.95]] * 400]
    d = _heading_pca(q - q.mean(axis=0))
    assert abs(d[0]) == pytest.approx(1.0, abs=1e-4)


def test_rectangle_snap_takes_the_long_side_with_positive_x():
    from zvec_core.normalize import _refine_with_rectangle

    rng = np.random.default_rng(6)
    for deg in (10.0, 75.0, 100.0, 160.0):
        a = np.radians(deg)
        long_axis = np.array([np.cos(a), np.sin(a)])
        q = rng.uniform([-2.3, -0.9], [2.3, 0.9], (2000, 2)) @ np.array([long_axis, [-long_axis[1], long_axis[0]]])
        want = long_axis if long_axis[0] > 0 else -long_axis
        for start in (long_axis, -long_axis, np.array([-long_axis[1], long_axis[0]])):  # either axis, either sign
            d = _refine_with_rectangle(q, start + rng.normal(0, 0.05, 2))
            assert d[0] > 0 and abs(d @ want) == pytest.approx(1.0, abs=1e-3), (deg, start)


def test_each_step_of_the_chain_does_its_part_alone():
    """The ablation variants (paper Table 2) and the Y-up input, step by step, on a vehicle at
    a known pose: what each step changes and what it leaves alone."""
    pv = make_partial_vehicle(7, view="side", points=3000)
    pts = pv.points + [5.0, -3.0, 0.2]
    none, t = normalize(pts, VARIANTS["none"])
    np.testing.assert_array_equal(none, pts)  # nothing applied
    assert t.scale == 1.0 and not t.quarter_turn and t.theta == 0.0
    centred, _ = normalize(pts, VARIANTS["center"])
    np.testing.assert_allclose(centred, pts - pts.mean(axis=0), atol=1e-12)
    oriented, t = normalize(pts, VARIANTS["orient"])
    np.testing.assert_allclose(oriented[:, 2], centred[:, 2], atol=1e-12)  # turned about Z only
    true = np.array([np.cos(pv.yaw), np.sin(pv.yaw)])
    assert heading_error_deg(t, true) < 3.0
    assert np.ptp(oriented[:, 0]) >= np.ptp(oriented[:, 1])  # length along +X
    full, t = normalize(pts)
    assert np.ptp(full, axis=0).max() == pytest.approx(1.0) and np.ptp(full[:, 1]) < 0.5  # Y-up, unit
    # a Y-up input without the axis change stays Y-up; with Z-up input and no axis change Z stays up
    yup = pts[:, [0, 2, 1]] * [1, 1, -1]
    canon, t = normalize(yup, NormalizeConfig(input_frame="y_up"))
    np.testing.assert_array_equal(np.asarray(t.axis), np.eye(3))
    np.testing.assert_allclose(np.sort(np.ptp(canon, axis=0)), np.sort(np.ptp(full, axis=0)), atol=1e-3)
    zup, t = normalize(pts, NormalizeConfig(axis_change=False))
    np.testing.assert_array_equal(np.asarray(t.axis), np.eye(3))
    assert np.ptp(zup[:, 2]) == pytest.approx(np.ptp(full[:, 1]), abs=1e-3)  # height stays on Z
    with pytest.raises(ValueError, match=r"points must be \(N ≥ 3, 3\), got \(2, 3\)"):
        normalize(pts[:2])
    normalize(pts[:3])  # three points are enough
    with pytest.raises(ValueError, match="points must be"):
        normalize(pts[:, :2])


def test_a_given_heading_replaces_the_heading_rules_and_inverts_exactly(rng):
    """A vehicle seen at one end only is 2 m across and 1.1 m deep: the paper's l_x ≥ l_z
    rule would take its width for its length; given its long axis, the canonical X is that
    axis (sign to +X, no quarter turn), and the inverse is still exact."""
    end = rng.random((2000, 3)) * [2.0, 1.1, 1.5]  # across x, deep y (Z-up)
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    pts = end @ rot.T + [5.0, -2.0, 0.3]
    along = rot @ np.array([0.0, -1.0, 0.0])  # the vehicle's length axis, either sign
    can, t = normalize(pts, heading=along)
    assert not t.quarter_turn
    ext = np.ptp(can, axis=0)
    # X (along the vehicle) is the 1.1 m depth, Z (across) the 2 m: ratios of the unit frame
    assert ext[0] == pytest.approx(1.1 / 2.0, abs=0.01) and ext[2] == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(t.inverse(can), pts, atol=1e-9)
    plain, t0 = normalize(pts)
    assert np.ptp(plain, axis=0)[0] == pytest.approx(1.0)  # without it, X is the 2 m width
    with pytest.raises(ValueError, match="no component in the ground plane"):
        normalize(pts, heading=np.array([0.0, 0.0, 1.0]))


def _outline(rng, deg: float, n: int = 4000) -> np.ndarray:
    """Points on the four sides of a 4.6 × 1.8 m footprint (a vehicle's sides and end faces
    seen from above) whose long axis is at ``deg``°."""
    t = rng.uniform(-1, 1, n)
    side = rng.integers(0, 4, n)
    x = np.where(side < 2, 2.3 * t, np.where(side == 2, 2.3, -2.3))
    y = np.where(side < 2, np.where(side == 0, 0.9, -0.9), 0.9 * t)
    a = np.radians(deg)
    return np.c_[x, y] @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])


def test_sharpness_refinement_finds_the_heading_to_a_tenth_of_a_degree_with_positive_x():
    """From a start 3.57° off — either sign of the long axis, or the short axis — the peak
    search lands within one 0.1° step of the true long axis, and returns it pointing to +X."""
    from zvec_core.normalize import _refine_by_sharpness

    rng = np.random.default_rng(11)
    for deg in (30.0, 150.0, 91.0):
        q = _outline(rng, deg)
        true = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
        true = true if true[0] > 0 else -true
        for start_deg in (deg + 3.57, deg + 180 + 3.57, deg + 90 + 3.57):
            start = np.array([np.cos(np.radians(start_deg)), np.sin(np.radians(start_deg))])
            d = _refine_by_sharpness(q, start)
            assert d[0] > 0 and np.linalg.norm(d) == pytest.approx(1.0), (deg, start_deg)
            err = np.degrees(np.arccos(min(1.0, abs(d @ true))))
            assert err <= 0.1, (deg, start_deg, err)


def test_a_given_heading_of_either_sign_and_any_length_gives_one_frame(rng):
    """The given heading is only a direction: its length and sign do not change the frame,
    whose +X is that direction turned to positive input x."""
    pts = rng.random((500, 3)) * [2.0, 1.1, 1.5]
    for along in (np.array([0.5, -np.sqrt(0.75), 0.0]), np.array([np.sqrt(0.75), 0.5, 0.2])):
        want = along[:2] / np.linalg.norm(along[:2])
        can, t = normalize(pts, heading=along)
        x = t.long_axis_input()
        np.testing.assert_allclose(x[:2] / np.linalg.norm(x[:2]), want * np.sign(want[0]), atol=1e-12)
        for h in (-along, 3.7 * along, -0.2 * along):
            np.testing.assert_allclose(normalize(pts, heading=h)[0], can, atol=1e-12)


def test_zero_extent_is_refused_and_scale_alone_makes_the_longest_extent_one(rng):
    with pytest.raises(ValueError, match="points have zero extent"):
        normalize(np.ones((10, 3)))
    pts = rng.random((300, 3)) * [4.0, 1.0, 2.0] + [10.0, 0.0, 0.0]
    scaled, t = normalize(pts, NormalizeConfig(center=False, orient=False, recenter=False, axis_change=False))
    np.testing.assert_allclose(scaled, pts / np.ptp(pts[:, 0]), atol=1e-12)  # no shift: only divided
    assert t.scale == pytest.approx(np.ptp(pts[:, 0]))


def test_a_y_up_input_without_the_axis_change_turns_about_y(rng):
    """Y-up input, no axis change: the heading turn is about Y (the height is untouched)."""
    box = rng.random((2000, 3)) * [4.4, 1.5, 1.8]  # length x, height y, width z
    a = np.radians(25.0)
    turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    pts = box @ turn.T
    can, t = normalize(pts, NormalizeConfig(input_frame="y_up", axis_change=False, scale=False))
    np.testing.assert_allclose(can[:, 1], pts[:, 1] - (pts[:, 1].max() + pts[:, 1].min()) / 2, atol=1e-9)
    assert np.ptp(can[:, 0]) == pytest.approx(4.4, abs=0.02) and np.ptp(can[:, 2]) == pytest.approx(1.8, abs=0.02)


def test_sharpness_search_counts_sparse_and_dense_alike(rng):
    """The heading's peak search counts filled bins only when bins far outnumber points; the
    same points repeated ten times (every count ×10, every score ×100) take the dense count
    and must give the same heading."""
    from zvec_core.normalize import _refine_by_sharpness

    a = np.radians(3.0)
    along = np.r_[rng.uniform(-2.4, 2.4, 60), np.full(20, -2.4), np.full(20, 2.4)]
    across = np.r_[np.full(60, 0.9), rng.uniform(-0.9, 0.9, 40)]
    q = np.c_[along * np.cos(a) - across * np.sin(a), along * np.sin(a) + across * np.cos(a)]
    d = np.array([1.0, 0.0])
    sparse = _refine_by_sharpness(q, d)  # 100 points, 480+ bins: filled-bin count
    dense = _refine_by_sharpness(np.repeat(q, 10, axis=0), d)  # 1 000 points: dense count
    np.testing.assert_array_equal(sparse, dense)
    assert np.degrees(np.arctan2(sparse[1], sparse[0])) == pytest.approx(3.0, abs=0.15)
