"""Each stage of :class:`~hsm_ros.model.HSMNet` as a function of tensors alone, so that it exports
as one graph: stage 1 takes the two images, later stages take what the stage before hands on (the
encoder's state and the level's features), and every stage returns its answer and what the next
stage needs. Run one after another they compute exactly :meth:`HSMNet.stages`."""

from __future__ import annotations

import torch
from torch import nn

from ..inference.exported_layout import stage_inputs
from ..model import HSMNet
from ..model.encoder import EncoderState
from ..model.layout import STAGE_SCALES, STAGES
from ..model.network import LevelState


class StageGraph(nn.Module):
    """Stage ``stage`` (1, 2, 3) of ``network`` at ``max_disparity`` (network pixels, a
    multiple of 64) as ``forward(*inputs) -> outputs`` in the orders of :func:`stage_inputs`
    and :func:`stage_outputs`. Stage 1 runs the encoder's backbone and levels 0 and 1."""

    def __init__(self, network: HSMNet, *, stage: int, max_disparity: int) -> None:
        super().__init__()
        if stage not in STAGES[1:]:
            raise ValueError(f"stage must be one of {list(STAGES[1:])}, got {stage}")
        self.network = network
        self.stage = stage
        self.max_disparity = max_disparity

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        network, stage, max_disparity = self.network, self.stage, self.max_disparity
        if len(inputs) != len(stage_inputs(stage)):
            raise ValueError(f"stage {stage} takes {', '.join(stage_inputs(stage))}, got {len(inputs)} tensors")
        if stage == STAGES[1]:
            state = network.first_level(inputs[0], inputs[1], max_disparity=max_disparity)
        else:
            path, *skips, features = inputs
            state = LevelState(encoder=EncoderState(path=path, skips=tuple(skips)), features=features)
        state = network.next_level(stage, state, max_disparity=max_disparity)
        scale = STAGE_SCALES[stage]
        size = (state.features.shape[-2] * scale, state.features.shape[-1] * scale)
        disparity, entropy = network.answer(stage, state.features, size=size, max_disparity=max_disparity)
        if stage == STAGES[-1]:
            return disparity, entropy
        return disparity, entropy, state.encoder.path, *state.encoder.skips, state.features
