"""Completion interface and the weight-free prior backend."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.complete import IdentityCompleter, get_completer
from zvec_core.complete._body import thin
from zvec_core.complete._prior import observed_spacing, symmetry_plane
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


def test_one_side_view_is_mirrored_to_the_far_side(side_view):
    pv, canonical, t = side_view
    out = get_completer(CompleteConfig(prior=PriorConfig(body=False))).complete(canonical)
    restored = t.inverse(out.points)
    before = chamfer_l1_genpc(pv.points, pv.surface)
    after = chamfer_l1_genpc(restored, pv.surface)
    assert after < 0.7 * before  # the far side appears
    full = t.inverse(get_completer().complete(canonical).points)
    assert chamfer_l1_genpc(full, pv.surface) < 0.7 * before


def test_generated_density_matches_the_observation(side_view):
    _, canonical, _ = side_view
    out = get_completer().complete(canonical)
    s_obs = observed_spacing(canonical)
    s_gen = observed_spacing(out.points[out.generated])
    assert 0.5 < s_gen / s_obs < 2.5


def test_thinning_keeps_one_point_per_voxel(rng):
    pts = rng.random((5000, 3))
    kept = thin(pts, 0.1)
    keys = {tuple(k) for k in np.floor((kept - pts.min(0)) / 0.1).astype(int)}
    assert len(keys) == len(kept) <= 1000


def test_bad_complete_config():
    with pytest.raises(ConfigError, match="backend"):
        load_config(CompleteConfig, {"backend": "magic"})
