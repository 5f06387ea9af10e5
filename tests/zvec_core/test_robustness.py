"""Robustness to input sparsity (paper Table 3 protocol)."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.complete import IdentityCompleter, get_completer
from zvec_core.normalize import normalize
from zvec_core.robustness import robustness
from zvec_core.synth import make_partial_vehicle


class Recording:
    """The real completer, noting the ground it was given on each call."""

    name = "recording"

    def __init__(self, inner):
        self.inner, self.grounds = inner, []

    def complete(self, partial, ground=None):
        self.grounds.append(ground)
        return self.inner.complete(partial, ground=ground)


@pytest.fixture(scope="module")
def vehicle():
    return make_partial_vehicle(7, view="aisle", points=3000)


def test_identity_completion_reads_zero_against_its_own_input(vehicle):
    res = robustness(IdentityCompleter(), [vehicle.points], ratios=(0.5, 0.1))
    assert set(res) == {0.5, 0.1} and all(r["n"] == 1 for r in res.values())
    for r in res.values():
        # nothing added, nothing resampled: zero up to the ε in the denominator
        assert r["vs_raw_down"] == pytest.approx(0.0, abs=1e-4)
        assert r["vs_raw_full"] > 0 and r["vs_completed_full"] > 0


def test_the_floor_given_reaches_every_completion(vehicle):
    pts = vehicle.points
    floor = (np.array([0.0, 0.0, 1.0]), 0.0)  # the synthetic vehicle stands on z = 0
    rec = Recording(get_completer())
    given = robustness(rec, [pts], ratios=(0.25, 0.01), floors=[floor])
    _, t = normalize(pts)
    expected = t.ground_height(pts, *floor)
    assert len(rec.grounds) == 3 and np.allclose(rec.grounds, expected)  # full, 25 %, 1 %
    rec.grounds.clear()
    estimated = robustness(rec, [pts], ratios=(0.25, 0.01))
    assert rec.grounds == [None, None, None]
    again = robustness(Recording(get_completer()), [pts], ratios=(0.25, 0.01), floors=[floor])
    assert again == given  # seeded: the same downsampling, the same completions
    assert all(np.isfinite(v["vs_completed_full"]) for v in (*given.values(), *estimated.values()))
    with pytest.raises(ValueError, match="2 floors for 1 inputs"):
        robustness(rec, [pts], ratios=(0.5,), floors=[floor, floor])


def test_accuracy_against_the_truth_under_downsampling(vehicle):
    """Robustness as accuracy (issue 16): with the true surface given, each ratio is scored
    by F@5 cm and CD-L1 against it. The identity against its own input as truth: exact at
    full size, then only what the subsample covers; the prior from 10 % beats the identity
    from 10 % against the real surface."""
    from zvec_core.metrics import chamfer_l1_genpc, fscore

    pts, truth = vehicle.points, vehicle.surface
    own = robustness(IdentityCompleter(), [pts], ratios=(0.5, 0.1), truths=[pts])
    assert own["full"]["f_score"] == 1.0 and own["full"]["cd_l1"] == pytest.approx(0.0, abs=1e-12)
    assert 1.0 > own[0.5]["f_score"] > own[0.1]["f_score"] and 0 < own[0.5]["cd_l1"] < own[0.1]["cd_l1"]
    ident = robustness(IdentityCompleter(), [pts], ratios=(0.1,), truths=[truth])
    prior = robustness(get_completer(), [pts], ratios=(0.1,), truths=[truth])
    assert prior[0.1]["f_score"] > ident[0.1]["f_score"] + 0.1
    assert prior[0.1]["cd_l1"] < ident[0.1]["cd_l1"]
    # the full input's entry is the completion of the whole scan, scored independently
    can, t = normalize(pts)
    done = t.inverse(get_completer().complete(can).points)
    assert prior["full"]["f_score"] == pytest.approx(fscore(done, truth, 0.05)["fscore"])
    assert prior["full"]["cd_l1"] == pytest.approx(chamfer_l1_genpc(done, truth))
    with pytest.raises(ValueError, match="2 truths for 1 inputs"):
        robustness(IdentityCompleter(), [pts], ratios=(0.5,), truths=[truth, truth])


def test_kl_noise_floor_is_what_two_halves_of_one_scan_read(vehicle):
    from zvec_core.robustness import kl_noise_floor

    floor = kl_noise_floor([vehicle.points])
    assert 0 < floor and np.isfinite(floor) and kl_noise_floor([vehicle.points]) == floor
    # a denser scan of the same shape: halves agree better
    dense = make_partial_vehicle(7, view="aisle", points=24000).points
    assert kl_noise_floor([dense]) < floor
