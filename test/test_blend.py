"""Weights between two checkpoints (WiSE-FT): the blend's arithmetic and the file it writes."""

from __future__ import annotations

import pytest
import torch

from hsm_ros.inference.checkpoint import load_checkpoint, save_checkpoint
from hsm_ros.model import HSMNet
from hsm_ros.training.blend import blend_checkpoints, blend_state, soup_checkpoints


def _state(value: float) -> dict[str, torch.Tensor]:
    return {"weight": torch.full((2, 3), value), "norm.num_batches_tracked": torch.tensor(int(value))}


def test_a_blend_is_the_start_at_0_the_tuned_at_1_and_between_them_on_the_line():
    """Bug caught: the shares swapped (``lerp(tuned, start, share)``): share 0.25 gives 3.0, not 1.0."""
    start, tuned = _state(0.0), _state(4.0)
    assert torch.equal(blend_state(start, tuned, share=0.0)["weight"], start["weight"])
    assert torch.equal(blend_state(start, tuned, share=1.0)["weight"], tuned["weight"])
    quarter = blend_state(start, tuned, share=0.25)
    torch.testing.assert_close(quarter["weight"], torch.full((2, 3), 1.0))
    assert quarter["norm.num_batches_tracked"].dtype == torch.int64
    assert int(quarter["norm.num_batches_tracked"]) == 4  # counts are not averaged


@pytest.mark.parametrize("tuned, share, named", [
    ({"weight": torch.zeros(2, 3)}, 0.5, "norm.num_batches_tracked"),
    ({"weight": torch.zeros(3, 2), "norm.num_batches_tracked": torch.tensor(0)}, 0.5, "(2, 3)"),
    (_state(1.0), 1.5, "1.5"),
])
def test_checkpoints_that_do_not_match_or_a_share_outside_0_to_1_are_refused(tuned, share, named):
    with pytest.raises(ValueError, match=named.replace("(", r"\(").replace(")", r"\)")):
        blend_state(_state(0.0), tuned, share=share)


def test_the_blended_checkpoint_holds_the_mean_weights_and_names_both_files(tmp_path):
    """Bug caught: the network written before the blended state is loaded into it (the tuned
    weights shipped under a blend's name)."""
    torch.manual_seed(0)
    first, second = HSMNet(), HSMNet()
    save_checkpoint(tmp_path / "start.pt", first, metadata={"iterations": 1})
    save_checkpoint(tmp_path / "tuned.pt", second, metadata={"iterations": 2})
    blend_checkpoints(tmp_path / "start.pt", tmp_path / "tuned.pt", share=0.5, out=tmp_path / "blend.pt")
    state, metadata = load_checkpoint(tmp_path / "blend.pt")
    name = next(key for key, value in state.items() if value.dim() == 4)  # a convolution's weights
    expected = (first.state_dict()[name] + second.state_dict()[name]) / 2
    torch.testing.assert_close(state[name], expected)
    assert metadata["iterations"] == 2 and metadata["blend"]["share"] == 0.5
    assert metadata["blend"]["start"].endswith("start.pt") and len(metadata["blend"]["tuned_sha256"]) == 64


def test_a_soup_is_the_plain_mean_of_its_checkpoints(tmp_path):
    """Bug caught: the running mean weighed towards the last checkpoint (share ``1 / count``
    instead of ``(count - 1) / count``): three nets would not average to their mean."""
    torch.manual_seed(1)
    networks = [HSMNet() for _ in range(3)]
    paths = []
    for index, network in enumerate(networks):
        paths.append(tmp_path / f"step_{index}.pt")
        save_checkpoint(paths[-1], network, metadata={"iterations": index})
    soup_checkpoints(paths, out=tmp_path / "soup.pt")
    state, metadata = load_checkpoint(tmp_path / "soup.pt")
    name = next(key for key, value in state.items() if value.dim() == 4)
    expected = sum(network.state_dict()[name] for network in networks) / 3
    torch.testing.assert_close(state[name], expected)
    assert metadata["iterations"] == 2 and [entry["path"] for entry in metadata["soup"]] == [str(p) for p in paths]
    with pytest.raises(ValueError, match="at least two"):
        soup_checkpoints(paths[:1], out=tmp_path / "one.pt")
