"""The network's blocks and its one-pass, stop-any-time stage iterator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hsm_ros.model import STAGE_SCALES, HSMNet
from hsm_ros.model.layers import pyramid_pool_sizes
from hsm_ros.model.volume import difference_volume


def _inputs(batch: int = 1, height: int = 128, width: int = 128, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 3, height, width, generator=generator) for _ in range(2))


def test_difference_volume_matches_definition():
    generator = torch.Generator().manual_seed(1)
    left, right = torch.randn(2, 4, 3, 7, generator=generator), torch.randn(2, 4, 3, 7, generator=generator)
    for num_bins in (1, 3, 7, 9):  # 9 > width: the extra bins are all zero
        volume = difference_volume(left, right, num_bins)
        assert volume.shape == (2, 4, num_bins, 3, 7)
        expected = torch.zeros_like(volume)
        for disparity in range(num_bins):  # the definition, as a loop, for the test only
            if disparity < 7:
                expected[:, :, disparity, :, disparity:] = (left[..., disparity:] - right[..., : 7 - disparity]).abs()
        assert torch.equal(volume, expected)


def test_difference_volume_rejects_bad_input():
    with pytest.raises(ValueError, match="differ in shape"):
        difference_volume(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 5), 2)
    with pytest.raises(ValueError, match="num_bins"):
        difference_volume(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 4), 0)


@pytest.mark.parametrize("extent", range(2, 40))
def test_pyramid_pool_sizes_match_linspace(extent):
    assert pyramid_pool_sizes(extent) == list(np.linspace(1, extent // 2, 4, dtype=int))


def test_pyramid_pool_sizes_reject_tiny_input():
    with pytest.raises(ValueError, match="at least 2"):
        pyramid_pool_sizes(1)


def _count_decoder_work(network: HSMNet) -> dict[str, list[int]]:
    """Record which decoder levels run aggregate / cost / upsample, by wrapping the real methods."""
    calls: dict[str, list[int]] = {"aggregate": [], "cost": [], "upsample": []}
    for level, decoder in enumerate(network.decoders):
        for name in calls:
            method = getattr(decoder, name)

            def counted(*args, _method=method, _name=name, _level=level):
                calls[_name].append(_level)
                return _method(*args)

            setattr(decoder, name, counted)
    return calls


def test_stopping_after_a_stage_computes_nothing_later(random_network):
    calls = _count_decoder_work(random_network)
    left, right = _inputs()
    stages = random_network.stages(left, right, max_disparity=128)
    first = next(stages)
    assert first.stage == 1 and first.scale == STAGE_SCALES[1] == 32
    assert calls == {"aggregate": [0, 1], "cost": [1], "upsample": [0]}
    stages.close()
    assert calls == {"aggregate": [0, 1], "cost": [1], "upsample": [0]}


def test_full_pass_runs_each_decoder_once(random_network):
    calls = _count_decoder_work(random_network)
    left, right = _inputs()
    outputs = list(random_network.stages(left, right, max_disparity=128, first_stage=0))
    assert [output.stage for output in outputs] == [0, 1, 2, 3]
    assert [output.scale for output in outputs] == [64, 32, 16, 8]
    assert [output.bin_spacing for output in outputs] == [16.0, 32.0, 16.0, 16.0]
    assert calls == {"aggregate": [0, 1, 2, 3], "cost": [0, 1, 2, 3], "upsample": [0, 1, 2]}
    for output in outputs:
        assert output.disparity.shape == output.entropy.shape == (1, 128, 128)
        assert output.compute_time_s > 0
        assert torch.all(output.disparity >= 0) and torch.all(output.disparity <= 128)
        assert torch.all(output.entropy >= 0)


def test_last_stage_limits_the_pass(random_network):
    calls = _count_decoder_work(random_network)
    left, right = _inputs()
    outputs = list(random_network.stages(left, right, max_disparity=128, last_stage=2))
    assert [output.stage for output in outputs] == [1, 2]
    assert calls["aggregate"] == [0, 1, 2] and calls["upsample"] == [0, 1]


def test_batch_items_are_independent(random_network):
    left, right = _inputs(batch=2, seed=3)
    batched = list(random_network.stages(left, right, max_disparity=128))
    single = list(random_network.stages(left[1:], right[1:], max_disparity=128))
    for together, alone in zip(batched, single):
        torch.testing.assert_close(together.disparity[1:], alone.disparity, atol=1e-3, rtol=0)


@pytest.mark.parametrize(
    ("height", "width", "max_disparity", "message"),
    [(120, 128, 128, "height"), (128, 64, 128, "width"), (128, 128, 96, "max_disparity"), (128, 128, 64, "max_disparity")],
)
def test_bad_sizes_are_rejected(random_network, height, width, max_disparity, message):
    left, right = _inputs(height=height, width=width)
    with pytest.raises(ValueError, match=message):
        next(random_network.stages(left, right, max_disparity=max_disparity))


def test_stage_arguments_are_checked(random_network):
    left, right = _inputs()
    with pytest.raises(ValueError, match="first_stage"):
        next(random_network.stages(left, right, max_disparity=128, first_stage=2, last_stage=1))
    with pytest.raises(ValueError, match="differ in shape"):
        next(random_network.stages(left, right[..., :64], max_disparity=128))
    random_network.train()
    with pytest.raises(RuntimeError, match="eval"):
        next(random_network.stages(left, right, max_disparity=128))


def test_training_forward_gives_four_scales_and_gradients(random_network):
    random_network.train()
    left, right = _inputs(batch=2)
    predictions = random_network(left, right, max_disparity=128)
    assert [prediction.shape for prediction in predictions] == [(2, 128, 128)] * 4
    sum(prediction.mean() for prediction in predictions).backward()
    assert all(parameter.grad is not None for parameter in random_network.parameters())


def test_encoder_computes_finer_descriptors_only_when_asked(random_network):
    fused = []
    for index, fuse_conv in enumerate(random_network.encoder.fuse_convs):
        fuse_conv.register_forward_hook(lambda module, inputs, output, _index=index: fused.append(_index))
    left, right = _inputs()
    stages = random_network.stages(left, right, max_disparity=128)
    next(stages)
    assert fused == [0], "stage 1 needs only the 1/64 and 1/32 descriptors"
    next(stages)
    assert fused == [0, 1]
    stages.close()
    whole = random_network.encoder(torch.cat((left, right)))
    assert [descriptor.shape[-1] for descriptor in whole] == [2, 4, 8, 16] and fused == [0, 1, 0, 1, 2]
