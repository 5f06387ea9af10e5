"""Completion interface and the weight-free prior backend."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from zvec_core.complete import IdentityCompleter, get_completer
from zvec_core.complete._body import thin
from zvec_core.complete._prior import (conform, crown_edge, end_face_plane, observed_spacing, side_panel_edge,
                                      symmetry_plane, too_narrow)
from zvec_core.config import CompleteConfig, PriorConfig, load_config
from zvec_core.errors import ConfigError
from zvec_core.metrics import chamfer_l1_genpc
from zvec_core.normalize import normalize
from zvec_core.synth import make_partial_vehicle


@pytest.fixture(scope="module")
def side_view():
    pv = make_partial_vehicle(5, view="side", points=6000)
    canonical, t = normalize(pv.points)
    return pv, canonical, t


def test_observed_points_are_kept_unchanged(side_view):
    _, canonical, _ = side_view
    for completer in (get_completer(), IdentityCompleter()):
        out = completer.complete(canonical)
        np.testing.assert_array_equal(out.points[: len(canonical)], canonical)
        assert not out.generated[: len(canonical)].any()
        assert out.generated[len(canonical):].all()
    assert get_completer().complete(canonical).n_generated > 1000


def test_symmetry_plane_of_a_symmetric_view(rng):
    pv = make_partial_vehicle(2, view="orbit", points=6000)
    canonical, t = normalize(pv.points)
    z0, residual = symmetry_plane(canonical)
    # the true plane: the vehicle's centre line, in the canonical frame
    centre = t.forward(pv.center[None] + [0, 0, pv.height / 2])[0]
    assert z0 == pytest.approx(centre[2], abs=0.01) and residual < 0.01


def test_a_view_cut_off_across_the_roof_takes_its_plane_at_the_crown(rng):
    """The half of a car beyond its centre line (the rest hidden or cut away): its roof is
    highest at the cut, fallen to a shoulder at the other edge. A flat roof mirrors onto
    itself about any plane within it (the mirror search finds one in the middle of the
    half); the crown puts the plane at the cut, and the mirror image and the body rebuild
    the other half."""
    from .test_body import _car

    body = _car()
    pts = body.sample(0.006)
    pts = pts + rng.normal(0, 0.001, pts.shape)
    half = pts[pts[:, 2] <= body.z0]
    assert crown_edge(half) == pytest.approx(body.z0, abs=0.01)
    assert abs(symmetry_plane(half)[0] - body.z0) > 0.05  # (the mirror search is fooled)
    assert crown_edge(pts) is None  # a whole car: its roof falls off to both shoulders
    # a near side and the roof up to the far shoulder: highest in the middle, not at an edge
    assert crown_edge(pts[pts[:, 2] <= body.z0 + 0.9 * body.half]) is None
    # as wide as a whole car (the half stretched across to 0.42 of the length) with its roof
    # highest at one edge: a flat roof with a hole at its other shoulder, not half a car
    wide = half * [1.0, 1.0, 2.2] + [0.0, 0.0, -1.2 * body.z0]
    assert np.ptp(wide[:, 2]) > 0.4 * np.ptp(wide[:, 0])
    assert crown_edge(wide) is None
    # the half seen only along half the length (the far side of a real partial): twice its
    # width is wider than a vehicle that long, not than one that high — still half a car
    short = half[half[:, 0] > np.median(half[:, 0])]
    assert 2 * np.ptp(short[:, 2]) > 0.7 * np.ptp(short[:, 0])
    assert crown_edge(short) == pytest.approx(body.z0, abs=0.01)
    cut = pts[pts[:, 2] > body.z0]
    tau = 0.01
    for crown in (False, True):
        done = get_completer(CompleteConfig(prior=PriorConfig(crown_edge=crown))).complete(half, ground=body.ground)
        recall = np.mean(cKDTree(done.points).query(cut)[0] <= tau)
        assert (done.info.get("symmetry") == "crown at the view's edge") == crown
        assert recall > 0.9 if crown else recall < 0.7, recall


def test_end_face_plane_of_a_box_seen_from_one_side(rng):
    # a 1 × 0.4 box seen from its z = −0.2 side: that flank and both end faces
    flank = np.c_[rng.random(2000), 0.3 * rng.random(2000), np.full(2000, -0.2)]
    faces = [np.c_[np.full(400, x), 0.3 * rng.random(400), rng.uniform(-0.2, 0.2, 400)] for x in (0.0, 1.0)]
    assert end_face_plane(np.concatenate([flank, *faces])) == pytest.approx(0.0, abs=0.005)
    # one face seen across, the other only on its near half: the first gives the plane
    half = faces[1][faces[1][:, 2] < -0.05]
    assert end_face_plane(np.concatenate([flank, faces[0], half])) == pytest.approx(0.0, abs=0.005)
    # faces seen only on their near half, or a rounded nose that a thin slab cuts at its
    # tip, say nothing
    assert end_face_plane(np.concatenate([flank, faces[0][faces[0][:, 2] < 0], half])) is None
    z = rng.uniform(-0.2, 0.2, 2000)
    nose = np.c_[1 + 0.2 * np.sqrt(1 - (z / 0.2) ** 2), 0.3 * rng.random(2000), z]
    assert end_face_plane(np.concatenate([flank, nose])) is None


def test_a_side_view_takes_its_width_from_the_end_faces():
    errors = {False: [], True: []}
    for seed in (1, 5, 13):  # an SUV, a van and a pickup, each seen from one side
        pv = make_partial_vehicle(seed, view="side", points=8000)
        canonical, t = normalize(pv.points)
        width = pv.width / t.scale
        plane = t.forward(pv.center[None] + [0, 0, pv.height / 2])[0, 2]
        assert end_face_plane(canonical) == pytest.approx(plane, abs=0.02 * width)
        ground = float(t.forward(pv.center[None])[0, 1])
        for on in (False, True):
            out = get_completer(CompleteConfig(prior=PriorConfig(end_faces=on))).complete(canonical, ground=ground)
            assert out.info["symmetry"] == ("end faces" if on else "fallback: width prior from the seen side")
            errors[on].append(abs(2 * out.info["half_width"] / width - 1))
    assert max(errors[True]) < 0.035 and np.mean(errors[True]) < 0.4 * np.mean(errors[False])


def _halves(seeds=(1, 2, 3, 5, 13), views=("aisle", "orbit")):
    """(canonical half of a vehicle cut at its centre plane, the plane's z, the half's outer side
    −1 / +1, ground y) of first-generator views."""
    for seed in seeds:
        for view in views:
            pv = make_partial_vehicle(seed, view=view, points=6000)
            can, t = normalize(pv.points)
            plane = float(t.forward(pv.center[None] + [0, 0, pv.height / 2])[0, 2])
            side = float(np.sign(np.median(can[:, 2] - plane)))
            yield can, can[(can[:, 2] - plane) * side > 0], plane, int(side), float(t.forward(pv.center[None])[0, 1])


def test_a_mirror_image_narrower_than_any_vehicle_is_refused():
    for whole, half, plane, _, _ in _halves():
        assert not too_narrow(whole, plane)  # a whole vehicle about its own plane
        assert too_narrow(half, (half[:, 2].min() + half[:, 2].max()) / 2)  # half of it about its middle
    # a half whose flat roof mirrors onto itself about a plane inside it (the crown test off,
    # which would take its plane at the cut): refused, the plane then from the width prior
    whole, half, plane, _, ground = next(_halves(seeds=(13,), views=("aisle",)))
    done = get_completer(CompleteConfig(prior=PriorConfig(crown_edge=False))).complete(half, ground=ground)
    assert done.info["symmetry_refused"].startswith("mirror image narrower")
    assert done.info["symmetry"] == "fallback: width prior from the seen side"
    assert abs(done.info["z0"] - plane) < 0.06  # the mirror search's plane lay 0.079 off


def test_a_roof_bar_does_not_hide_the_crown_of_half_a_vehicle(rng):
    """Half a vehicle, cut at its centre plane, with a roof bar along the middle of its half
    roof: the bar lifts one strip above the crown, which still stands at the cut."""
    found = 0
    for _, half, plane, outer, _ in _halves():
        assert crown_edge(half) == pytest.approx(plane, abs=0.01)
        z, y = half[:, 2], half[:, 1]
        edge = np.percentile(z, 99.5 if outer > 0 else 0.5)
        n = 300
        bar = np.c_[rng.uniform(-0.3, 0.3, n), np.percentile(y, 99.5) + 0.05 + rng.normal(0, 0.002, n),
                    plane + 0.45 * (edge - plane) + rng.normal(0, 0.003, n)]
        at = crown_edge(np.r_[half, bar])
        if at is not None:
            assert at == pytest.approx(plane, abs=0.01)
            found += 1
    assert found >= 7  # (the roof's highest strip as its height: none of the ten)


def test_half_a_vehicle_whose_far_shoulder_thins_out_takes_its_plane_at_the_crown():
    """A hatchback of the tune split's low-scanner scene, its side nearer the aisle cut away at
    the middle of its width: the scanner saw its far shoulder at a grazing angle (a handful of
    returns at that edge), the view still stops at the crown, at the cut (the mirror search
    took a plane 0.1 inside the half: recall 0.04 of the cut side within 1 % of the length)."""
    from benchmarks.holes import cut
    from zvec_core.config import NormalizeConfig
    from zvec_core.synth._level import make_level
    from zvec_core.synth.splits import split_scenes

    scene = next(s for s in split_scenes("tune", 1, bays=8) if s.family == "low_scanner")
    g = make_level(scene.config)
    can, _ = normalize(g.cloud.xyz[g.label == 11])
    can = can / np.ptp(can[:, 0])
    removed = cut(can, "side", np.random.default_rng(0))
    half, t = normalize(can[~removed], NormalizeConfig(input_frame="y_up"))
    done = get_completer().complete(half)
    assert done.info.get("symmetry") == "crown at the view's edge"
    assert np.mean(cKDTree(t.inverse(done.points)).query(can[removed])[0] <= 0.01) > 0.7


def test_the_width_prior_starts_from_the_side_panel_not_the_denser_edge(rng):
    for _, half, _, outer, _ in _halves():
        assert side_panel_edge(half) == outer
        # the cut edge made the denser (its roof strip sampled over and over): still the panel
        z = half[:, 2]
        lo, hi = np.percentile(z, [0.5, 99.5])
        cut_strip = half[(z > hi - 0.1 * (hi - lo)) if outer < 0 else (z < lo + 0.1 * (hi - lo))]
        copies = int(np.ceil(len(half) / max(len(cut_strip), 1)))
        dense = np.concatenate([half] + [cut_strip + rng.normal(0, 1e-3, cut_strip.shape) for _ in range(copies)])
        near_lo = np.mean(dense[:, 2] < dense[:, 2].min() + 0.1 * np.ptp(dense[:, 2]))
        near_hi = np.mean(dense[:, 2] > dense[:, 2].max() - 0.1 * np.ptp(dense[:, 2]))
        assert (near_lo < near_hi) == (outer < 0)  # the denser edge is the cut ...
        assert side_panel_edge(dense) == outer  # ... and the panel still wins


def test_one_side_view_is_mirrored_to_the_far_side(side_view):
    pv, canonical, t = side_view
    out = get_completer(CompleteConfig(prior=PriorConfig(body=False))).complete(canonical)
    restored = t.inverse(out.points)
    before = chamfer_l1_genpc(pv.points, pv.surface)
    after = chamfer_l1_genpc(restored, pv.surface)
    assert after < 0.7 * before
    # the far side appears, where the true far side is: canonical z is across the car
    seen = np.sign(canonical[:, 2].mean())
    gen = out.points[out.generated]
    far_gen = gen[np.sign(gen[:, 2]) != seen]
    assert len(far_gen) > 0.8 * len(gen)
    assert np.mean(cKDTree(pv.surface).query(t.inverse(far_gen))[0] < 0.05) > 0.95  # on the surface
    far_true = pv.surface[np.sign(t.forward(pv.surface)[:, 2]) != seen]
    recall = [np.mean(cKDTree(c).query(far_true)[0] < 0.05) for c in (pv.points, restored)]
    assert recall[0] < 0.2 and recall[1] > 0.6, recall  # 0.10 → 0.73 here
    full = t.inverse(get_completer().complete(canonical).points)
    assert chamfer_l1_genpc(full, pv.surface) < 0.7 * before


def test_generated_density_matches_the_observation(side_view):
    _, canonical, _ = side_view
    out = get_completer().complete(canonical)
    s_obs = observed_spacing(canonical)
    s_gen = observed_spacing(out.points[out.generated])
    assert 0.75 < s_gen / s_obs < 1.5  # spacing 1.34× here: density within ~2× of the scan's


def test_thinning_keeps_one_point_per_voxel(rng):
    pts = rng.random((5000, 3))
    kept = thin(pts, 0.1)
    keys = {tuple(k) for k in np.floor((kept - pts.min(0)) / 0.1).astype(int)}
    occupied = {tuple(k) for k in np.floor((pts - pts.min(0)) / 0.1).astype(int)}
    assert len(keys) == len(kept) == len(occupied)  # one in every occupied voxel, no more
    assert (cKDTree(pts).query(kept)[0] == 0).all()  # input points, not voxel centres


def test_bad_complete_config():
    with pytest.raises(ConfigError, match="backend"):
        load_config(CompleteConfig, {"backend": "magic"})


def _sphere(n: int, radius: float = 1.0) -> np.ndarray:
    """Fibonacci points on a sphere (even, deterministic)."""
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(1 - y**2)
    a = np.pi * (3 - np.sqrt(5)) * i
    return radius * np.c_[r * np.cos(a), y, r * np.sin(a)]


def test_conform_moves_a_fitted_surface_onto_the_observed_one():
    # the "fit" is a unit sphere, the observation a sphere 2 % larger seen on one side:
    # samples there move out to it along their normals, those far from it stay put
    # (PCA normals carry arbitrary signs, so this also checks the sign handling)
    skin = _sphere(20000)
    seen = _sphere(8000, 1.02)
    seen = seen[seen[:, 0] > 0]
    out = conform(skin, skin, seen, sigma=0.05, cap=0.05)
    r = np.linalg.norm(out, axis=1)
    inner = skin[:, 0] > 0.3
    np.testing.assert_allclose(r[inner], 1.02, atol=2e-3)
    far = skin[:, 0] < -0.2  # beyond 3σ of every observed point
    np.testing.assert_array_equal(out[far], skin[far])
    # only along the normal: directions are unchanged
    np.testing.assert_allclose(out / r[:, None], skin, atol=1e-3)


def test_conform_ignores_points_beyond_the_cap_and_keeps_subsets_in_place(rng):
    g = np.arange(0, 1, 0.01)
    xx, yy = np.meshgrid(g, g)
    skin = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    clutter = np.c_[rng.random((500, 2)), np.full(500, 0.2)]  # 0.2 off the plane
    np.testing.assert_array_equal(conform(skin, skin, clutter, sigma=0.03, cap=0.05), skin)
    lifted = skin[skin[:, 0] < 0.5] + [0, 0, 0.01]
    part = skin[::7]  # the points moved may be any subset of the skin
    out = conform(part, skin, np.r_[lifted, clutter], sigma=0.03, cap=0.05)
    np.testing.assert_array_equal(out[:, :2], part[:, :2])
    deep = part[:, 0] < 0.4
    np.testing.assert_allclose(out[deep, 2], 0.01, rtol=0.05)
    np.testing.assert_array_equal(out[part[:, 0] > 0.6, 2], 0.0)
    assert np.all((out[:, 2] >= 0) & (out[:, 2] <= 0.0101))  # in between at the border


def test_conform_brings_generated_points_nearer_the_true_surface():
    pv = make_partial_vehicle(1, view="side", points=8000)
    canonical, t = normalize(pv.points)
    ground = float(t.forward(pv.center[None])[0, 1])
    truth = t.forward(pv.surface)

    err = {}
    for on in (False, True):
        out = get_completer(CompleteConfig(prior=PriorConfig(conform=on, symmetry=False))).complete(
            canonical, ground=ground)
        gen = out.points[out.generated]
        near = cKDTree(canonical).query(gen, k=1)[0] < 0.03  # where the observation is close
        err[on] = cKDTree(truth).query(gen[near], k=1)[0].mean()
    assert err[True] < 0.8 * err[False]


@pytest.fixture(scope="module")
def garage_scene():
    from zvec_core.synth._level import make_level
    from zvec_core.synth.splits import split_scenes

    return make_level(split_scenes("tune", 1, bays=5)[0].config)


@pytest.fixture(scope="module")
def garage_vehicles(garage_scene):
    """Partials of the second generator's garage vehicles with their true surfaces."""
    g = garage_scene
    return [(g.cloud.xyz[g.label == v["id"]], g.surfaces[v["id"]]) for v in g.vehicles
            if v["n_points"] >= 300]


