"""A training run's settings, checked and resolved without loading torch: :class:`TrainConfig`
(whose defaults are ``hsm_train``'s option defaults, so that ``hsm_train --help`` starts fast),
the :class:`Augmentation` switches and the learning-rate schedule."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..choices import DEFAULT_MAX_DISPARITY
from ..inference.precision import cpu_has_fast_bf16

if TYPE_CHECKING:
    from .photometric import SelfSupervisedLoss

#: Training precisions (see :attr:`TrainConfig.precision`).
PRECISIONS = ("auto", "fp32", "bf16")
#: What batch normalisation does while training (see :attr:`TrainConfig.batch_norm`).
BATCH_NORM_MODES = ("train", "frozen")
#: The resize factors a dataset may be stored at (see :attr:`TrainConfig.dataset_resizes`); the
#: paper enlarges low-resolution sets by up to 4.8.
MIN_RESIZE, MAX_RESIZE = 0.25, 4.8
#: One training crop, ``(height, width)`` pixels.
Crop = tuple[int, int]


@dataclass(frozen=True)
class Augmentation:
    """Switches and ranges; the defaults are the paper's."""

    chromatic: bool = True  # per view: brightness [0.5, 2], gamma [0.8, 1.2], contrast [0.8, 1.2]
    y_disparity: bool = True  # p 0.5: target view moved by up to 2 px and rotated by up to 0.1 degree
    masking: bool = True  # p 0.5: a 50-150 x 50-150 px rectangle of the target view set to its mean colour
    scaling: bool = True  # both views and the ground truth scaled (see augment_pair)
    sensor: bool = True  # per view: white balance, blur, vignetting, noise, JPEG (see sensor_effects)
    brightness: tuple[float, float] = (0.5, 2.0)
    gamma: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.8, 1.2)
    max_shift_px: float = 2.0
    max_rotation_deg: float = 0.1
    mask_size: tuple[int, int] = (50, 150)
    min_scale: float = 0.9
    max_scale: float = 1.1
    #: With a search range: the scene's largest disparity (99th percentile) is scaled to this
    #: share of the range, drawn log-uniformly (as many scenes fill 2-14 % as 14-95 %: real scenes
    #: at the default 256 px fill little of it, motorcycle 23 %, driving mostly under 20 %, ETH3D
    #: under 10 %); scales stay in [widest_scales] and fit the crop.
    range_fill: tuple[float, float] = (0.02, 0.95)
    #: The paper's scaling range for high-resolution sets.
    widest_scales: tuple[float, float] = (0.225, 1.2)
    #: Camera model, each effect drawn per view: gain per channel (white balance), Gaussian blur
    #: (probability, sigma px), vignetting (probability, darkening at the corners), Gaussian noise
    #: (probability, sigma in 8-bit levels), JPEG (probability, quality).
    white_balance: tuple[float, float] = (0.85, 1.15)
    blur: tuple[float, float, float] = (0.4, 0.3, 1.5)
    vignetting: tuple[float, float, float] = (0.3, 0.1, 0.5)
    noise: tuple[float, float, float] = (0.7, 1.0, 8.0)
    jpeg: tuple[float, float, float] = (0.4, 30.0, 90.0)

    def describe(self) -> dict[str, Any]:
        """Every switch and range by name."""
        return {key: getattr(self, key) for key in self.__dataclass_fields__}


