"""The weights hsm_ros ships: produced by hsm_train, small, and the default everywhere."""

import pytest

from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, load_checkpoint
from hsm_ros.inference.matcher import StereoMatcher

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no weights shipped yet")


def test_shipped_weights_come_from_hsm_train_and_fit_the_budget():
    assert DEFAULT_WEIGHTS.stat().st_size <= 15 * 2**20
    _, metadata = load_checkpoint(DEFAULT_WEIGHTS)
    assert metadata["iterations"] > 0 and metadata["code_version"] != "unknown"
    assert metadata["augmentations"]["chromatic"] and "metrics" in metadata


def test_matcher_uses_them_by_default():
    assert StereoMatcher().metadata["iterations"] > 0  # precision: any (the weights' metadata)
