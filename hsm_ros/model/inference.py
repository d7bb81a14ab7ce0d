"""Inference-time rewrites of a trained HSMNet: same function, less work per frame.

``optimise_for_inference`` returns an eval-mode copy of a network with

* **batch norm folded** into the preceding convolution (``w' = w * g / s``, ``b' = beta - mu * g / s``),
  so each conv unit is one convolution with a bias instead of a convolution and a normalisation
  pass over the whole volume;
* **oneDNN for every 3D convolution** on the CPU. PyTorch's dispatcher picks the oneDNN kernel
  for a batch-1 convolution only when ``N * C * D * H`` of the input exceeds 20480 (a rule meant
  for 2D inputs); the 1/8 decoder's strided 8-bin volume and the coarse volumes fall below it and
  land on ``slow_conv3d``, an im2col reference kernel. The rewrite calls oneDNN directly;
* **channels-last memory layout** (NHWC in the encoder, NDHWC in the decoders): oneDNN's native
  layout, so no reorder around each convolution, and max pooling and trilinear upsampling run
  their vectorised channels-last kernels.

Each rewrite can be switched off, so that the benchmark measures what each one buys.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .layers import Conv2dBN, Conv3dBN, DisparityStridedProjection
from .network import HSMNet

#: torch dtype of each resolved precision (:data:`hsm_ros.inference.precision.PRECISIONS`).
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


@dataclass(frozen=True)
class InferenceOptions:
    """Which rewrites ``optimise_for_inference`` applies (all on by default)."""

    fold_batch_norm: bool = True
    onednn_conv3d: bool = True
    channels_last: bool = True

    @classmethod
    def for_device(cls, device: torch.device | str) -> InferenceOptions:
        """All rewrites on the CPU; on CUDA only the folding (the other two are CPU levers;
        docs/performance.md, "The network alone", measures each)."""
        return cls() if torch.device(device).type == "cpu" else cls(onednn_conv3d=False, channels_last=False)


def _triple(values: tuple[int, ...]) -> tuple[int, int, int]:
    """A 3D convolution's per-axis setting (``nn.Conv3d`` stores it as a 3-tuple)."""
    depth, height, width = values
    return depth, height, width


class OneDnnConv3d(nn.Conv3d):
    """``nn.Conv3d`` that always runs oneDNN for float32 and bfloat16 CPU tensors (any batch or
    volume size; bfloat16 where the weights are bfloat16 too).

    Same parameters, shapes and results (within rounding) as ``nn.Conv3d``; other devices and
    dtypes take the ordinary path.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.device.type != "cpu" or x.dtype not in (torch.float32, torch.bfloat16) or x.dtype != self.weight.dtype
                or self.padding_mode != "zeros" or isinstance(self.padding, str)):
            return super().forward(x)
        if not (x.is_contiguous() or x.is_contiguous(memory_format=torch.channels_last_3d)):
            x = x.contiguous()
        return torch.mkldnn_convolution(
            x, self.weight, self.bias, self.padding, self.stride, self.dilation, self.groups
        )

    @classmethod
    def from_conv(cls, conv: nn.Conv3d) -> OneDnnConv3d:
        padding = conv.padding if isinstance(conv.padding, str) else _triple(conv.padding)
        replacement = cls(
            conv.in_channels, conv.out_channels, _triple(conv.kernel_size), stride=_triple(conv.stride),
            padding=padding, dilation=_triple(conv.dilation), groups=conv.groups, bias=conv.bias is not None, padding_mode=conv.padding_mode,
            device=conv.weight.device, dtype=conv.weight.dtype,
        )
        replacement.load_state_dict(conv.state_dict())
        return replacement


def optimise_for_inference(network: HSMNet, options: InferenceOptions = InferenceOptions()) -> HSMNet:
    """An eval-mode copy of ``network`` with the rewrites in ``options``; ``network`` is untouched.

    The copy is for ``HSMNet.stages`` only: after folding, its batch-norm layers are gone, so
    it can neither be trained nor saved as a checkpoint of the published layout.
    """
    optimised = copy.deepcopy(network).eval()
    if options.fold_batch_norm:
        for unit in optimised.modules():
            if (isinstance(unit, (Conv2dBN, Conv3dBN, DisparityStridedProjection))
                    and not isinstance(unit.bn, nn.Identity)):
                # Folded in float64 and rounded once: folding in float32 alone moved a few
                # stage-2 pixels by 1e-3 px (measured against a float64 run).
                dtype = unit.conv.weight.dtype
                unit.conv = fuse_conv_bn_eval(unit.conv.double(), unit.bn.double()).to(dtype)
                unit.bn = nn.Identity()
    if options.onednn_conv3d:
        for parent in list(optimised.modules()):
            for name, child in parent.named_children():
                if type(child) is nn.Conv3d:
                    setattr(parent, name, OneDnnConv3d.from_conv(child))
    if options.channels_last:
        optimised.use_channels_last()
    return optimised
