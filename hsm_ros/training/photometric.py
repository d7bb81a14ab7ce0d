"""Self-supervised stereo losses for unlabeled pairs: photometric reconstruction (Monodepth's
SSIM + L1 with Monodepth2's automask), edge-aware smoothness, and distillation towards a frozen
teacher's confident answers.

Conventions (every function here):

- Images are RGB ``(B, 3, H, W)`` float in **[0, 1]**: the SSIM constants assume that range.
  :func:`to_unit_range` turns the network's normalised inputs back.
- Disparities are pixels at image resolution for the **left** view (``x_left - x_right``, so
  left pixel ``(x, y)`` is seen at ``(x - d, y)`` in the right image), given as ``(B, H, W)``
  (what :class:`~hsm_ros.model.network.HSMNet` returns) or ``(B, 1, H, W)``.
- Per-pixel maps and masks come back as ``(B, 1, H, W)``; losses are 0-dim tensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from ..inference.checkpoint import IMAGENET, Normalisation
from ..model.network import TRAINING_BIN_SPACING, HSMNet
from ..model.regression import distribution_entropy, expected_disparity
from .loss import SCALE_WEIGHTS

#: SSIM's stabilising constants for images in [0, 1]: (0.01 L)^2 and (0.03 L)^2 with L = 1.
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
#: Monodepth's mix: ``SSIM_WEIGHT * (1 - SSIM) / 2 + (1 - SSIM_WEIGHT) * L1``.
SSIM_WEIGHT = 0.85
#: Monodepth2's SSIM window (pixels, square).
SSIM_WINDOW = 3
#: Monodepth2's guard when dividing a disparity map by its mean.
MEAN_EPSILON = 1e-7


def unit_view(image: np.ndarray) -> torch.Tensor:
    """A uint8 RGB view ``(H, W, 3)`` -> ``(1, 3, H, W)`` float in [0, 1] (a copy: read-only
    arrays, as datasets give them, are fine)."""
    return torch.tensor(image).permute(2, 0, 1)[None].float() / 255


def to_unit_range(images: torch.Tensor, normalisation: Normalisation) -> torch.Tensor:
    """Normalised network inputs ``(B, 3, H, W)`` -> RGB in [0, 1] (the inverse of
    :class:`~hsm_ros.inference.checkpoint.Normalisation`; padding outside the image may leave [0, 1])."""
    mean = images.new_tensor(normalisation.mean).view(1, 3, 1, 1)
    std = images.new_tensor(normalisation.std).view(1, 3, 1, 1)
    return images * std + mean


def as_disparity_map(disparity: torch.Tensor) -> torch.Tensor:
    """Float ``(B, H, W)`` or ``(B, 1, H, W)`` -> ``(B, 1, H, W)`` (a view, no copy)."""
    if not disparity.is_floating_point():
        raise ValueError(f"disparity must be a float tensor (pixels), got {disparity.dtype}")
    if disparity.ndim == 3:
        return disparity.unsqueeze(1)
    if disparity.ndim == 4 and disparity.shape[1] == 1:
        return disparity
    raise ValueError(f"disparity must be (B, H, W) or (B, 1, H, W), got {tuple(disparity.shape)}")


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The left view rebuilt from ``right`` ``(B, C, H, W)``: ``warped[..., y, x] = right[..., y, x - d]``.

    Bilinear sampling between pixel centres (``align_corners=True``: column ``x`` is at ``x``).
    A sample left of column 0 or right of column ``W - 1`` takes the border column's value
    (``padding_mode="border"``, so no zeros leak into windowed statistics) and is marked
    invalid. Returns ``(warped (B, C, H, W), inside (B, 1, H, W) bool)``, ``inside`` True where
    ``0 <= x - d <= W - 1``. Differentiable in ``right`` and ``disparity``.
    """
    disparity = as_disparity_map(disparity)
    batch, _, height, width = right.shape
    if disparity.shape != (batch, 1, height, width):
        raise ValueError(f"disparity {tuple(disparity.shape)} does not match images {tuple(right.shape)}")
    if height < 2 or width < 2:
        raise ValueError(f"images must be at least 2x2 pixels, got {height}x{width}")
    columns = torch.arange(width, dtype=disparity.dtype, device=disparity.device).view(1, 1, 1, width)
    rows = torch.arange(height, dtype=disparity.dtype, device=disparity.device).view(1, 1, height, 1)
    source_x = columns - disparity
    grid = torch.stack((2 * source_x / (width - 1) - 1, (2 * rows / (height - 1) - 1).expand_as(source_x)), dim=-1)
    warped = F.grid_sample(right, grid.squeeze(1).to(right.dtype), mode="bilinear", padding_mode="border",
                           align_corners=True)
    inside = (source_x >= 0) & (source_x <= width - 1)
    return warped, inside