@dataclass(kw_only=True)
class TrainConfig:
    """One training run's settings; ``hsm_train``'s options default to these."""

    out: Path
    #: Rendered synthetic pairs (``*.npz``) to train on, and held-out ones to validate on; None = none.
    train_pool: Path | None = None
    validation_pool: Path | None = None
    #: Datasets to train on (any path :func:`hsm_ros.datasets.open_dataset` reads, bags included).
    datasets: tuple[str, ...] = ()
    #: Sampling weight per dataset (same order; empty = 1 each) and of the pool: a source's share
    #: of every epoch is its weight over the sum (see :class:`~hsm_ros.training.data.SourceSampler`).
    dataset_weights: tuple[float, ...] = ()
    pool_weight: float = 1.0
    #: Unlabeled stereo pairs to train on beside the labelled sources (any path
    #: :func:`hsm_ros.datasets.unlabeled_pairs` reads; ground truth is never opened), through the
    #: self-supervised loss (:meth:`loss`) with the starting weights as the distillation teacher;
    #: ``unlabeled_weight`` is their share of the steps against the labelled sources' weights.
    unlabeled: tuple[str, ...] = ()
    unlabeled_weight: float = 1.0
    #: The self-supervised loss's weights (see :class:`~hsm_ros.training.photometric.SelfSupervisedLoss`).
    photometric_weight: float = 1.0
    smoothness_weight: float = 1e-3
    distillation_weight: float = 1.0
    #: Distillation keeps the teacher's pixels below this entropy (nats) at stage 3.
    max_entropy: float = 0.25
    #: Factor each dataset's frames are resized by once, before augmentation (same order; empty =
    #: 1 each; see :func:`~hsm_ros.training.augment.resize_frame`): a small set brought to the
    #: resolution it should serve.
    dataset_resizes: tuple[float, ...] = ()
    #: Share of each dataset's frames held out for validation (0 = none), drawn by ``seed``.
    validation_split: float = 0.0
    #: Datasets to validate on only (at most ``validation_frames`` frames of each).
    validation_datasets: tuple[str, ...] = ()
    #: A training crop needs ground truth inside the search range at this share of its pixels.
    min_known_fraction: float = 0.02
    #: Leave the pixels a dataset marks occluded out of the loss (KITTI disp_noc, Middlebury mask0nocc).
    exclude_occluded: bool = False
    iterations: int = 3400
    batch_size: int = 4
    #: Training crops ``(height, width)``; with several, one is drawn per batch (see
    #: :class:`~hsm_ros.training.data.CropBatchSampler`).
    crops: tuple[Crop, ...] = ((192, 384),)
    #: Network search ranges (pixels, multiples of 64); one is drawn per batch and the scaling
    #: augmentation fits the scene's disparities to it (see
    #: :class:`~hsm_ros.training.data.CropBatchSampler`).
    search_ranges: tuple[int, ...] = (128,)
    #: Search ranges every validation scores (the snapshot rule averages over them); empty = the
    #: smallest and largest of ``search_ranges`` and :data:`~hsm_ros.choices.DEFAULT_MAX_DISPARITY`.
    validation_ranges: tuple[int, ...] = ()
    #: "fp32", or "bf16": autocast for the network (softmax, regression and loss stay float32);
    #: "auto" becomes bf16 on a CPU with native bf16 (no CUDA), fp32 elsewhere.
    precision: str = "auto"
    learning_rate: float = 1e-3
    #: Steps at which the learning rate is multiplied by ``learning_rate_decay`` (a step schedule).
    learning_rate_milestones: tuple[int, ...] = ()
    learning_rate_decay: float = 0.1
    augmentation: Augmentation = field(default_factory=Augmentation)
    checkpoint_every_s: float = 180.0
    validate_every: int = 500
    validation_frames: int = 8
    seed: int = 0
    rank_weights_dir: Path | None = None  # also save each rank's final weights (DDP check)
    init_weights: Path | None = None  # start a new run from these weights (fresh optimizer, step 0)
    #: "train": batch statistics normalise each batch and the running statistics follow them (the
    #: paper's training); "frozen": the running statistics the weights came with normalise every
    #: batch and stay as they are (the affine parameters still learn). Fine-tuning wants
    #: "frozen": 30 steps of batch 2 at a learning rate of 1e-12, the weights unchanged, took
    #: motorcycle at 256 px from 10.7 % to 98.3 % stage-3 bad-4 through the running statistics alone.
    batch_norm: str = "train"

    def __post_init__(self) -> None:
        """Check every setting (ValueError naming the bad ones) and resolve the derived ones:
        ``validation_ranges`` and ``dataset_weights`` when empty, ``precision`` "auto"."""
        if self.batch_norm not in BATCH_NORM_MODES:
            raise ValueError(f"batch_norm must be one of {', '.join(BATCH_NORM_MODES)}, got {self.batch_norm!r}")
        self._resolve_ranges()
        self.precision = training_precision(self.precision)
        self._check_schedule()
        self._resolve_sources()

    def _resolve_ranges(self) -> None:
        """Derive empty ``validation_ranges`` from ``search_ranges``; both must be network sizes
        (the check reads the network's size rules from :mod:`hsm_ros.model`, which loads torch)."""
        from ..model import MIN_SIZE, SIZE_MULTIPLE

        if not self.validation_ranges and self.search_ranges:
            self.validation_ranges = tuple(sorted({min(self.search_ranges), max(self.search_ranges),
                                                   DEFAULT_MAX_DISPARITY}))
        for name in ("search_ranges", "validation_ranges"):
            ranges = getattr(self, name)
            if not ranges or any(value < MIN_SIZE or value % SIZE_MULTIPLE for value in ranges):
                raise ValueError(f"{name} must be multiples of {SIZE_MULTIPLE}, at least {MIN_SIZE}, "
                                 f"got {list(ranges)}")

    def _check_schedule(self) -> None:
        """Steps, batch, validation interval and learning-rate schedule are in range."""
        if self.iterations < 1 or self.batch_size < 1 or self.validate_every < 1:
            raise ValueError(f"iterations, batch_size and validate_every must be >= 1, got {self.iterations}, "
                             f"{self.batch_size}, {self.validate_every}")
        if self.learning_rate <= 0 or self.learning_rate_decay <= 0 or any(
                milestone < 1 for milestone in self.learning_rate_milestones):
            raise ValueError(f"learning_rate and learning_rate_decay must be > 0 and milestones >= 1, got "
                             f"{self.learning_rate}, {self.learning_rate_decay}, {list(self.learning_rate_milestones)}")

    def _resolve_sources(self) -> None:
        """Something to train on, one positive weight per source (empty ``dataset_weights`` = 1
        each), a held-out share and validation sets that keep validation frames out of training."""
        if self.train_pool is None and not self.datasets:
            raise ValueError("nothing to train on: give a pool or at least one dataset")
        if not self.dataset_weights:
            self.dataset_weights = (1.0,) * len(self.datasets)
        if len(self.dataset_weights) != len(self.datasets):
            raise ValueError(f"need one dataset weight per dataset, got {len(self.dataset_weights)} weights "
                             f"{list(self.dataset_weights)} for {len(self.datasets)} datasets {list(self.datasets)}")
        weights = (*self.dataset_weights, self.pool_weight)
        if not all(math.isfinite(weight) and weight > 0 for weight in weights):
            raise ValueError(f"dataset and pool weights must be positive, got {list(weights)}")
        if not self.dataset_resizes:
            self.dataset_resizes = (1.0,) * len(self.datasets)
        if len(self.dataset_resizes) != len(self.datasets) or not all(
                math.isfinite(factor) and MIN_RESIZE <= factor <= MAX_RESIZE for factor in self.dataset_resizes):
            raise ValueError(f"need one resize factor in [{MIN_RESIZE:g}, {MAX_RESIZE:g}] per dataset, got "
                             f"{list(self.dataset_resizes)} for {len(self.datasets)} datasets {list(self.datasets)}")
        if not 0 <= self.validation_split < 1:
            raise ValueError(f"validation_split must be in [0, 1), got {self.validation_split}")
        if self.validation_split and not self.datasets:
            raise ValueError(f"validation_split {self.validation_split:g} splits datasets, but none is given")
        if both := sorted({str(Path(p).resolve()) for p in self.datasets}
                          & {str(Path(p).resolve()) for p in self.validation_datasets}):
            raise ValueError(f"{', '.join(both)}: both a training and a validation dataset (its frames would be in "
                             "both); use validation_split to hold frames of it out")
        if not 0 <= self.min_known_fraction <= 1 or self.validation_frames < 1:
            raise ValueError(f"min_known_fraction must be in [0, 1] and validation_frames >= 1, got "
                             f"{self.min_known_fraction}, {self.validation_frames}")
        if self.unlabeled:
            self._check_unlabeled()

    def _check_unlabeled(self) -> None:
        """A positive share, a teacher where distillation counts, a valid loss and no unlabeled
        path that is also validated on (that would score test-time adaptation)."""
        if not (math.isfinite(self.unlabeled_weight) and self.unlabeled_weight > 0):
            raise ValueError(f"unlabeled_weight must be positive, got {self.unlabeled_weight}")
        if self.distillation_weight > 0 and self.init_weights is None:
            raise ValueError(f"distillation weight {self.distillation_weight:g} distils the starting weights: give "
                             "init_weights, or distillation_weight 0")
        if both := sorted({str(Path(p).resolve()) for p in self.unlabeled}
                          & {str(Path(p).resolve()) for p in self.validation_datasets}):
            raise ValueError(f"{', '.join(both)}: both unlabeled training pairs and a validation dataset")
        self.loss()

    def unlabeled_share(self) -> float:
        """The share of steps on unlabeled pairs: their weight over all sources' weights."""
        if not self.unlabeled:
            return 0.0
        labelled = sum(self.dataset_weights) + (self.pool_weight if self.train_pool is not None else 0.0)
        return self.unlabeled_weight / (labelled + self.unlabeled_weight)

    def loss(self) -> SelfSupervisedLoss:
        """The :class:`~hsm_ros.training.photometric.SelfSupervisedLoss` of these weights (loads
        torch; ValueError naming a negative weight or a non-positive ``max_entropy``)."""
        from .photometric import SelfSupervisedLoss

        return SelfSupervisedLoss(photometric=self.photometric_weight, smoothness=self.smoothness_weight,
                                  distillation=self.distillation_weight, max_entropy=self.max_entropy)

    def describe(self) -> dict[str, Any]:
        """Every setting as JSON-ready values (paths as text), the augmentation's included."""
        described = {key: (str(value) if isinstance(value, Path) else value)
                     for key, value in dataclasses.asdict(self).items()}
        described["augmentation"] = self.augmentation.describe()
        return described


