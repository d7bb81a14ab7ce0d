"""The fast inference path and the published-way baseline compute the same network as eager."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from hsm_ros.bench.model import PublishedStyleHSMNet, benchmark_inputs, build_backend
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, load_network
from hsm_ros.model import InferenceOptions, OneDnnConv3d, optimise_for_inference
from hsm_ros.model.volume import difference_volume

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def trained_network():
    network, _ = load_network(DEFAULT_WEIGHTS)
    return network.eval()


@pytest.fixture(scope="module")
def real_inputs():
    """The Middlebury motorcycle pair at 256x192: real image structure for the trained weights."""
    return benchmark_inputs(256, 192, device=CPU)


def _disparities(network, left, right):
    return [output.disparity for output in network.stages(left, right, max_disparity=128)]


@pytest.fixture(scope="module")
def eager_disparities(trained_network, real_inputs):
    return _disparities(trained_network, *real_inputs)


@pytest.mark.parametrize(
    "options",
    [InferenceOptions(), InferenceOptions(onednn_conv3d=False, channels_last=False),
     InferenceOptions(fold_batch_norm=False, channels_last=False),
     InferenceOptions(fold_batch_norm=False, onednn_conv3d=False)],
    ids=["all", "fold-only", "onednn-only", "channels-last-only"],
)
def test_fast_path_matches_eager_on_real_inputs(trained_network, real_inputs, eager_disparities, options):
    fast = _disparities(optimise_for_inference(trained_network, options), *real_inputs)
    for stage, (ours, eager) in enumerate(zip(fast, eager_disparities), start=1):
        difference = (ours - eager).abs()
        # float32 rounding moves a handful of pixels past 1e-3 px (eager itself moves by 7e-4 px
        # between two PyTorch kernels); a wrong rewrite moves whole regions by pixels.
        assert float(difference.max()) < 5e-3, f"stage {stage}: max {float(difference.max()):.2e} px"
        assert float((difference > 1e-3).double().mean()) < 1e-3, f"stage {stage}"
        assert float(eager.std()) > 1.0  # the scene has structure, so the comparison means something


def test_published_way_baseline_matches_eager(trained_network, real_inputs, eager_disparities):
    baseline = _disparities(build_backend(trained_network, "baseline"), *real_inputs)
    for ours, eager in zip(baseline, eager_disparities):
        assert float((ours - eager).abs().max()) < 5e-3


def test_loop_built_volume_equals_the_one_op_volume():
    torch.manual_seed(1)
    left, right = torch.randn(2, 4, 6, 20), torch.randn(2, 4, 6, 20)
    looped = PublishedStyleHSMNet().build_volume(left, right, 7)
    torch.testing.assert_close(looped, difference_volume(left, right, 7), rtol=0, atol=0)
    channels_last = difference_volume(left, right, 7, memory_format=torch.channels_last_3d)
    assert channels_last.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(channels_last, looped, rtol=0, atol=0)


@pytest.mark.parametrize("bins", [2, 8, 16])
@pytest.mark.parametrize("stride", [(1, 1, 1), (2, 1, 1)])
def test_onednn_conv3d_equals_conv3d(bins, stride):
    torch.manual_seed(2)
    conv = nn.Conv3d(8, 6, 3, stride=stride, padding=1, bias=True)
    x = torch.randn(1, 8, bins, 12, 20)
    with torch.no_grad():
        expected = conv(x)
        torch.testing.assert_close(OneDnnConv3d.from_conv(conv)(x), expected, rtol=1e-4, atol=1e-5)
        layout = x.contiguous(memory_format=torch.channels_last_3d)
        torch.testing.assert_close(OneDnnConv3d.from_conv(conv)(layout), expected, rtol=1e-4, atol=1e-5)


def test_optimising_leaves_the_original_untouched(trained_network):
    before = {key: value.clone() for key, value in trained_network.state_dict().items()}
    optimised = optimise_for_inference(trained_network)
    after = trained_network.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[key], after[key]) for key in before)
    assert not any(isinstance(module, nn.modules.batchnorm._BatchNorm) for module in optimised.modules())
    assert any(isinstance(module, nn.modules.batchnorm._BatchNorm) for module in trained_network.modules())
    assert sum(isinstance(module, OneDnnConv3d) for module in optimised.modules()) > 50
    assert not trained_network.channels_last and optimised.channels_last


def test_cuda_options_keep_only_the_folding():
    assert InferenceOptions.for_device("cpu") == InferenceOptions()
    assert InferenceOptions.for_device("cuda:0") == InferenceOptions(onednn_conv3d=False, channels_last=False)


@pytest.mark.parametrize("backend", ["baseline", "eager", "fast"])
def test_every_backend_stops_after_the_stage_asked_for(trained_network, real_inputs, backend):
    network = build_backend(trained_network, backend)
    calls = []
    for level, decoder in enumerate(network.decoders):
        aggregate = decoder.aggregate

        def counted(volume, _aggregate=aggregate, _level=level):
            calls.append(_level)
            return _aggregate(volume)

        decoder.aggregate = counted
    stages = network.stages(*real_inputs, max_disparity=128)
    assert next(stages).stage == 1 and calls == [0, 1]
    stages.close()
    assert calls == [0, 1]
    assert [output.stage for output in network.stages(*real_inputs, max_disparity=128, last_stage=2)] == [1, 2]
    assert calls == [0, 1, 0, 1, 2]


def test_ablations_switch_off_one_rewrite_each(trained_network):
    from hsm_ros.bench.model import ABLATIONS

    assert ABLATIONS == ("fast-no-fold-batch-norm", "fast-no-onednn-conv3d", "fast-no-channels-last")
    no_fold, no_onednn, no_channels_last = (build_backend(trained_network, name) for name in ABLATIONS)
    assert any(isinstance(module, nn.BatchNorm3d) for module in no_fold.modules())
    assert not any(isinstance(module, OneDnnConv3d) for module in no_onednn.modules())
    assert no_onednn.channels_last and not no_channels_last.channels_last


def test_unknown_backend_is_refused(trained_network):
    with pytest.raises(ValueError, match="unknown backend 'onnx'"):
        build_backend(trained_network, "onnx")
