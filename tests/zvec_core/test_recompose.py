"""Recomposition on a scan small enough to write every expected value down: the order of the
points, every attribute of the generated points, the per-point columns it adds."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.cloud import PointCloud
from zvec_core.recompose import RestoredInstance, generated_attributes, recompose


@pytest.fixture
def scan():
    n = 10
    return PointCloud(
        np.arange(3 * n, dtype=float).reshape(n, 3), origin=[500000.0, 4e6, 12.0],
        index=np.arange(100, 100 + n),
        attributes={
            "intensity": np.array([1, 2, 3, 40, 50, 60, 61, 7, 8, 9], np.uint16),
            "gps_time": np.array([0, 1, 2, 3.5, 4.5, 10, 11, 12, 13, 14], np.float64),
            "classification": np.array([2, 2, 2, 1, 6, 6, 6, 7, 7, 2], np.uint8),
            "point_source_id": np.array([5, 5, 5, 9, 9, 3, 3, 3, 5, 5], np.uint16),
            "user_data": np.array([0, 0, 0, 4, 4, 4, 0, 0, 0, 0], np.uint8),
            "return_number": np.array([1, 1, 1, 2, 2, 2, 2, 1, 1, 1], np.uint8),
            "nir": np.full(10, 7.25, np.float32),
            "normals": np.ones((10, 3), np.float32),
        },
        meta={"las": {"scale": [0.001] * 3}})


def test_generated_points_take_the_instances_median_or_mode_or_zero(scan):
    out = generated_attributes(scan, np.array([3, 4, 5, 6]), 2)
    assert set(out) == set(scan.attributes)
    expect = {"intensity": 55, "gps_time": 7.25,  # medians of 40 50 60 61 and 3.5 4.5 10 11
              "classification": 6, "point_source_id": 3, "user_data": 4,  # modes (ties: the smaller)
              "return_number": 0, "nir": 0.0}
    for name, value in expect.items():
        assert out[name].dtype == scan.attributes[name].dtype and out[name].shape == (2,), name
        np.testing.assert_array_equal(out[name], value, err_msg=name)
    assert out["normals"].shape == (2, 3) and not out["normals"].any()
    # an integer median is rounded (half to even), not truncated
    scan.attributes["intensity"][[3, 4]] = [65535, 65532]
    assert generated_attributes(scan, np.array([3, 4]), 1)["intensity"][0] == 65534  # 65533.5
    # no measured points: zero everywhere; a NaN median: zero
    assert all(not v.any() for v in generated_attributes(scan, np.array([], np.int64), 3).values())
    scan.attributes["gps_time"][:] = np.nan
    assert generated_attributes(scan, np.array([0, 1]), 1)["gps_time"][0] == 0.0


def test_scene_is_background_then_each_instance_measured_then_generated(scan):
    gen_a = np.array([[0.5, 0.5, 0.5], [1.5, 1.5, 1.5]])
    insts = [RestoredInstance(7, np.array([3, 4, 5]), gen_a, np.array([0.9, 0.1])),
             RestoredInstance(2, np.array([8, 9]), np.array([9.0, 9.0, 9.0]))]  # no confidence given
    scene = recompose(scan, np.array([0, 1, 2]), insts)
    rows = [0, 1, 2, 3, 4, 5, -1, -1, 8, 9, -1]
    np.testing.assert_array_equal(scene.index, [scan.index[r] if r >= 0 else -1 for r in rows])
    measured = np.array([r >= 0 for r in rows])
    np.testing.assert_array_equal(scene.xyz[measured], scan.xyz[[r for r in rows if r >= 0]])
    np.testing.assert_array_equal(scene.xyz[~measured], np.vstack([gen_a, [9.0, 9.0, 9.0]]))
    a = scene.attributes
    np.testing.assert_array_equal(a["instance_id"], [-1, -1, -1, 7, 7, 7, 7, 7, 2, 2, 2])
    assert a["instance_id"].dtype == np.int32
    np.testing.assert_array_equal(a["completed"], ~measured)
    assert a["completed"].dtype == np.uint8
    np.testing.assert_array_equal(a["confidence"], np.float32([1, 1, 1, 1, 1, 1, 0.9, 0.1, 1, 1, 0]))
    assert a["confidence"].dtype == np.float32
    np.testing.assert_array_equal(a["intensity"], [1, 2, 3, 40, 50, 60, 50, 50, 8, 9, 8])
    np.testing.assert_array_equal(a["classification"][~measured], [6, 6, 2])
    assert a["normals"].shape == (11, 3)
    np.testing.assert_array_equal(scene.origin, scan.origin)
    assert scene.meta == scan.meta
    scene.origin[0] = 0.0
    scene.meta["x"] = 1
    assert scan.origin[0] == 500000.0 and "x" not in scan.meta  # copies, not the scan's own


def test_no_instances_is_the_background_alone(scan):
    scene = recompose(scan, np.array([4, 2]), [])
    np.testing.assert_array_equal(scene.index, scan.index[[4, 2]])
    assert not scene.attributes["completed"].any() and (scene.attributes["instance_id"] == -1).all()
    assert (scene.attributes["confidence"] == 1).all()
