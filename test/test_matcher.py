"""StereoMatcher: conversions, padding/cropping, scale, max disparity, entropy mask, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from conftest import requires_bf16, textured_pair

from hsm_ros.inference.checkpoint import IMAGENET, default_weights_path, load_network
from hsm_ros.inference.geometry import network_max_disparity, padded_size
from hsm_ros.inference.matcher import SlowBackendWarning, StereoMatcher, backend_warning


@pytest.mark.parametrize(
    ("max_disparity", "scale", "expected"),
    [(256, 1, 256), (192, 1, 192), (100, 1, 128), (64, 1, 128), (300, 0.5, 192), (700, 0.25, 192), (1, 0.25, 128)],
)
def test_max_disparity_rounding(max_disparity, scale, expected):
    assert network_max_disparity(max_disparity, scale) == expected


def test_max_disparity_must_be_positive():
    with pytest.raises(ValueError, match="positive"):
        network_max_disparity(0, 1)


@pytest.mark.parametrize(("extent", "expected"), [(1, 128), (128, 128), (129, 192), (375, 384), (1242, 1280)])
def test_padded_size(extent, expected):
    assert padded_size(extent) == expected


def test_pad_and_crop_round_trip(random_network):
    """The matcher's output is the network's output on the top/right zero-padded input, cropped."""
    left, right = textured_pair(100, 150, shift=6)
    matcher = StereoMatcher(network=random_network, max_disparity=128, precision="fp32")
    results = list(matcher.stages(left, right))
    assert [result.stage for result in results] == [1, 2, 3]

    def padded(image):
        normalised = (image.astype(np.float32) / 255.0 - np.float32(IMAGENET.mean)) / np.float32(IMAGENET.std)
        canvas = np.zeros((128, 192, 3), dtype=np.float32)
        canvas[28:, :150] = normalised  # image rows start 28 rows down; columns from 0
        return torch.from_numpy(canvas.transpose(2, 0, 1).copy())[None]

    direct = list(random_network.stages(padded(left), padded(right), max_disparity=128))
    for result, output in zip(results, direct):
        assert result.disparity.shape == result.entropy.shape == (100, 150)
        np.testing.assert_allclose(result.disparity, output.disparity[0, 28:, :150].numpy(), atol=1e-4)
        np.testing.assert_allclose(result.entropy, output.entropy[0, 28:, :150].numpy(), atol=1e-5)
        assert result.max_disparity == 128 and result.compute_time_s <= result.latency_s


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_scale_returns_input_resolution_and_pixel_units(random_network, scale):
    """At scale 0.5 the result is the half-size image's result, upsampled and doubled; at scale 2
    (upsampled input, for sub-pixel precision) the double-size image's, shrunk and halved."""
    left, right = textured_pair(256, 320, shift=10, seed=4)
    scaled = StereoMatcher(network=random_network, max_disparity=256, scale=scale, precision="fp32")
    results = list(scaled.stages(left, right))
    size = (round(320 * scale), round(256 * scale))
    resized_left, resized_right = (
        np.clip(cv2.resize(image.astype(np.float32), size, interpolation=cv2.INTER_CUBIC).round(), 0, 255)
        .astype(np.uint8)
        for image in (left, right)
    )
    full = StereoMatcher(network=random_network, max_disparity=round(256 * scale), precision="fp32")
    for result, other in zip(results, full.stages(resized_left, resized_right)):
        assert result.disparity.shape == (256, 320)
        assert result.max_disparity == 256 and result.bin_spacing == pytest.approx(other.bin_spacing / scale)
        expected = cv2.resize(other.disparity / scale, (320, 256), interpolation=cv2.INTER_LINEAR)
        # Only rounding the resized image to uint8 separates the two paths.
        assert np.median(np.abs(result.disparity - expected)) < 0.5


def test_mono_and_bgr_inputs_match_rgb(random_network):
    left, right = textured_pair(128, 128, shift=4, seed=2)
    matcher = StereoMatcher(network=random_network, max_disparity=128, precision="fp32")

    def first(*args, **kwargs):
        return next(matcher.stages(*args, **kwargs)).disparity

    gray_left, gray_right = left[:, :, 0], right[:, :, 0]
    np.testing.assert_array_equal(
        first(gray_left, gray_right), first(np.dstack([gray_left] * 3), np.dstack([gray_right] * 3))
    )
    np.testing.assert_array_equal(first(gray_left[:, :, None], gray_right[:, :, None]), first(gray_left, gray_right))
    np.testing.assert_array_equal(
        first(left[:, :, ::-1].copy(), right[:, :, ::-1].copy(), channel_order="bgr"), first(left, right)
    )