def training_precision(precision: str) -> str:
    """``precision`` (one of :data:`PRECISIONS`) resolved: "auto" is "bf16" on a machine without
    CUDA whose CPU has native bf16, "fp32" elsewhere (asking for CUDA loads torch); ValueError
    for anything else."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    import torch

    return "bf16" if not torch.cuda.is_available() and cpu_has_fast_bf16() else "fp32"


def learning_rate_at(config: TrainConfig, step: int) -> float:
    """The step schedule: the base rate times ``decay`` for every milestone at or below ``step``."""
    passed = sum(1 for milestone in config.learning_rate_milestones if step >= milestone)
    return config.learning_rate * config.learning_rate_decay ** passed


@dataclass(kw_only=True)
class AdaptConfig(TrainConfig):
    """A self-supervised fine-tune (``hsm_train --adapt``): the unlabeled pairs at ``adapt`` (any
    path :func:`hsm_ros.datasets.unlabeled_pairs` reads; ground truth is never opened), from
    ``init_weights`` (None = the shipped weights), towards :class:`~hsm_ros.training.photometric.SelfSupervisedLoss`
    with these weights and a frozen copy of the starting weights as the distillation teacher.
    ``validation_split`` of the pairs (at least one per path) is held out and scored
    photometrically at every validation; ``validation_datasets`` (with ground truth) are scored as
    in supervised runs. Pools and labelled ``datasets`` are refused; of the augmentations only
    ``augmentation.chromatic`` applies, drawn once per pair for both views (the photometric model holds)."""

    adapt: tuple[str, ...] = ()
    validation_split: float = 0.2
    iterations: int = 200
    batch_size: int = 2
    crops: tuple[Crop, ...] = ((384, 640),)
    search_ranges: tuple[int, ...] = (DEFAULT_MAX_DISPARITY,)
    learning_rate: float = 1e-5
    validate_every: int = 50
    batch_norm: str = "frozen"

    def _resolve_sources(self) -> None:
        """Unlabeled paths and nothing labelled to train on, a held-out share in (0, 1) and loss
        weights :class:`~hsm_ros.training.photometric.SelfSupervisedLoss` accepts."""
        if not self.adapt:
            raise ValueError("nothing to adapt on: give at least one path of unlabeled pairs")
        if self.train_pool is not None or self.datasets or self.unlabeled:
            raise ValueError(f"adapting trains on the adapt pairs only, got a pool {self.train_pool}, datasets "
                             f"{list(self.datasets)} and unlabeled pairs {list(self.unlabeled)}")
        if not 0 < self.validation_split < 1:
            raise ValueError(f"validation_split must be in (0, 1) when adapting (held-out pairs score every "
                             f"validation), got {self.validation_split}")
        if self.validation_frames < 1:
            raise ValueError(f"validation_frames must be >= 1, got {self.validation_frames}")
        self.loss()
