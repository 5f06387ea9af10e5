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
