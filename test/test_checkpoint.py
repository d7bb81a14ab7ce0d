"""Checkpoint loading: published layout, own format, and every way a file can be wrong."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from hsm_ros.inference.checkpoint import (
    FORMAT,
    IMAGENET,
    CheckpointError,
    Weights,
    load_checkpoint,
    load_network,
    published_to_own_key,
    save_checkpoint,
)
from hsm_ros.model import HSMNet


def test_mapping_covers_published_layout_exactly(reference_dir):
    layout = json.loads((reference_dir / "official_layout.json").read_text())
    own = HSMNet().state_dict()
    mapped = {published_to_own_key(key): shape for key, shape, _ in layout}
    assert None not in mapped, "a published key has no mapping"
    assert len(mapped) == len(layout) == len(own), "the mapping is not one to one"
    assert {key: list(tensor.shape) for key, tensor in own.items()} == mapped


def test_published_checkpoint_loads_every_tensor(reference_dir):
    published = torch.load(reference_dir / "random_official.tar", weights_only=True)["state_dict"]
    network, metadata = load_network(reference_dir / "random_official.tar")
    own = network.state_dict()
    for key, tensor in published.items():
        assert torch.equal(own[published_to_own_key(key)], tensor), key
    assert metadata == {"source": "published", "epoch": 0}
    assert not network.training


def test_own_format_round_trip(tmp_path, random_network):
    path = tmp_path / "sub" / "weights.pt"
    metadata = {"data": "synthetic", "iterations": 12, "metrics": {"bad_2": 0.5}}
    save_checkpoint(path, random_network, metadata=metadata)
    network, loaded_metadata = load_network(path)
    assert loaded_metadata == metadata
    for key, tensor in random_network.state_dict().items():
        assert torch.equal(network.state_dict()[key], tensor), key
    assert [p.name for p in path.parent.iterdir()] == ["weights.pt"], "temporary file left behind"


def test_regression_buffers_are_ignored(tmp_path, reference_dir):
    content = torch.load(reference_dir / "random_official.tar", weights_only=True)
    content["state_dict"]["module.disp_reg8.disp"] = torch.arange(8.0).reshape(1, 8, 1, 1)
    torch.save(content, tmp_path / "with_buffers.tar")
    load_network(tmp_path / "with_buffers.tar")


def _published(reference_dir: Path) -> dict:
    return torch.load(reference_dir / "random_official.tar", weights_only=True)


def _error(path: Path) -> str:
    with pytest.raises(CheckpointError) as caught:
        load_network(path)
    message = str(caught.value)
    assert str(path) in message, f"error does not name the file: {message}"
    return message


def test_missing_file(tmp_path):
    assert "no such checkpoint file" in _error(tmp_path / "absent.pt")


def test_truncated_file(tmp_path, reference_dir):
    data = (reference_dir / "random_official.tar").read_bytes()
    (tmp_path / "truncated.tar").write_bytes(data[: len(data) // 2])
    assert "not a readable checkpoint" in _error(tmp_path / "truncated.tar")


def test_text_file(tmp_path):
    (tmp_path / "notes.pt").write_text("not a checkpoint\n")
    assert "not a readable checkpoint" in _error(tmp_path / "notes.pt")


class _Payload:
    pass


def test_arbitrary_pickle_is_refused(tmp_path):
    torch.save({"state_dict": {}, "payload": _Payload()}, tmp_path / "pickle.pt")
    assert "not a readable checkpoint" in _error(tmp_path / "pickle.pt")


def test_foreign_dict(tmp_path):
    torch.save({"model": {"weight": torch.zeros(1)}}, tmp_path / "foreign.pt")
    assert "no 'state_dict'" in _error(tmp_path / "foreign.pt")


def test_missing_key_is_named(tmp_path, reference_dir):
    content = _published(reference_dir)
    del content["state_dict"]["module.decoder3.classify.2.0.bias"]
    torch.save(content, tmp_path / "missing.tar")
    assert "missing key 'decoders.3.cost_head.output.bias'" in _error(tmp_path / "missing.tar")


def test_extra_published_key_is_named(tmp_path, reference_dir):
    content = _published(reference_dir)
    content["state_dict"]["module.refinement.conv.weight"] = torch.zeros(3)
    torch.save(content, tmp_path / "extra.tar")
    assert "unexpected key 'module.refinement.conv.weight'" in _error(tmp_path / "extra.tar")


def test_shape_mismatch_is_named(tmp_path, reference_dir):
    content = _published(reference_dir)
    content["state_dict"]["module.feature_extraction.proj6.cbr_unit.0.weight"] = torch.zeros(16, 128, 1, 1)
    torch.save(content, tmp_path / "shape.tar")
    message = _error(tmp_path / "shape.tar")
    assert "encoder.projections.0.conv.weight" in message and "(16, 128, 1, 1)" in message


def test_own_format_extra_key_and_version(tmp_path, random_network):
    save_checkpoint(tmp_path / "own.pt", random_network, metadata={})
    content = torch.load(tmp_path / "own.pt", weights_only=True)
    content["state_dict"]["decoders.9.weight"] = torch.zeros(1)
    torch.save(content, tmp_path / "extra.pt")
    assert "unexpected key 'decoders.9.weight'" in _error(tmp_path / "extra.pt")
    content = torch.load(tmp_path / "own.pt", weights_only=True)
    content["version"] = 99
    torch.save(content, tmp_path / "future.pt")
    assert "version 99" in _error(tmp_path / "future.pt")
    assert content["format"] == FORMAT


def test_non_tensor_entry(tmp_path, random_network):
    save_checkpoint(tmp_path / "own.pt", random_network, metadata={})
    content = torch.load(tmp_path / "own.pt", weights_only=True)
    content["state_dict"]["encoder.stem.0.conv.weight"] = [1.0, 2.0]
    torch.save(content, tmp_path / "list.pt")
    assert "not a tensor" in _error(tmp_path / "list.pt")


def test_load_checkpoint_returns_own_names(reference_dir):
    state_dict, _ = load_checkpoint(reference_dir / "random_official.tar")
    assert all(key.startswith(("encoder.", "decoders.")) for key in state_dict)


def test_the_mapping_keeps_the_published_order_of_layers(reference_dir):
    """A swap of two same-shaped layers (two residual blocks, two decoders, conv1 and conv2) loads
    without a complaint; it shows as a layer out of order. The published network registers its
    layers in our order but for five places, listed here with why."""
    layout = json.loads((reference_dir / "official_layout.json").read_text())
    rank = {key: index for index, key in enumerate(HSMNet().state_dict())}
    mapped = [published_to_own_key(key) for key, _, _ in layout]
    out_of_order = [(before, after) for before, after in zip(mapped, mapped[1:]) if rank[after] < rank[before]]
    assert out_of_order == [
        # The published encoder interleaves upconv6, iconv5, upconv5, iconv4, ...; ours lists all
        # up_convs, then all fuse_convs.
        ("encoder.fuse_convs.0.bn.num_batches_tracked", "encoder.up_convs.1.conv.conv.weight"),
        ("encoder.fuse_convs.1.bn.num_batches_tracked", "encoder.up_convs.2.conv.conv.weight"),
        # Its 1/64 and 1/32 decoders register their upsampling before their pyramid pooling.
        ("decoders.0.upsampler.conv.bn.num_batches_tracked", "decoders.0.pyramid_pooling.branches.0.conv.weight"),
        ("decoders.1.upsampler.conv.bn.num_batches_tracked", "decoders.1.pyramid_pooling.branches.0.conv.weight"),
        # Its strided 1/8 block registers the shortcut (downsample) first.
        ("decoders.3.blocks.0.shortcut.bn.num_batches_tracked", "decoders.3.blocks.0.conv1.conv.weight"),
    ]


def test_weights_carry_their_file_ranges_table_and_normalisation(tmp_path, random_network):
    from hsm_ros.anytime.calibration import AccuracyTable, file_sha256, table_path

    path = tmp_path / "rig.pt"
    save_checkpoint(path, random_network, metadata={"validated_search_ranges": [256, 128]})
    weights = Weights.load(path)
    assert weights.path == path and weights.validated_ranges == (128, 256) and weights.normalisation is IMAGENET
    assert weights.table_path == table_path(path) and weights.accuracy_table is None
    network = weights.network()
    assert not network.training
    for key, tensor in random_network.state_dict().items():
        assert torch.equal(network.state_dict()[key], tensor), key
    table = AccuracyTable(weights_sha256=file_sha256(path), metric="bad4", errors={128: {(1.0, 3): 5.0}})
    table.save(table_path(path))
    assert Weights.load(path).accuracy_table == table and weights.sha256 == table.weights_sha256


def test_weights_in_memory_have_no_file_and_random_ones_repeat_without_touching_the_generator(random_network):
    assert Weights.of_network(random_network).path is None
    assert Weights.of_network(random_network).accuracy_table is None
    state = torch.random.get_rng_state()
    first, second = Weights.random(seed=3), Weights.random(seed=3)
    assert torch.equal(state, torch.random.get_rng_state()), "Weights.random moved the global generator"
    assert all(torch.equal(first.state_dict[key], second.state_dict[key]) for key in first.state_dict)
    assert first.validated_ranges is None


def test_weights_load_refuses_a_file_that_is_not_a_checkpoint(tmp_path):
    (tmp_path / "notes.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="notes.pt"):
        Weights.load(tmp_path / "notes.pt")
