"""Synthetic scenes: the ground truth is right (warping the right view by it gives the left)."""

import cv2
import numpy as np
import pytest

from hsm_ros.datasets.synthetic import drive, stereo_rig, textured_pair


def _warp_error(frame, extra_shift: float = 0.0) -> np.ndarray:
    height, width = frame.ground_truth.shape
    columns = np.arange(width, dtype=np.float32)[None, :] - frame.ground_truth - extra_shift
    rows = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    warped = cv2.remap(frame.right.astype(np.float32), columns, rows, cv2.INTER_LINEAR)
    return np.abs(warped - frame.left.astype(np.float32)).mean(axis=-1)[frame.nonoccluded]


@pytest.fixture(scope="module")
def frames():
    return list(drive(width=320, height=240, max_disparity=96, frames=2, seed=5, noise=0.0))


def test_warping_the_right_view_by_the_ground_truth_gives_the_left(frames):
    for frame in frames:
        error = _warp_error(frame)
        assert np.median(error) < 1.0 and np.percentile(error, 90) < 5.0
        # A ground truth off by one pixel would show: the same check fails clearly.
        wrong = _warp_error(frame, extra_shift=1.0)
        assert np.median(wrong) > 2 * np.median(error) + 0.5


def test_frames_have_range_occlusions_and_motion(frames):
    first, second = frames
    assert first.left.shape == first.right.shape == (240, 320, 3) and first.left.dtype == np.uint8
    assert first.ground_truth.max() <= 96 and first.ground_truth.max() > 40  # near things fill the range
    assert first.ground_truth.min() < 1  # the far sky
    assert 0.02 < 1 - first.nonoccluded.mean() < 0.4  # occlusions exist, but not everywhere
    assert not np.array_equal(first.left, second.left), "the camera did not move"


def test_deterministic_given_a_seed():
    one, two = (next(drive(width=64, height=48, max_disparity=32, frames=1, seed=9)) for _ in range(2))
    np.testing.assert_array_equal(one.left, two.left)
    np.testing.assert_array_equal(one.ground_truth, two.ground_truth)
    other = next(drive(width=64, height=48, max_disparity=32, frames=1, seed=10))
    assert not np.array_equal(one.left, other.left)


def test_large_disparities_at_high_resolution():
    focal_length, baseline, nearest_m = stereo_rig(width=2048, height=1536, max_disparity=512)
    assert focal_length * baseline / nearest_m == pytest.approx(0.95 * 512)


def test_bad_rig():
    with pytest.raises(ValueError, match="16x16"):
        stereo_rig(width=8, height=8, max_disparity=64)


def test_textured_pair_ground_truth():
    left, right = textured_pair(20, 30, shift=7, seed=3)
    np.testing.assert_array_equal(left[:, 7:], right[:, :-7])  # left(x) = right(x - d)


def test_a_rig_of_ones_own_sets_focal_length_and_baseline_and_keeps_the_range():
    frame = next(drive(width=320, height=240, max_disparity=96, frames=1, seed=5, focal_length=500.0, baseline=0.9))
    assert (frame.focal_length, frame.baseline) == (500.0, 0.9)
    assert 0.5 * 96 < frame.ground_truth.max() <= 0.95 * 96 + 1e-3  # near objects fill the range
    default = next(drive(width=320, height=240, max_disparity=96, frames=1, seed=5))
    assert (default.focal_length, default.baseline) == stereo_rig(width=320, height=240, max_disparity=96)[:2]
    with pytest.raises(ValueError, match=r"baseline 2 m puts the road at the bottom row at 150 px"):
        stereo_rig(width=320, height=240, max_disparity=96, baseline=2.0)
    with pytest.raises(ValueError, match="must be positive, got -1"):
        stereo_rig(width=320, height=240, max_disparity=96, focal_length=-1.0)