def test_confidence_threshold_marks_exactly_the_uncertain_pixels(random_network):
    left, right = textured_pair(128, 192, shift=5, seed=5)
    plain = next(StereoMatcher(network=random_network, max_disparity=128, precision="fp32").stages(left, right))
    # Confidence is normalised by the stage's bin count: stage 1 at 128 px has 128 / 32 = 4 bins.
    assert plain.num_bins == 4
    np.testing.assert_allclose(plain.confidence, np.clip(1 - plain.entropy / np.log(4), 0, 1), atol=1e-6)
    threshold = float(np.median(plain.confidence))
    cleaned = next(
        StereoMatcher(network=random_network, max_disparity=128, confidence_threshold=threshold,
                      precision="fp32").stages(left, right)
    )
    rejected = np.isinf(cleaned.disparity)
    np.testing.assert_array_equal(rejected, plain.confidence < threshold)
    np.testing.assert_array_equal(cleaned.disparity[~rejected], plain.disparity[~rejected])


def test_max_stage_stops_early(random_network):
    left, right = textured_pair(128, 128, shift=3)
    matcher = StereoMatcher(network=random_network, max_disparity=128)  # precision: any (the stages are compared)
    assert [result.stage for result in matcher.stages(left, right, max_stage=2)] == [1, 2]


@pytest.mark.parametrize(
    ("left", "right", "message"),
    [
        (np.zeros((64, 64, 3), np.uint8), np.zeros((64, 65, 3), np.uint8), "differ in size"),
        (np.zeros((64, 64, 3), np.float32), np.zeros((64, 64, 3), np.float32), "uint8"),
        (np.zeros((64, 64, 4), np.uint8), np.zeros((64, 64, 4), np.uint8), "shape"),
        (np.zeros((0, 64), np.uint8), np.zeros((0, 64), np.uint8), "empty"),
        ([[0]], [[0]], "uint8 numpy array"),
    ],
)
def test_bad_images_are_rejected(random_network, left, right, message):
    matcher = StereoMatcher(network=random_network)  # precision: any (an error path)
    with pytest.raises(ValueError, match=message):
        next(matcher.stages(left, right))


def test_bad_settings_are_rejected(random_network):
    image = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match=r"scale must be in \(0, 2\], got 2.5"):
        StereoMatcher(network=random_network, scale=2.5)
    for threshold in (-0.1, 1.5):
        with pytest.raises(ValueError, match="confidence_threshold"):
            StereoMatcher(network=random_network, confidence_threshold=threshold)
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        StereoMatcher(network=random_network, precision="fp16")
    with pytest.raises(ValueError, match="precision must be one of"):
        StereoMatcher(network=random_network, precision="int8")
    with pytest.raises(ValueError, match="device"):
        StereoMatcher(network=random_network, device="tpu")
    with pytest.raises(ValueError, match="not both"):
        StereoMatcher(network=random_network, weights="x.pt")
    with pytest.raises(ValueError, match="backend must be one of fast, eager, onnxruntime, openvino, tensorrt, auto, got 'onnx'"):
        StereoMatcher(network=random_network, backend="onnx")
    with pytest.raises(ValueError, match="channel_order"):
        next(StereoMatcher(network=random_network).stages(image, image, channel_order="yuv"))
    with pytest.raises(ValueError, match="max_stage"):
        next(StereoMatcher(network=random_network).stages(image, image, max_stage=4))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_a_clear_error(random_network):
    with pytest.raises(ValueError, match="CUDA is not available"):
        StereoMatcher(network=random_network, device="cuda")


def test_loads_weights_from_a_file(reference_dir):
    # precision: any (the metadata is compared)
    matcher = StereoMatcher(weights=reference_dir / "random_official.tar", max_disparity=128)
    assert matcher.metadata["source"] == "published"