def test_off_surface_flags_returns_off_a_plane_and_keeps_the_plane(rng):
    """A noisy plane (σ 3 mm, 1 cm spacing) with returns 5–16 cm off it, as ghosts behind
    glass lie, and a few far from everything: the off ones flagged, the plane kept."""
    from zvec_core.complete._clean import off_surface

    g = np.mgrid[0:2:0.01, 0:1:0.01].reshape(2, -1).T
    plane = np.c_[g, rng.normal(0, 0.003, len(g))]
    near = np.c_[rng.uniform(0, 2, (300, 2)) * [1, 0.5], rng.uniform(0.05, 0.16, 300) * rng.choice([-1, 1], 300)]
    far = np.c_[rng.uniform(0, 2, (20, 2)), rng.uniform(0.5, 1.0, 20)]
    pts = np.r_[plane, near, far]
    flag = off_surface(pts, observed_spacing(pts))
    assert flag[len(plane):len(plane) + 300].mean() >= 0.9
    assert flag[len(plane) + 300:].all()
    assert flag[:len(plane)].mean() <= 0.01
    # in any unit: the same points in kilometres give the same flags
    np.testing.assert_array_equal(off_surface(pts / 1000, observed_spacing(pts / 1000)), flag)
    assert not off_surface(pts[:10], 0.01).any()  # too few to tell
    # tested only where asked (the filter's pass): the same off-plane flags there, none elsewhere
    only = np.r_[np.arange(0, len(plane), 7), np.arange(len(plane), len(pts))]
    part = off_surface(pts, observed_spacing(pts), only=only)
    np.testing.assert_array_equal(part[only], off_surface(pts, observed_spacing(pts), isolation=0)[only])
    assert not np.delete(part, only).any()
    assert not off_surface(pts, 0.01, only=np.zeros(0, int)).any()


