"""Metrics on hand-made maps whose answers are known."""

import numpy as np
import pytest

from hsm_ros.evaluation.metrics import (
    depth_range_metrics,
    disparity_metrics,
    kitti_counts,
    kitti_interpolate_background,
    middlebury_metrics,
)


def test_known_errors():
    truth = np.array([[10.0, 20.0, 30.0, 40.0, np.nan]])
    prediction = np.array([[10.5, 21.5, 33.0, np.inf, 5.0]])  # errors 0.5, 1.5, 3, missing; NaN truth skipped
    metrics = disparity_metrics(prediction, truth)
    assert metrics["pixels"] == 4
    assert metrics["bad1"] == 75.0 and metrics["bad2"] == 50.0 and metrics["bad4"] == 25.0
    assert metrics["avgerr"] == pytest.approx((0.5 + 1.5 + 3) / 3)
    assert metrics["rms"] == pytest.approx(np.sqrt((0.25 + 2.25 + 9) / 3))
    assert metrics["A50"] == 1.5 and metrics["A99"] == np.inf
    assert metrics["D1"] == 25.0  # only the missing pixel: 3 px is not > 3 px
    assert metrics["density"] == 75.0


def test_depth_ranges():
    truth = np.array([[50.0, 10.0, 2.0]])  # f t = 500 -> 10 m, 50 m, 250 m
    metrics = depth_range_metrics(truth + 1, truth, focal_length=500.0, baseline=1.0)
    assert [m["pixels"] for m in metrics.values()] == [1, 1, 0]
    assert metrics["0-25 m"]["avgerr"] == 1.0


def test_shape_mismatch():
    with pytest.raises(ValueError, match="differ in shape"):
        disparity_metrics(np.zeros((2, 2)), np.zeros((2, 3)))


def test_middlebury_counts_invalid_as_bad_and_clips_to_ndisp():
    truth = np.array([[10.0, 20.0, 30.0, 40.0, np.inf, 50.0]])
    truth[0, 4] = np.nan
    prediction = np.array([[10.4, 20.7, 31.5, np.inf, 1.0, 90.0]])  # errors 0.4, 0.7, 1.5, invalid; 90 -> 60: 10
    metrics = middlebury_metrics(prediction, truth, max_disparity=60)
    assert metrics["pixels"] == 5
    assert metrics["bad0.5"] == 80.0 and metrics["bad1"] == 60.0 and metrics["bad2"] == 40.0 and metrics["bad4"] == 40.0
    assert metrics["invalid"] == 20.0
    assert metrics["avgerr"] == pytest.approx((0.4 + 0.7 + 1.5 + 10) / 4)
    assert metrics["A99"] == np.inf
    nonocc = middlebury_metrics(prediction, truth, np.array([[True, True, True, False, False, False]]))
    assert nonocc["pixels"] == 3 and nonocc["invalid"] == 0 and nonocc["bad1"] == pytest.approx(100 / 3)


def test_kitti_outlier_needs_3px_and_5_percent():
    truth = np.array([[100.0, 50.0, 10.0, 30.0]], np.float32)
    prediction = np.array([[104.0, 54.0, 13.0, 30.0]], np.float32)  # 4 px < 5 % of 100; 4 px > 5 % of 50; 3 px not > 3
    rates = kitti_counts(prediction, truth, foreground=np.array([[False, True, False, True]])).rates()
    assert rates["D1-all"] == 25.0 and rates["D1-fg"] == 50.0 and rates["D1-bg"] == 0.0
    assert rates["Out-3"] == 50.0 and rates["avgerr"] == pytest.approx(11 / 4) and rates["density"] == 100
    assert np.isnan(kitti_counts(prediction, truth).rates()["D1-fg"])
    assert disparity_metrics(prediction, truth)["D1"] == rates["D1-all"]  # one rule for both


def test_kitti_pools_pixels_over_images():
    big = kitti_counts(np.zeros((1, 8), np.float32), np.full((1, 8), 10.0, np.float32))  # 8 outliers of 8
    small = kitti_counts(np.full((1, 2), 10.0, np.float32), np.full((1, 2), 10.0, np.float32))  # 0 of 2
    assert (big + small).rates()["D1-all"] == 80.0  # not the mean of 100 and 0


def test_kitti_background_interpolation():
    disparity = np.array([[np.inf, 5, np.nan, np.nan, 3, np.inf],
                          [2, np.nan, 8, 9, 9, 9],
                          [np.nan] * 6], np.float32)
    filled = kitti_interpolate_background(disparity)
    np.testing.assert_array_equal(filled[0], [5, 5, 3, 3, 3, 3])  # gap: the farther neighbour; ends: nearest
    np.testing.assert_array_equal(filled[1], [2, 2, 8, 9, 9, 9])
    np.testing.assert_array_equal(filled[2], filled[1])  # an empty bottom row: the last row with values
    rates = kitti_counts(disparity, np.full((3, 6), 3.0, np.float32)).rates()
    assert rates["density"] == pytest.approx(100 * 7 / 18)