# precision: any (warnings and the search are compared)
def test_a_search_range_the_weights_were_not_validated_at_warns_once_with_the_way_out(random_network):
    import warnings

    from hsm_ros.inference.matcher import SearchRangeWarning

    metadata = {"validated_search_ranges": [128, 192, 256]}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        inside = StereoMatcher(network=random_network, metadata=metadata, max_disparity=256)
        halved = StereoMatcher(network=random_network, metadata=metadata, max_disparity=512, scale=0.5)
        unknown = StereoMatcher(network=random_network, max_disparity=1024)  # no metadata: nothing to say
    assert not caught and inside.range_warning is halved.range_warning is unknown.range_warning is None
    with pytest.warns(SearchRangeWarning) as record:
        outside = StereoMatcher(network=random_network, metadata=metadata, max_disparity=384)
    assert len(record) == 1 and outside.range_warning == str(record[0].message)
    assert "384 px" in outside.range_warning and "128, 192, 256" in outside.range_warning
    assert "input_scale 0.5" in outside.range_warning  # the way out: 384 x 0.5 = 192, a scale of the policy's kind
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        quiet = StereoMatcher(network=random_network, metadata=metadata, max_disparity=384, warn=False)
        widened = inside.with_search(max_disparity=384, scale=1.0, confidence_threshold=0.0, warn=False)
    assert not caught, "warn=False still raised a warning"
    assert quiet.range_warning == widened.range_warning == outside.range_warning  # the verdict, for the caller
    assert halved.describe_search() == "searching disparities 0-512 input px (network range 256 px at input_scale 0.5)"


def test_older_checkpoints_are_validated_at_the_range_they_were_trained_at():
    from hsm_ros.inference.checkpoint import validated_search_ranges

    assert validated_search_ranges({"max_disparity": 128, "iterations": 4000}) == (128,)
    assert validated_search_ranges({"search_ranges": [256, 128]}) == (128, 256)
    assert validated_search_ranges({"validated_search_ranges": [512], "search_ranges": [128]}) == (512,)
    assert validated_search_ranges({}) is None


@requires_bf16
@pytest.mark.parametrize("backend", ["fast", "eager"])
def test_bf16_stays_close_to_fp32_and_leaves_the_callers_network_alone(backend):
    network, metadata = load_network(default_weights_path())
    left, right = textured_pair(192, 320, shift=9, seed=3)
    exact, low = (list(StereoMatcher(network=network, metadata=metadata, max_disparity=128, precision=precision,
                                     backend=backend).stages(left, right)) for precision in ("fp32", "bf16"))
    assert all(parameter.dtype == torch.float32 for parameter in network.parameters()), "the caller's network was cast"
    for a, b in zip(exact, low):
        assert b.disparity.dtype == b.entropy.dtype == np.float32  # regression and entropy in float32
        difference = np.abs(a.disparity - b.disparity)
        assert np.mean(difference) < 0.3 and np.percentile(difference, 99) < 2.0, (
            f"stage {a.stage}: mean {np.mean(difference):.3f}, p99 {np.percentile(difference, 99):.3f} px")
        assert 0 < np.mean(difference), "bf16 gave the fp32 result: it did not run in bf16"


def test_the_eager_backend_in_bf16_on_the_cpu_is_named_slow():
    assert "backend 'fast' (the default)" in backend_warning("eager", "bf16", "cpu")
    assert all(backend_warning(backend, precision, device) is None for backend, precision, device in (
        ("fast", "bf16", "cpu"), ("eager", "fp32", "cpu"), ("eager", "bf16", "cuda"), ("eager", "fp16", "cuda")))


@requires_bf16
def test_an_eager_bf16_matcher_warns_at_construction(random_network):
    with pytest.warns(SlowBackendWarning, match="over a hundred times slower"):
        matcher = StereoMatcher(network=random_network, precision="bf16", backend="eager")
    assert matcher.backend_warning is not None


def test_the_range_tip_names_a_scale_the_scale_policy_has():
    """Bug caught: ``input_scale 0.512 for max_disparity 1000`` (largest / range, unrounded)."""
    from hsm_ros.inference.matcher import search_range_warning

    warning = search_range_warning((128, 256, 512), max_disparity=1000, scale=1.0)
    assert warning is not None and warning.endswith("(e.g. input_scale 0.5 for max_disparity 1000).")
    assert search_range_warning((128, 256, 512), max_disparity=3000, scale=1.0).endswith(
        "(e.g. input_scale 0.125 for max_disparity 3000).")


def test_an_exported_backend_without_stages_is_refused_in_words_not_a_python_none():
    with pytest.raises(ValueError) as refused:
        StereoMatcher(backend="onnxruntime")
    assert str(refused.value) == ("backend onnxruntime runs exported stages: give the hsm_export directory "
                                  "(--exported DIR, -p exported:=DIR)")