def test_ghost_returns_are_left_out_of_the_fit_and_kept_in_the_output(garage_scene):
    """The garage's ghost returns (behind glass, labelled outliers) over each vehicle's
    footprint, added to its points as segmentation hands them on: most are flagged, few of
    the vehicle's own points; the output keeps every measured point; and the generated
    points lie nearer the true surface than when the ghosts pull the fit."""
    from zvec_core.complete._clean import off_surface
    from zvec_core.synth._level import LEVEL_CLASSES

    g = garage_scene
    ghosts = g.cloud.xyz[g.cls == LEVEL_CLASSES["ghost"]]
    clean_cfg, raw_cfg = (CompleteConfig(prior=PriorConfig(clean=c)) for c in (True, False))
    caught, lost, better = [], [], []
    for v in g.vehicles:
        own = g.cloud.xyz[g.label == v["id"]]
        truth = g.surfaces[v["id"]]
        lo, hi = truth[:, :2].min(axis=0), truth[:, :2].max(axis=0)
        mine = ghosts[np.all((ghosts[:, :2] >= lo) & (ghosts[:, :2] <= hi), axis=1)]
        if len(own) < 2000 or len(mine) < 30:
            continue
        pts = np.r_[own, mine]
        can, t = normalize(pts)
        flag = off_surface(can, observed_spacing(can))
        caught.append(flag[len(own):].mean())
        lost.append(flag[:len(own)].mean())
        ground = t.ground_height(pts, np.array([0.0, 0.0, 1.0]), 0.0)
        errors = []
        for cfg in (clean_cfg, raw_cfg):
            done = get_completer(cfg).complete(can, ground=ground)
            np.testing.assert_array_equal(done.points[:len(can)], can)
            err, _ = cKDTree(truth).query(t.inverse(done.points[done.generated]))
            errors.append(np.mean(err <= 0.05))
        assert "outliers_ignored" not in done.info  # the raw config flags nothing
        better.append(errors[0] - errors[1])
    print(f"\n{len(caught)} vehicles: ghosts flagged {np.mean(caught):.2f}, own points {np.mean(lost):.3f}, "
          f"generated P@5cm {np.mean(better):+.3f} with the ghosts left out")
    assert len(caught) >= 4
    assert np.mean(caught) >= 0.6 and np.mean(lost) <= 0.01
    # most vehicles' generated points nearer the truth: one vehicle whose plane the ghosts
    # happen to move swings the mean of seven by ± 0.02 (over the tune split's 71 such
    # vehicles: 53 better, 18 worse, median +0.011)
    assert np.median(better) > 0 and np.sum(np.array(better) > 0) > np.sum(np.array(better) < 0)


