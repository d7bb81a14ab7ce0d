"""Self-supervised fine-tuning on unlabeled stereo pairs (``hsm_train --adapt``): the training
loop of :class:`~hsm_ros.training.train.Trainer` (checkpoints, resume, clean stop, snapshots,
validation) with :class:`~hsm_ros.training.photometric.SelfSupervisedLoss` in place of the
supervised loss, a frozen copy of the starting weights as the distillation teacher, and a
photometric score of held-out pairs at every validation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..datasets import Pair
from ..inference.checkpoint import default_weights_path
from ..inference.matcher import StereoMatcher
from ..model import HSMNet
from .config import AdaptConfig
from .curves import PHOTOMETRIC_VALIDATION
from .data import PairPool, StereoPool, load_pair
from .photometric import SelfSupervision, photometric_loss, unit_view
from .sources import pair_sources, validation_sets
from .train import Trainer

#: The history's record of each validation's photometric score, ``(step, {range: score})``.
PHOTOMETRIC_SNAPSHOT_RULE = ("without validation datasets: the lowest photometric score of the held-out unlabeled "
                             "pairs (stage 3, mean SSIM + L1 error of the right view warped onto the left) averaged "
                             "over the validation ranges")


def photometric_score(network: HSMNet, pairs: list[Pair], *, search_range: int, device: torch.device) -> float:
    """The mean photometric error (:func:`~hsm_ros.training.photometric.photometric_loss` without
    automask, in [0, 1]; lower is better) of ``network``'s stage 3 on whole ``pairs``, run as users
    run it (:class:`StereoMatcher`, padded) at ``search_range`` px: over the pixels whose match
    lies inside the right view and that the disparity does not mark occluded, pairs weighed
    alike. Pixels the matcher rejects (``inf``) are left out. Leaves ``network`` in eval mode."""
    matcher = StereoMatcher(network=network, device=device, max_disparity=search_range)
    errors = []
    for pair in pairs:
        *_, final = matcher.stages(pair.left, pair.right, channel_order="rgb")
        disparity = torch.from_numpy(final.disparity)[None]
        finite = torch.isfinite(disparity)
        left, right = unit_view(pair.left), unit_view(pair.right)
        scored = photometric_loss(left, right, torch.where(finite, disparity, 0.0), automask=False)
        counted = scored.mask & finite[:, None]
        errors.append(float(scored.error[counted].mean()) if counted.any() else 1.0)
    return float(np.mean(errors))


class Adapter(Trainer):
    """One self-supervised run (see :class:`AdaptConfig`): resumes ``out/last.pt`` (a run made
    by an Adapter only) or starts from ``init_weights`` (None = the shipped weights). The teacher
    is the weights the run started from (``initialised_from`` in the history), loaded again on
    resume, in eval mode without gradients. Every validation scores the held-out pairs
    photometrically (history ``photometric_validation``) and the ``validation_datasets`` with
    their ground truth; the snapshot rule follows the latter where there are any, else the former."""

    config: AdaptConfig
    kind = "self-supervised"

    def __init__(self, config: AdaptConfig, *, progress: bool = True) -> None:
        if config.init_weights is None:
            config = dataclasses.replace(config, init_weights=default_weights_path())
        self.held_out: list[Pair] = []
        super().__init__(config, progress=progress)
        self.self_supervision = SelfSupervision(config.loss(), teacher_path=self.history["initialised_from"]["path"],
                                                device=self.device, bf16=config.precision == "bf16")

    def _start(self) -> None:
        """As :meth:`Trainer._start`, with the photometric validation's history."""
        super()._start()
        self.history.setdefault(PHOTOMETRIC_VALIDATION, [])

    def _read_data(self) -> None:
        """The unlabeled pairs (stored in the run, ``validation_split`` held out) and, on rank 0,
        the held-out pairs and the validation datasets."""
        config = self.config
        self.sources = pair_sources(config.adapt, out=config.out, validation_split=config.validation_split,
                                    seed=config.seed, progress=self.progress and self.rank == 0)
        if self.rank == 0:
            self.held_out = [load_pair(path) for source in self.sources
                             for path in source.held_out[:config.validation_frames]]
            self.validation_sets = validation_sets(
                pool=None, pool_frames=0, sources=[], datasets=config.validation_datasets,
                frames=config.validation_frames, out=config.out, progress=self.progress)

    def _training_dataset(self) -> StereoPool | PairPool:
        return PairPool(self.train_paths, augmentation=self.config.augmentation, seed=self.config.seed)

    def _loss(self, predictions: list[torch.Tensor], batch: list[torch.Tensor], search_range: int) -> torch.Tensor:
        """The self-supervised loss of ``predictions`` for the views ``batch`` (normalised); each
        term goes to the history (``terms``)."""
        return self._self_supervised_loss(predictions, batch, search_range)

    def _score(self, bar: tqdm) -> float | None:
        """The held-out pairs' photometric score at each validation range into the history, then
        the validation datasets (:meth:`Trainer._score`); their score where there are any, else
        the photometric one."""
        scores = {str(search_range): photometric_score(self.network, self.held_out, search_range=search_range,
                                                       device=self.device)
                  for search_range in self.config.validation_ranges}
        self.history[PHOTOMETRIC_VALIDATION].append((self.step, scores))
        bar.write(f"step {self.step}: held-out pairs: photometric score {json.dumps(scores)}")
        supervised = super()._score(bar)
        return supervised if supervised is not None else float(np.mean(list(scores.values())))

    def metadata(self) -> dict[str, Any]:
        """:meth:`Trainer.metadata`, with the loss, the held-out pairs, the last photometric score
        and the augmentation that applies (the shared chromatic one)."""
        config, metadata = self.config, super().metadata()
        augmentation = config.augmentation
        metadata["augmentations"] = {"shared_chromatic": augmentation.chromatic, "brightness": augmentation.brightness,
                                     "gamma": augmentation.gamma, "contrast": augmentation.contrast}
        photometric = self.history[PHOTOMETRIC_VALIDATION]
        metadata["adaptation"] = {
            "paths": list(config.adapt), "loss": dataclasses.asdict(self.self_supervision.loss),
            "held_out_pairs": len(self.held_out), "photometric_metrics": photometric[-1][1] if photometric else {},
            "teacher": self.history["initialised_from"]["path"]}
        if not self.validation_sets:
            metadata["snapshot_rule"] = PHOTOMETRIC_SNAPSHOT_RULE
        return metadata


def adapt(config: AdaptConfig, *, progress: bool = True) -> Path:
    """Adapt (or resume from ``out/last.pt``) until ``config.iterations``; returns the checkpoint."""
    return Adapter(config, progress=progress).run()