def ssim(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel SSIM ``(B, C, H, W)`` in [-1, 1] of two ``(B, C, H, W)`` images in
    [0, 1], over :data:`SSIM_WINDOW`-square windows with reflected borders (Monodepth2's)."""
    pad = SSIM_WINDOW // 2
    first, second = (F.pad(image, (pad, pad, pad, pad), mode="reflect") for image in (first, second))

    def mean(image: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(image, SSIM_WINDOW, stride=1)

    mean_first, mean_second = mean(first), mean(second)
    variance_first = mean(first * first) - mean_first ** 2
    variance_second = mean(second * second) - mean_second ** 2
    covariance = mean(first * second) - mean_first * mean_second
    numerator = (2 * mean_first * mean_second + SSIM_C1) * (2 * covariance + SSIM_C2)
    denominator = (mean_first ** 2 + mean_second ** 2 + SSIM_C1) * (variance_first + variance_second + SSIM_C2)
    return numerator / denominator


def photometric_error(image: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
    """Monodepth's per-pixel error ``(B, 1, H, W)`` of two ``(B, 3, H, W)`` images in [0, 1]:
    ``0.85 * (1 - SSIM) / 2 + 0.15 * |image - reconstruction|``, averaged over channels; 0 for
    identical images, at most 1."""
    dissimilarity = ((1 - ssim(image, reconstruction)) / 2).clamp(0, 1)
    difference = (image - reconstruction).abs()
    return (SSIM_WEIGHT * dissimilarity + (1 - SSIM_WEIGHT) * difference).mean(dim=1, keepdim=True)


def visible_in_right(disparity: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: False where the left disparity itself says the pixel is hidden in
    the right view.

    Left pixel ``x`` lands at ``x - d(x)`` in the right image. A pixel ``x' > x`` that lands at
    or left of that (``x' - d(x') <= x - d(x)``, so ``d(x') > d(x)``: nearer) covers it there.
    Only the ordering of landing positions is used, so no threshold; on a noisy disparity, a
    jump of more than one pixel between neighbours marks the farther one occluded.
    """
    landing = torch.arange(disparity.shape[-1], dtype=disparity.dtype, device=disparity.device) \
        - as_disparity_map(disparity)
    # The minimum landing position over x' >= x (a reversed running minimum), then over x' > x.
    nearest_right = torch.cummin(landing.flip(-1), dim=-1).values.flip(-1)
    after = torch.cat((nearest_right[..., 1:], torch.full_like(landing[..., :1], torch.inf)), dim=-1)
    return landing < after


def left_right_consistent(disparity: torch.Tensor, right_disparity: torch.Tensor, *,
                          threshold: float) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: True where the right view's disparity (``right_disparity``, pixels,
    for the right image: its pixel ``x`` is seen at ``x + d`` in the left) at ``x - d`` agrees with
    the left disparity ``d`` within ``threshold`` pixels, and ``x - d`` is inside the image."""
    if not threshold > 0:
        raise ValueError(f"threshold must be positive (pixels), got {threshold}")
    disparity = as_disparity_map(disparity)
    seen, inside = warp_right_to_left(as_disparity_map(right_disparity), disparity)
    return inside & ((seen - disparity).abs() < threshold)


@dataclass(frozen=True)
class Photometric:
    """One photometric evaluation. ``loss``: 0-dim, the mean per-pixel error over the pixels in
    the image and not occluded (0 if none). ``error``: ``(B, 1, H, W)`` the per-pixel error
    counted (with automask, the lower of warp and identity). ``mask``: ``(B, 1, H, W)`` bool,
    the pixels whose warp error is counted and carries gradient."""

    loss: torch.Tensor
    error: torch.Tensor
    mask: torch.Tensor


def match_exposure(image: torch.Tensor, reconstruction: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``reconstruction`` ``(B, 3, H, W)`` times the gain per image and channel that brings its
    mean over ``mask`` ``(B, 1, H, W)`` to ``image``'s there (detached: a gain, not a disparity,
    to learn; 1 where the mask is empty). Two cameras of a rig expose independently; the warp
    must not be blamed for a brightness ratio."""
    with torch.no_grad():
        weights = mask.to(image.dtype)
        gain = (image * weights).sum(dim=(2, 3), keepdim=True) / (reconstruction * weights).sum(
            dim=(2, 3), keepdim=True).clamp(min=1e-6)
        gain = torch.where(weights.sum(dim=(2, 3), keepdim=True) > 0, gain, torch.ones_like(gain))
    return reconstruction * gain


def photometric_loss(left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor, *, automask: bool = True,
                     exposure: bool = True, right_disparity: torch.Tensor | None = None,
                     consistency_threshold: float = 1.0) -> Photometric:
    """How well ``right`` warped by the left ``disparity`` rebuilds ``left`` (images in [0, 1]).

    Pixels counted: those whose sample falls inside the right image (:func:`warp_right_to_left`)
    and that the detached ``disparity`` does not mark occluded (:func:`visible_in_right`); with a
    ``right_disparity``, also those passing :func:`left_right_consistent` at
    ``consistency_threshold`` pixels. With ``automask`` (Monodepth2) each counted pixel's error is
    the minimum of the warp's error and the identity's (``right`` itself, unwarped): where the
    unwarped right image explains left as well as the warp (textureless areas, the far
    distance, a static rig filming nothing), the identity's error stands, with no gradient, and
    the pixel is out of ``mask``. With ``exposure`` the warp (and the identity) is first brought
    to the left view's exposure (:func:`match_exposure` over the counted pixels): a deviation from
    Monodepth, whose views share one camera's exposure.
    """
    warped, inside = warp_right_to_left(right, disparity)
    with torch.no_grad():
        counted = inside & visible_in_right(disparity)
        if right_disparity is not None:
            counted &= left_right_consistent(disparity, right_disparity, threshold=consistency_threshold)
    if exposure:
        warped = match_exposure(left, warped, counted)
    error = photometric_error(left, warped)
    mask = counted
    if automask:
        with torch.no_grad():
            identity = photometric_error(left, match_exposure(left, right, counted) if exposure else right)
        mask = counted & (error < identity)
        error = torch.where(mask, error, identity)
    loss = (error * counted).sum() / counted.sum().clamp(min=1)
    return Photometric(loss=loss, error=error, mask=mask)


def smoothness_loss(disparity: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Monodepth2's edge-aware smoothness, 0-dim: the mean absolute first-order x and y
    differences of the disparity divided by its per-image mean (so the term is scale-free),
    each weighted by ``exp(-|image difference|)`` (channel mean of ``image`` in [0, 1]): a
    disparity step costs least where the image has an edge. 0 on a constant disparity."""
    disparity = as_disparity_map(disparity)
    disparity = disparity / (disparity.mean(dim=(2, 3), keepdim=True) + MEAN_EPSILON)
    total = disparity.new_zeros(())
    for dim in (-1, -2):
        step = disparity.diff(dim=dim).abs()
        edge = image.diff(dim=dim).abs().mean(dim=1, keepdim=True)
        total = total + (step * torch.exp(-edge)).mean()
    return total


@dataclass(frozen=True)
class TeacherAnswer:
    """A frozen network's answer for a batch, computed without gradient: ``disparities``, one
    ``(B, H, W)`` per training output (pixels, coarsest first, as :meth:`HSMNet.forward` returns
    them), and ``entropy`` ``(B, H, W)`` (nats) of the finest one's distribution, which says
    where the teacher is confident."""

    disparities: tuple[torch.Tensor, ...]
    entropy: torch.Tensor

    def confident(self, *, max_entropy: float) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: pixels whose finest answer is finite with an entropy below
        ``max_entropy`` nats (0 = all probability on one bin; a uniform distribution over ``n``
        bins has ``log n``)."""
        if not max_entropy > 0:
            raise ValueError(f"max_entropy must be positive (nats), got {max_entropy}")
        return ((self.entropy < max_entropy) & torch.isfinite(self.disparities[-1])).unsqueeze(1)


@torch.no_grad()
def teacher_answer(teacher: HSMNet, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int) -> TeacherAnswer:
    """``teacher``'s (in eval mode) training outputs for normalised inputs ``(B, 3, H, W)``: the
    very quantities the student's outputs are (:meth:`HSMNet.training_distributions`), so that a
    student equal to the teacher is at zero distillation at every scale."""
    disparities = []
    for probabilities in teacher.training_distributions(left, right, max_disparity=max_disparity):
        disparities.append(expected_disparity(probabilities, bin_spacing=TRAINING_BIN_SPACING))
    return TeacherAnswer(disparities=tuple(disparities), entropy=distribution_entropy(probabilities))


def distillation_loss(disparity: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 (pixels, as the supervised loss) between ``disparity`` and the teacher's
    ``target`` (both ``(B, H, W)`` or ``(B, 1, H, W)``) over ``mask`` ``(B, 1, H, W)`` (the
    teacher's confident pixels, :meth:`TeacherAnswer.confident`), 0-dim; 0 when the mask is
    empty or the two agree on it."""
    disparity, target = as_disparity_map(disparity), as_disparity_map(target)
    if target.shape != disparity.shape:
        raise ValueError(f"teacher disparity {tuple(target.shape)} does not match {tuple(disparity.shape)}")
    if not mask.any():
        return disparity.sum() * 0.0
    return F.smooth_l1_loss(disparity[mask], target[mask].to(disparity.dtype))


@dataclass(frozen=True)
class SelfSupervisedTerms:
    """A :class:`SelfSupervisedLoss` evaluation for logging: the total, each term before its
    weight (summed over scales with :data:`~hsm_ros.training.loss.SCALE_WEIGHTS`; a term whose
    weight is 0 is not computed and reads 0), and ``counted_fraction``, the share of the finest
    scale's pixels whose warp error carries gradient (the photometric mask; 0 when not computed)."""

    total: float
    photometric: float
    smoothness: float
    distillation: float
    counted_fraction: float


@dataclass(frozen=True, kw_only=True)
class SelfSupervisedLoss:
    """``photometric * P + smoothness * S + distillation * D``, each term summed over the
    network's training outputs (:meth:`HSMNet.forward`, coarsest first) with the supervised
    loss's :data:`~hsm_ros.training.loss.SCALE_WEIGHTS`.

    P is :func:`photometric_loss` (with ``automask``), S :func:`smoothness_loss` against the left
    image, D :func:`distillation_loss` of each output against the teacher's output at the same
    scale, over the pixels where the teacher's finest answer is below ``max_entropy`` nats.
    ``smoothness`` defaults to Monodepth2's 1e-3. ``max_entropy``'s default, 0.25 nats, comes
    from the shipped weights' stage 3 at a 128 px range (8 bins, at most log 8 = 2.08 nats) on two
    rendered driving frames: it kept 14-23 % of the pixels, 3 % of those more than 2 px off; at 1
    nat 98-99 % passed and the mask selected nothing. Entropy grows with the bin count (the
    range / 16): other ranges want their own threshold.
    """

    photometric: float = 1.0
    smoothness: float = 1e-3
    distillation: float = 1.0
    max_entropy: float = 0.25
    automask: bool = True

    def __post_init__(self) -> None:
        for name in ("photometric", "smoothness", "distillation"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"{name} weight must be >= 0, got {value}")
        if not self.max_entropy > 0:
            raise ValueError(f"max_entropy must be positive (nats), got {self.max_entropy}")

    def __call__(self, predictions: list[torch.Tensor], left: torch.Tensor, right: torch.Tensor, *,
                 teacher: TeacherAnswer | None = None) -> tuple[torch.Tensor, SelfSupervisedTerms]:
        """The loss of ``predictions`` (each ``(B, H, W)`` pixels, coarsest first) for the pair
        ``left``, ``right`` (``(B, 3, H, W)`` in [0, 1]); ``teacher`` is needed when the
        distillation weight is positive (and unused when it is 0). Returns the total and its terms."""
        if len(predictions) != len(SCALE_WEIGHTS):
            raise ValueError(f"expected {len(SCALE_WEIGHTS)} predictions, got {len(predictions)}")
        if teacher is None and self.distillation > 0:
            raise ValueError(f"distillation weight {self.distillation} needs a teacher answer")
        photometric = smoothness = distillation = left.new_zeros(())
        counted = left.new_zeros(())
        targets: tuple[torch.Tensor, ...] = ()
        if teacher is not None and self.distillation > 0:
            targets, confident = teacher.disparities, teacher.confident(max_entropy=self.max_entropy)
            if len(targets) != len(predictions):
                raise ValueError(f"teacher has {len(targets)} outputs for {len(predictions)} predictions")
        for level, (weight, prediction) in enumerate(zip(SCALE_WEIGHTS, predictions)):
            if self.photometric > 0:
                reconstruction = photometric_loss(left, right, prediction, automask=self.automask)
                photometric = photometric + weight * reconstruction.loss
                counted = reconstruction.mask.float().mean()
            if self.smoothness > 0:
                smoothness = smoothness + weight * smoothness_loss(prediction, left)
            if targets:
                distillation = distillation + weight * distillation_loss(prediction, targets[level], confident)
        total = self.photometric * photometric + self.smoothness * smoothness + self.distillation * distillation
        terms = SelfSupervisedTerms(
            total=float(total.detach()), photometric=float(photometric.detach()),
            smoothness=float(smoothness.detach()), distillation=float(distillation.detach()),
            counted_fraction=float(counted))
        return total, terms


class SelfSupervision:
    """A run's :class:`SelfSupervisedLoss` with its teacher: the frozen weights at ``teacher_path``
    (eval mode, no gradients, channels-last on the CPU), loaded only where the distillation weight
    is positive and asked under bf16 autocast where the run trains in bf16 (``bf16``)."""

    def __init__(self, loss: SelfSupervisedLoss, *, teacher_path: str | None, device: torch.device,
                 bf16: bool) -> None:
        from ..inference.checkpoint import load_network

        self.loss, self.device, self.bf16 = loss, device, bf16
        self.teacher: HSMNet | None = None
        if loss.distillation > 0:
            if teacher_path is None:
                raise ValueError(f"distillation weight {loss.distillation:g} needs a teacher (the run's starting "
                                 "weights)")
            self.teacher, _ = load_network(teacher_path, device=device)
            self.teacher.requires_grad_(False)
            if device.type == "cpu":
                self.teacher.use_channels_last()

    def __call__(self, predictions: list[torch.Tensor], left: torch.Tensor, right: torch.Tensor, *,
                 search_range: int) -> tuple[torch.Tensor, SelfSupervisedTerms]:
        """The loss of the network's ``predictions`` for the normalised views ``left``, ``right``
        ``(B, 3, H, W)`` at ``search_range``, the teacher asked where distillation counts."""
        teacher = None
        if self.teacher is not None:
            with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                teacher = teacher_answer(self.teacher, left, right, max_disparity=search_range)
        return self.loss(predictions, to_unit_range(left, IMAGENET), to_unit_range(right, IMAGENET), teacher=teacher)