def test_a_sparse_view_keeps_every_point_in_the_fit():
    """Two observed spacings off the neighbours' plane is farther than a ghost lies when
    the view is sparse: there the outlier pass would only flag real points on the curved
    patches its neighbours span, so it is skipped; a dense view still gets it."""
    for seed in (1, 2, 3):
        for n, sparse in ((300, True), (6000, False)):
            pv = make_partial_vehicle(seed, view="aisle", points=n)
            can, t = normalize(pv.points)
            assert (observed_spacing(can) > PriorConfig().clean_max_spacing) == sparse
            done = get_completer().complete(can)
            assert ("outliers_ignored" not in done.info) == sparse
            if sparse:  # forced on, the pass flags some (this generator makes no ghosts, 5 mm noise)
                forced = get_completer(CompleteConfig(prior=PriorConfig(clean_max_spacing=10.0))).complete(can)
                assert forced.info["outliers_ignored"] > 0


def test_confidence_ranks_generated_points_by_their_true_error(garage_vehicles):
    """Per vehicle, the generated points' confidence against their distance to the true
    surface: rank-correlated (Spearman), the confident half the more precise, and the
    confidence calibrated (in each fifth of the points by confidence, its mean within 0.15
    of the share near the truth; the first calibration, mirrored points at 0.7 of body
    samples, was off by 0.20)."""
    from scipy.stats import spearmanr

    from zvec_core.normalize import normalize

    rhos, top, bottom, conf_all, near_all = [], [], [], [], []
    for pts, truth in garage_vehicles:
        can, t = normalize(pts)
        done = get_completer().complete(can, ground=t.ground_height(pts, np.array([0.0, 0.0, 1.0]), 0.0))
        assert (done.confidence[~done.generated] == 1).all()
        conf = done.confidence[done.generated]
        assert ((conf >= 0) & (conf < 1)).all()
        err, _ = cKDTree(truth).query(t.inverse(done.points[done.generated]))
        rhos.append(spearmanr(conf, -err).statistic)
        high = conf >= np.median(conf)
        top.append(np.mean(err[high] <= 0.05))
        bottom.append(np.mean(err[~high] <= 0.05))
        conf_all.append(conf)
        near_all.append(err <= 0.05)
    # calibrated: a confidence is the share of such points within 5 cm of the true surface
    # (README: Completion) — in each fifth of the points by confidence, the two agree
    conf, near = np.concatenate(conf_all), np.concatenate(near_all)
    fifths = np.array_split(np.argsort(conf), 5)
    gaps = [abs(conf[f].mean() - near[f].mean()) for f in fifths]
    print(f"\nSpearman(confidence, -error): median {np.median(rhos):.2f}; precision@5cm "
          f"confident half {np.mean(top):.2f}, other half {np.mean(bottom):.2f}; by fifths of confidence "
          f"{[round(float(conf[f].mean()), 2) for f in fifths]} vs near "
          f"{[round(float(near[f].mean()), 2) for f in fifths]}")
    assert len(rhos) >= 5 and np.median(rhos) > 0.3
    assert np.mean(top) > np.mean(bottom) + 0.15
    assert max(gaps) < 0.15, gaps


