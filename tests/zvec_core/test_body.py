"""The parametric vehicle body of the prior completer: distance, sampling, fitting."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from zvec_core.complete import get_completer
from zvec_core.complete._body import (K, _NAMES, Body, _batch, _far_end_prior, _Objective, _pack, _wheel_positions,
                                      _abrupt_share, end_seen, face_fill, far_wheel_length, fit_body)
from zvec_core.complete._prior import observed_spacing


def _car(**kw) -> Body:
    """A sedan-like body in canonical units (unit length, ground at y = −0.15)."""
    u = np.linspace(0, 1, K)
    roof = np.interp(u, [0, 0.05, 0.25, 0.38, 0.65, 0.78, 1], [0.62, 0.70, 0.70, 1, 1, 0.62, 0.58])
    ground, height = -0.15, 0.30
    args = dict(x_r=-0.5, x_f=0.5, z0=0.0, ground=ground, half=0.19, taper=0.12,
                clearance=0.12 * height, rise=0.1 * height, exponent=6.0, tumblehome=0.22,
                belt=0.62, tops=tuple(ground + height * roof))
    args.update(kw)
    return Body(**args)


def test_distance_matches_brute_force_near_the_skin(rng):
    body = _car()
    dense = body.sample(0.002)
    # points near the body's skin (the distance leaves out wheels; the sample leaves out
    # the underside), pushed off along random directions
    skin = dense[dense[:, 1] > body.ground + 2.2 * body.wheel_radius]
    base = skin[rng.choice(len(skin), 3000, replace=False)]
    # on the skin: zero (up to the sample's own spacing)
    assert np.percentile(body.distance(base), 99) < 0.002
    # a few millimetres off it (canonical; the fit's robust scale is 0.004): the closed
    # form is within ~3 mm of the brute-force distance for nine points in ten
    p = base + rng.normal(size=base.shape) * 0.005
    err = np.abs(body.distance(p) - cKDTree(dense).query(p)[0])
    assert np.percentile(err, 90) < 0.004
    assert np.percentile(err, 99) < 0.015


def test_a_batch_of_bodies_gives_each_bodys_distances(rng):
    bodies = [_car(), _car(half=0.17, exponent=3.0, x_f=0.45), _car(tumblehome=0.0, z0=0.02)]
    p = rng.uniform([-0.6, -0.2, -0.3], [0.6, 0.25, 0.3], size=(500, 3))
    V = np.stack([_pack(b) for b in bodies])
    batch = _batch(V, bodies[0]).distance(p)
    for i, b in enumerate(bodies):
        np.testing.assert_allclose(batch[i], b.distance(p), rtol=1e-12, atol=1e-12)


def test_batched_jacobian_equals_column_by_column_differences(rng):
    body = _car()
    p = body.sample(0.01)
    p = p[rng.choice(len(p), 400, replace=False)] + rng.normal(size=(400, 3)) * 0.01
    v = _pack(body)
    lo, hi = v - 0.05, v + 0.05
    hi[_NAMES.index("x_f")] = v[_NAMES.index("x_f")] + 1e-4  # the step turns backwards
    lo[_NAMES.index("x_r")], hi[_NAMES.index("x_r")] = v[_NAMES.index("x_r")] - 1e-9, v[_NAMES.index("x_r")] + 1e-9
    A, c = rng.normal(size=(5, len(v))), rng.normal(size=5)
    obj = _Objective(body, p, A, c, lo, hi, 0.004)
    jac = obj.jacobian(v)
    f0 = obj.residuals(v)
    for j in range(len(v)):
        if j == _NAMES.index("x_r"):  # pinned by its bounds
            assert not jac[:len(p), j].any()
            continue
        h = 1e-3 * max(1.0, abs(v[j])) * (1 if v[j] >= 0 else -1)
        if v[j] + h > hi[j]:
            h = -h
        e = np.zeros(len(v))
        e[j] = h
        ref = (obj.residuals(v + e) - f0) / h
        # (the nearest section is held: where the step changes it, the two differ)
        assert np.mean(np.isclose(jac[:, j], ref, rtol=1e-9, atol=1e-9)) > 0.99
        np.testing.assert_allclose(jac[:, j], ref, rtol=0, atol=0.1)
    assert np.abs(jac[:len(p), len(_NAMES):]).sum(axis=0).min() > 0  # every knot moves some point


def test_samples_cover_the_surface_evenly():
    body = _car(exponent=12.0)  # boxy: its parametric angle would leave the flat sides empty
    spacing = 0.005
    pts = body.sample(spacing)
    fine = body.sample(0.0015)
    holes = cKDTree(pts).query(fine)[0]
    assert holes.max() < 3 * spacing
    assert 0.5 < observed_spacing(pts) / spacing < 2.0


def test_no_underside_and_nothing_inside_the_wheels():
    body = _car()
    pts = body.sample(0.004)
    # the underside between the axles is hidden from any sensor and not sampled
    mid = (np.abs(pts[:, 0]) < 0.15) & (np.abs(pts[:, 2]) < 0.1)
    assert not np.any(mid & (pts[:, 1] < body.ground + body.clearance + 0.01))
    assert not body.in_wheels(pts, margin=0.003).any()


def test_fit_recovers_a_known_body(rng):
    truth = _car(half=0.2, exponent=7.0, tumblehome=0.18)
    obs = truth.sample(0.004)
    obs = obs + rng.normal(scale=0.001, size=obs.shape)
    fitted, info = fit_body(obs, 0.0, True, ground=truth.ground)
    assert fitted.half == pytest.approx(truth.half, abs=0.005)
    assert fitted.length == pytest.approx(truth.length, abs=0.02)
    assert np.max(np.abs(np.array(fitted.tops) - truth.tops)) < 0.03
    assert info["body_residual_median"] < 0.003
    # and the fitted body is within a few millimetres of the truth everywhere
    assert np.percentile(cKDTree(truth.sample(0.003)).query(fitted.sample(0.003))[0], 95) < 0.008


def test_fit_estimates_the_ground_of_a_view_from_above(rng):
    truth = _car()
    pts = truth.sample(0.004)
    roof_only = pts[pts[:, 1] > truth.ground + 0.6 * truth.height]
    with_ground, _ = fit_body(roof_only, 0.0, True, ground=truth.ground)
    guessed, _ = fit_body(roof_only, 0.0, True)
    assert with_ground.ground == truth.ground
    # from the height-to-width ratio of cars: within 15 % of the height
    assert abs(guessed.ground - truth.ground) < 0.15 * truth.height


def test_end_faces_seen_or_not():
    truth = _car()
    pts = truth.sample(0.004)
    ground, height = truth.ground, truth.height
    assert end_seen(pts, ground, height, 1) and end_seen(pts, ground, height, -1)
    # cut off the rear half: what remains at −x is a slice through the cabin and the roof
    # edge, not an end face; mimic a scanner that saw only the upper body there
    front = pts[(pts[:, 0] > 0) | (pts[:, 1] > ground + 0.7 * height)]
    front = front[front[:, 0] > -0.3]
    assert end_seen(front, ground, height, 1) and not end_seen(front, ground, height, -1)


def test_a_section_where_the_view_was_cut_off_is_not_an_end_face():
    truth = _car()
    pts = truth.sample(0.004)
    ground, height = truth.ground, truth.height
    # the rear quarter cut away: the last slice at −x is a full section through the cabin
    # (sills to roof, both side panels), as tall and as deep as an end face, but with
    # nothing between the panels — inside the car
    kept = pts[pts[:, 0] > truth.x_r + 0.25 * truth.length]
    rear = kept[:, 0] < kept[:, 0].min() + 0.03
    front = kept[:, 0] > kept[:, 0].max() - 0.03
    assert face_fill(kept, rear, ground, height) == 0.0
    assert face_fill(kept, front, ground, height) >= 0.75  # bumper, number plate, lights
    assert not end_seen(kept, ground, height, -1) and end_seen(kept, ground, height, 1)


def test_unseen_ends_extend_where_the_view_stops_abruptly():
    truth = _car()
    pts = truth.sample(0.004)
    ground, height = truth.ground, truth.height
    # the rear quarter cut away (an abrupt stop) and the front never seen face-on: of its
    # last 15 % only the bonnet and wings, thinning out towards the nose
    rng = np.random.default_rng(0)
    t = (pts[:, 0] - (truth.x_f - 0.15 * truth.length)) / (0.15 * truth.length)
    fade = (t > 0) & ((pts[:, 1] < ground + 0.5 * height) | (rng.random(len(pts)) < t))
    kept = pts[(pts[:, 0] > truth.x_r + 0.25 * truth.length) & ~fade]
    assert not end_seen(kept, ground, height, -1) and not end_seen(kept, ground, height, 1)
    assert _abrupt_share(kept, -1) == 1.0 and _abrupt_share(kept, 1) == 0.0
    fitted, info = fit_body(kept, 0.0, True, ground=ground)
    assert info["ends_seen"] == [False, False]
    # the length a typical car has for its width, all of what is missing at the rear
    assert fitted.x_f == pytest.approx(kept[:, 0].max(), abs=0.06)
    assert kept[:, 0].min() - fitted.x_r > 0.12  # (half of it each side before: 0.07)
    # a view that fades out towards both ends extends both alike
    to_end = np.minimum(pts[:, 0] - truth.x_r, truth.x_f - pts[:, 0]) / (0.15 * truth.length)
    faded = pts[rng.random(len(pts)) < to_end]
    assert _abrupt_share(faded, -1) == 0.5


def test_far_end_prior_gives_a_hidden_front_a_bonnet():
    ground, height = 0.0, 1.0
    tops = np.full(K, 1.0)
    central = np.zeros(K, bool)
    central[:10] = True  # roof seen only towards −x, tall there: an upright rear
    measured = central.copy()
    prior, mask = _far_end_prior(tops, central, measured, ground, height, {-1: True, 1: False})
    assert mask[10:].all() and not mask[:10].any()
    assert prior[-1] == pytest.approx(0.62) and prior[12] == pytest.approx(1.0)
    # a low seen end (a bonnet or a boot) below a long roof: nothing is assumed
    low = tops.copy()
    low[:3] = 0.6
    central[:22] = True
    _, mask = _far_end_prior(low, central, central.copy(), ground, height, {-1: True, 1: False})
    assert not mask.any()


def test_far_end_prior_lowers_the_end_behind_a_short_cabin():
    ground, height = 0.0, 1.0
    u = np.linspace(0, 1, K)
    # seen from the −x end: a bonnet (low), a windscreen, a roof over 15 % of the length
    # and the start of its drop (a rear window) at 0.5
    tops = np.interp(u, [0, 0.18, 0.3, 0.45, 0.52, 1], [0.62, 0.62, 1.0, 1.0, 0.75, 0.75])
    central = u <= 0.45
    measured = u <= 0.52
    prior, mask = _far_end_prior(tops, central, measured, ground, height, {-1: True, 1: False})
    assert mask[u > 0.45].all() and not mask[u <= 0.45].any()
    assert np.allclose(prior[u > 0.6], 0.63)  # a deck: boot, bed or bonnet
    assert np.all(np.diff(prior[u > 0.4]) <= 1e-12)  # dropping from the roof, not rising
    # the view stops on the roof (a van seen from in front): no drop seen, no deck
    _, mask = _far_end_prior(tops, central, central.copy(), ground, height, {-1: True, 1: False})
    assert not mask.any()
    # a long roof seen (an estate, SUV or van) carries on
    long_roof = np.interp(u, [0, 0.18, 0.3, 0.75, 1], [0.62, 0.62, 1.0, 1.0, 1.0])
    central = u <= 0.75
    _, mask = _far_end_prior(long_roof, central, central.copy(), ground, height, {-1: True, 1: False})
    assert not mask.any()


def test_far_wheel_gives_the_length_of_a_vehicle_seen_from_one_end(rng):
    body = _car()
    pts = body.sample(0.004)
    ground, height, r = body.ground, body.height, body.wheel_radius
    rear_axle = body.wheels()[0][0][0]
    # the front seen; of the rear only the near half of the tyres' bottoms (through gaps)
    tyre = (pts[:, 1] < ground + 0.5 * r) & (pts[:, 0] > rear_axle) & (pts[:, 0] < rear_axle + r)
    front = pts[pts[:, 0] > -0.05]
    seen = np.r_[front, pts[tyre]]
    assert end_seen(seen, ground, height, 1) and not end_seen(seen, ground, height, -1)
    est = far_wheel_length(seen, ground, height, seen[:, 0].max(), -1)
    assert est == pytest.approx(body.length, rel=0.003)  # the axle on the tread arc
    fitted, info = fit_body(seen, 0.0, True, ground=ground)
    assert fitted.length == pytest.approx(body.length, rel=0.02)
    assert info["length_from"] == "far wheel" and fitted.caps == (True, True)  # placed: closed
    # no tyre beyond mid-length: no estimate (the length then comes from the width, and
    # the end the width guessed stays open)
    assert far_wheel_length(front, ground, height, seen[:, 0].max(), -1) is None
    # (the cut at −0.05 would read as an end face; keep only its upper body, as a scanner would)
    nose = front[(front[:, 0] > 0) | (front[:, 1] > ground + 0.7 * height)]
    guessed, info = fit_body(nose, 0.0, True, ground=ground)
    assert info["length_from"] == "width" and guessed.caps == (False, True)
    # floor left over under the whole vehicle is not a tyre: it would make it too short
    floor = np.c_[rng.uniform(-0.5, 0.5, 300), np.full(300, ground + 0.005), rng.uniform(-0.15, 0.15, 300)]
    assert far_wheel_length(np.r_[front, floor], ground, height, seen[:, 0].max(), -1) is None
    # nor is a wheel stop across the bay beyond the hidden end (taken for a tyre, it would
    # make the vehicle 30 % too long): tyres stand at the sides, so given the plane and
    # the width the estimate is refused rather than wrong
    stop = np.c_[rng.uniform(-0.56, -0.52, 300), rng.uniform(ground, ground + 0.02, 300),
                 rng.uniform(-0.15, 0.15, 300)]
    x_seen = seen[:, 0].max()
    assert far_wheel_length(np.r_[front, stop], ground, height, x_seen, -1) > 1.25 * body.length  # blind
    for cloud in (np.r_[front, stop], np.r_[seen, stop]):
        assert far_wheel_length(cloud, ground, height, x_seen, -1, z0=0.0, half=body.half) is None
    # the tyres alone, at the sides: the same length as without the plane and width
    assert far_wheel_length(seen, ground, height, x_seen, -1, z0=0.0, half=body.half) == pytest.approx(est)


@pytest.mark.parametrize("seed", [0, 4, 8])
def test_aisle_views_get_their_hidden_end_at_the_true_length(seed):
    from zvec_core.normalize import normalize
    from zvec_core.synth import make_partial_vehicle

    pv = make_partial_vehicle(seed, view="aisle", points=20000)
    canonical, t = normalize(pv.points)
    out = get_completer().complete(canonical, ground=float(t.forward(pv.center[None])[0, 1]))
    true_length = np.ptp(t.forward(pv.surface)[:, 0])
    assert out.info["length"] == pytest.approx(true_length, rel=0.02)
    assert out.info["length_from"] == "far wheel"


def test_wheels_are_placed_on_the_arc_their_tread_shows(rng):
    from dataclasses import replace

    truth = replace(_car(), wheel_x=(-0.29, 0.31))  # 1 cm off the prior wheelbase each
    pts = truth.sample(0.003)
    pts = pts + rng.normal(scale=0.001, size=pts.shape)
    guess = replace(truth, wheel_x=())
    r = truth.wheel_radius
    rear, front = truth.wheel_x
    np.testing.assert_allclose(_wheel_positions(pts, guess), truth.wheel_x, atol=0.05 * r)
    # seen from the front: of each tyre only the half facing it (the median of those
    # points lies about half a radius forward of the axle)
    half = pts[~((np.abs(pts[:, 0] - rear) < 1.3 * r) & (pts[:, 0] < rear))
               & ~((np.abs(pts[:, 0] - front) < 1.3 * r) & (pts[:, 0] < front))]
    np.testing.assert_allclose(_wheel_positions(half, guess), truth.wheel_x, atol=0.05 * r)
    # no tyre seen: the prior wheelbase
    high = pts[pts[:, 1] > truth.ground + 0.6 * r]
    assert _wheel_positions(high, guess) == pytest.approx((-0.3, 0.3))


def test_moving_an_end_leaves_the_roof_line_where_it_was_measured():
    from dataclasses import replace

    body = _car()
    pinned = replace(body, knots_x=(body.x_r, body.x_f))
    x = np.linspace(-0.45, 0.45, 50)
    np.testing.assert_allclose(pinned.top(pinned.u(x)), body.top(body.u(x)))
    longer = replace(pinned, x_r=body.x_r - 0.05)  # the rear moved out: the cabin stays put
    np.testing.assert_allclose(longer.top(longer.u(x)), body.top(body.u(x)))
    assert longer.top(longer.u(np.array([-0.53])))[0] == pytest.approx(body.tops[0])  # carried on
    # without fixed knots the whole roof line stretches with the end (the cabin's rear
    # wall moves 2 cm: the fit used that to align a knot with it, and pulled a seen
    # pickup's tailgate 8 cm out)
    stretched = replace(body, x_r=body.x_r - 0.05)
    assert np.abs(stretched.top(stretched.u(x)) - body.top(body.u(x))).max() > 0.01


@pytest.mark.parametrize("seed", [1, 5])
def test_the_roof_line_follows_a_vans_steep_front_where_seen(seed):
    # a van seen from in front: bonnet, windscreen and roof drop 0.45 H within 12 % of
    # the length; smoothing the roof line as strongly as a saloon's (weight 0.05) left it
    # 16–18 cm off the seen bonnet (now 7–9 cm at worst)
    from zvec_core.complete._prior import symmetry_plane
    from zvec_core.normalize import normalize
    from zvec_core.synth import make_partial_vehicle

    pv = make_partial_vehicle(seed, body_type="van", view="front", points=8000)
    canonical, t = normalize(pv.points)
    truth = t.forward(pv.surface)
    body, _ = fit_body(canonical, symmetry_plane(canonical)[0], True,
                       ground=float(t.forward(pv.center[None])[0, 1]))
    errors = []
    for x in np.linspace(canonical[:, 0].min() + 0.01, canonical[:, 0].max() - 0.01, 40):
        here, seen = np.abs(truth[:, 0] - x) < 0.01, np.abs(canonical[:, 0] - x) < 0.01
        top = truth[here, 1].max()
        if seen.sum() > 20 and canonical[seen, 1].max() > top - 0.01:  # the top seen here
            errors.append(abs(body.top(body.u(x)) - top) * t.scale)
    assert len(errors) >= 4 and max(errors) < 0.12 and np.mean(errors) < 0.04  # metres


@pytest.mark.parametrize("seed", [0, 4])
def test_the_ground_not_given_is_where_the_tyres_touch(seed):
    # seen from the aisle, a handful of points show the tyres' contact; the 0.5th
    # percentile of the heights lay 0.07–0.1 of the height above the floor
    from zvec_core.complete._prior import symmetry_plane
    from zvec_core.normalize import normalize
    from zvec_core.synth import make_partial_vehicle

    pv = make_partial_vehicle(seed, view="aisle", points=20000)
    canonical, t = normalize(pv.points)
    body, _ = fit_body(canonical, symmetry_plane(canonical)[0], True)
    floor = float(t.forward(pv.center[None])[0, 1])
    assert abs(body.ground - floor) < 0.03 * pv.height / t.scale


@pytest.mark.parametrize("shape", ["plane", "line", "blob"])
def test_degenerate_inputs_complete_without_error(rng, shape):
    n = 500
    if shape == "plane":
        pts = np.c_[rng.uniform(-0.5, 0.5, n), np.zeros(n), rng.uniform(-0.2, 0.2, n)]
    elif shape == "line":
        pts = np.c_[np.linspace(-0.5, 0.5, n), np.zeros(n), np.zeros(n)]
    else:
        pts = rng.normal(scale=0.05, size=(n, 3))
    out = get_completer().complete(pts)
    np.testing.assert_array_equal(out.points[:n], pts)
    assert np.isfinite(out.points).all()


def test_sparse_input_is_completed_as_densely_as_the_whole(rng):
    body = _car()
    full = body.sample(0.003)
    full = full[full[:, 1] > body.ground + 0.3 * body.height]  # everything but the lower body
    sparse = full[rng.choice(len(full), len(full) // 100, replace=False)]
    c_full = get_completer().complete(full, ground=body.ground)
    c_sparse = get_completer().complete(sparse, ground=body.ground)
    # the far side and the gaps between the sparse points are filled, at about the
    # spacing of a surface of ``target_points`` (not at the sparse input's spacing)
    s_gen = observed_spacing(c_sparse.points[c_sparse.generated])
    assert s_gen < 0.4 * observed_spacing(sparse)
    assert s_gen < 2 * observed_spacing(c_full.points[c_full.generated])
    gaps = cKDTree(c_sparse.points).query(body.sample(0.004))[0]
    assert np.percentile(gaps, 95) < 0.015
