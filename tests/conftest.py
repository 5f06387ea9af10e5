"""Shared fixtures: small synthetic garages made once per session (no files from ../shared)."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.synth import GarageConfig, make_garage

SMALL = dict(size=(20.0, 15.0), cars=10, points=900_000, clutter=4, ducts=2)


@pytest.fixture(scope="session")
def small_garage():
    """A 20 m × 15 m level (two rows, one of them angled), 10 vehicles, ~900 k points (the default scan density)."""
    return make_garage(GarageConfig(seed=7, **SMALL))


@pytest.fixture(scope="session")
def ramp_garage():
    return make_garage(GarageConfig(seed=3, ramp_slope=0.03, ceiling=False, **SMALL))


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