def test_a_garage_vehicle_cut_at_its_centre_line_takes_its_plane_at_the_crown(garage_vehicles):
    """Garage vehicles with the side nearer the scanner cut away at the middle of their
    width (as ``benchmarks.holes`` cuts): each half left stands at its full height, highest
    at the cut, and takes its plane there, even where the far shoulder falls off by only 3–6 %
    of the length (the pickup here: a flat load bed); the whole views take none."""
    from benchmarks.holes import cut
    from zvec_core.config import NormalizeConfig

    rng = np.random.default_rng(0)
    recalls = []
    for pts, _ in garage_vehicles:
        if len(pts) < 2000:
            continue
        can, _ = normalize(pts)
        can = can / np.ptp(can[:, 0])
        assert crown_edge(can) is None
        removed = cut(can, "side", rng)
        half, t = normalize(can[~removed], NormalizeConfig(input_frame="y_up"))
        done = get_completer().complete(half)
        assert done.info.get("symmetry") == "crown at the view's edge"
        recalls.append(np.mean(cKDTree(t.inverse(done.points)).query(can[removed])[0] <= 0.01))
    assert len(recalls) >= 6 and np.mean(recalls) > 0.7, recalls


def test_a_view_cut_off_at_one_end_is_extended_there(garage_vehicles):
    """A vehicle seen at one end with that end's quarter cut away (a neighbour, a pillar):
    the section left there is no end face (nothing between the side panels), and the view
    stops abruptly there while it fades out at the far end; the body is extended at the
    cut end, not the other."""
    from zvec_core.normalize import normalize

    done_any = 0
    for pts, _ in garage_vehicles:
        can, t = normalize(pts)
        ground = t.ground_height(pts, np.array([0.0, 0.0, 1.0]), 0.0)
        whole = get_completer().complete(can, ground=ground)
        if sum(whole.info["ends_seen"]) != 1:
            continue
        end = 1 if whole.info["ends_seen"][1] else -1
        u = end * (can[:, 0] - can[:, 0].mean())
        cut = can[u < np.percentile(u, 100) - 0.25 * np.ptp(u)]  # the seen end's quarter cut away
        done = get_completer().complete(cut, ground=ground)
        if done.info["ends_seen"][(end + 1) // 2]:
            continue  # (a view whose face runs deeper than the quarter: part of it left)
        done_any += 1
        gen = done.points[done.generated]
        v, w = end * gen[:, 0], end * cut[:, 0]
        grown = v.max() - w.max(), w.min() - v.min()  # at the cut end, at the other
        assert grown[0] > 0.1 and grown[0] > 2 * grown[1], grown
    assert done_any >= 5


def test_past_an_end_the_view_fades_out_towards_only_a_long_reach_is_generated(garage_vehicles):
    """Past the last measured point at an end the view fades out towards (a garage vehicle's
    end against the wall) the length is a guess: by default (``faded_end_reach``) the body is
    generated there only where it reaches at least that share of the view's length beyond
    it, or within a small margin of it; with a reach no body attains, nothing past the
    margin is. Extended at every end (reach 0), the
    scene's generated points lie farther from the truth."""
    from zvec_core.complete._body import _last_slice
    from zvec_core.complete._prior import FADED_END_MARGIN
    from zvec_core.normalize import normalize

    reach = PriorConfig().faded_end_reach
    assert reach > 0
    never, default, every = (get_completer(CompleteConfig(prior=PriorConfig(faded_end_reach=r)))
                             for r in (99.0, reach, 0.0))
    extended, short, good, total = np.zeros(3, int), 0, np.zeros(3), np.zeros(3)
    for pts, truth in garage_vehicles:
        can, t = normalize(pts)
        ground = t.ground_height(pts, np.array([0.0, 0.0, 1.0]), 0.0)
        x = can[:, 0]
        abrupt = {end: _last_slice(can, end) > 0 for end in (-1, 1)}
        for k, completer in enumerate((never, default, every)):
            done = completer.complete(can, ground=ground)
            gen = done.points[done.generated]
            for end in (-1, 1):
                if abrupt[end]:
                    continue  # stops abruptly there: may be extended
                beyond = end * (gen[:, 0] - (x.max() if end > 0 else x.min()))
                if (beyond > FADED_END_MARGIN * np.ptp(x) + 1e-9).any():
                    extended[k] += 1
                    # what is generated past a faded end reaches far past it (the spacing's slack)
                    assert k == 2 or beyond.max() >= reach * np.ptp(x) - 0.03, (k, beyond.max())
                    short += k == 2 and beyond.max() < reach * np.ptp(x)
            near = cKDTree(truth).query(t.inverse(gen))[0] <= 0.05
            good[k] += near.sum()
            total[k] += len(gen)
    assert extended[0] == 0
    assert short >= 5 and extended[2] > extended[1]  # the ends it applies to are there, and were extended
    precision = good / total
    assert precision[1] > precision[2] + 0.02 and precision[0] > precision[2] + 0.03, precision


def test_min_confidence_drops_only_the_less_trusted_points(side_view):
    from zvec_core.config import CompleteConfig, PriorConfig

    _, canonical, _ = side_view
    every = get_completer(CompleteConfig()).complete(canonical)
    some = get_completer(CompleteConfig(prior=PriorConfig(min_confidence=0.2))).complete(canonical)
    keep = every.confidence >= 0.2
    assert 0 < some.n_generated < every.n_generated
    np.testing.assert_array_equal(some.points, every.points[keep | ~every.generated])
    assert (some.confidence[some.generated] >= 0.2).all()


def test_vehicle_figure_shades_by_confidence_and_shows_the_nearest_point():
    from zvec_core.figures import MEASURED, panel_pixel, panel_size, render_view, spans, vehicle_figure

    pts = np.array([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0],
                    [0.0, 0.1, 0.1], [0.0, 0.1, -0.1]])  # the last two: one pixel in the side view
    gen = np.array([True, True, True, False])
    conf = np.array([0.0, 1.0, 1.0, 1.0])
    span = spans(pts)
    colours = np.array([[250, 222, 190], [215, 85, 0], [215, 85, 0], MEASURED], float)
    side = render_view(pts, colours, "side", span, radius=0)
    assert side.shape[:2] == panel_size("side", span)
    (r0, r1, r2), (c0, c1, c2) = panel_pixel("side", pts[:3], span)
    # the side view looks along -z: the generated point at z = +0.1 hides the measured one
    # behind it; depth shading leaves the nearest points at full colour, the farthest at 60 %
    assert tuple(side[r2, c2]) == (215, 85, 0)
    assert tuple(side[r0, c0]) == tuple(np.rint([250 * 0.8, 222 * 0.8, 190 * 0.8]).astype(int))
    end = render_view(pts[[2, 3]], colours[[2, 3]], "end", span, radius=0)  # both seen, apart
    assert (end != 255).any(axis=2).sum() == 2

    img = vehicle_figure(pts, gen, conf)  # two rows (measured, completed) of three views
    assert img.dtype == np.uint8 and img.ndim == 3
    greens = (np.abs(img.astype(int) - MEASURED).max(axis=2) <= 40).sum()
    oranges = (np.abs(img.astype(int) - [215, 85, 0]).max(axis=2) <= 50).sum()
    pale = (np.abs(img.astype(int) - [250, 222, 190]).max(axis=2) <= 50).sum()
    # the measured point: 9 px in each of the top row's three views and in two of the
    # bottom row's (the side view hides it); generated points only in the bottom row
    assert greens == 5 * 9 and oranges > 0 and pale > 0
    plain = vehicle_figure(pts, gen)  # without confidence: every generated point deep orange
    assert (np.abs(plain.astype(int) - [250, 222, 190]).max(axis=2) <= 20).sum() == 0




def test_the_body_spans_every_measured_point_and_reads_the_ends_from_them(side_view):
    """Fitted to a subset (the points the outlier pass kept), the body still spans what was
    measured, and the ends seen are those of all the measured points."""
    from zvec_core.complete._body import fit_body

    _, canonical, _ = side_view
    x = canonical[:, 0]
    subset = canonical[x < x.max() - 0.2]  # the last fifth of the length left out of the fit
    z0 = float(np.median(canonical[:, 2]))
    g = float(canonical[:, 1].min())
    whole, info_whole = fit_body(canonical, z0, False, ground=g)
    body, info = fit_body(subset, z0, False, ground=g, evidence=canonical)
    # (an end the fit may move, by at most 0.05)
    assert body.x_f >= x.max() - 0.05 and body.x_r <= x.min() + 0.05
    assert info["ends_seen"] == info_whole["ends_seen"]
    short, info_short = fit_body(subset, z0, False, ground=g)
    # without the evidence the +x end would read as the section where the view was cut off
    assert info_whole["ends_seen"][1] and not info_short["ends_seen"][1]
