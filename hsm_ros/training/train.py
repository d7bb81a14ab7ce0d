"""The training loop: Adam on the multi-scale loss, resumable, validated, DDP-ready (torchrun)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import platform
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, RandomSampler
from tqdm import tqdm

from ..inference.checkpoint import load_checkpoint, load_resumable, save_checkpoint
from ..model import HSMNet
from .config import Crop, TrainConfig, learning_rate_at
from .curves import PHOTOMETRIC_VALIDATION, plot_curves
from .data import CropBatchSampler, PairPool, SourceSampler, StereoPool
from .loss import multiscale_loss
from .photometric import SelfSupervision
from .sources import Source, dataset_sources, pair_sources, pool_source, validation_sets
from .validation import (
    HEADLINE,
    SNAPSHOT_RULE,
    ValidationSet,
    pool_summary,
    score_stages,
    snapshot_score,
)

LAST = "last.pt"
#: Sub-directory of the run with a weights-only checkpoint per validation.
SNAPSHOTS = "snapshots"


def epoch_batches(dataset: StereoPool | PairPool, sampler: torch.utils.data.Sampler[int], *, batch_size: int,
                  crops: tuple[Crop, ...], search_ranges: tuple[int, ...], seed: int, epoch: int) -> DataLoader:
    """One epoch of ``dataset`` in ``sampler``'s order, a crop and a search range drawn per batch."""
    dataset.epoch = epoch
    return DataLoader(dataset, batch_sampler=CropBatchSampler(sampler, batch_size=batch_size, crops=crops, seed=seed,
                                                              search_ranges=search_ranges, epoch=epoch))


def set_training_mode(network: nn.Module, *, batch_norm: str) -> None:
    """``network`` in training mode, its batch-norm layers in eval mode where ``batch_norm`` is
    "frozen" (see :attr:`TrainConfig.batch_norm`)."""
    network.train()
    if batch_norm == "frozen":
        for module in network.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.eval()


def recalibrate_batch_norm(network: HSMNet, dataset: StereoPool, *, crops: tuple[Crop, ...], batches: int,
                           batch_size: int, search_ranges: tuple[int, ...], seed: int = 0) -> HSMNet:
    """Replace every batch-norm layer's running statistics by their plain average over
    ``batches`` training batches (crops and search ranges drawn from ``crops`` and
    ``search_ranges``) of the final weights ("precise BN"); returns ``network`` in eval mode.

    The running statistics that training leaves behind are an exponential average (momentum
    0.1) over the last few dozen batches, taken while the weights were still moving; when those
    batches were small (e.g. 2 per process under DDP) they are noisy enough to wreck test-time
    accuracy (measured: motorcycle stage-3 bad-4 45.6 % before, 12.8 % after 25 batches of 4).
    """
    if batches < 1 or batch_size < 2:
        raise ValueError(f"need batches >= 1 and batch_size >= 2, got {batches}, {batch_size}")
    norms = [module for module in network.modules() if isinstance(module, nn.modules.batchnorm._BatchNorm)]
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None  # cumulative average
    generator = torch.Generator().manual_seed(seed)
    loader = epoch_batches(dataset, RandomSampler(dataset, generator=generator), batch_size=batch_size, crops=crops,
                           search_ranges=search_ranges, seed=seed, epoch=0)
    device = next(network.parameters()).device
    network.train()
    with torch.no_grad():
        for index, (left, right, _, search_range) in enumerate(
                tqdm(loader, total=min(batches, len(loader)), desc="batch norm", unit="batch")):
            if index >= batches:
                break
            network(left.to(device), right.to(device), max_disparity=int(search_range[0]))
    for norm in norms:
        norm.momentum = 0.1
    return network.eval()


def _optional_path(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _code_version() -> str:
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _distributed() -> tuple[int, int]:
    """(rank, world size), initialising the process group under torchrun."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world_size) if world_size > 1 else (0, 1)


def _on_any_rank(flag: bool, *, world_size: int, device: torch.device) -> bool:
    """True on every process if ``flag`` is true on one (all ranks stop at the same step)."""
    if world_size == 1:
        return flag
    vote = torch.tensor([float(flag)], device=device)
    dist.all_reduce(vote)
    return bool(vote.item() > 0)


class _StopSignals:
    """SIGTERM / SIGINT, while installed, only ask the run to stop after the current step."""

    def __init__(self) -> None:
        self.requested = False
        #: The signal that asked, if one did.
        self.number: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopSignals:
        if threading.current_thread() is threading.main_thread():
            for number in (signal.SIGTERM, signal.SIGINT):
                self._previous[number] = signal.signal(number, self._request)
        return self

    def _request(self, number: int, frame: Any) -> None:
        self.requested, self.number = True, number

    def __exit__(self, *exc_info: object) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)


class Trainer:
    """One training run: set up (DDP, data, network), resume from ``out/last.pt`` or start from
    ``init_weights``, then :meth:`run` steps to ``config.iterations``, validating, snapshotting
    and checkpointing on the way. Stopping by a signal finishes the step and saves: nothing is lost.
    """

    #: What the run's loss learns from; a resumed run must be of the same kind.
    kind: ClassVar[str] = "supervised"

    def __init__(self, config: TrainConfig, *, progress: bool = True) -> None:
        self.config = config
        self.progress = progress
        #: The signal (SIGINT, SIGTERM) that stopped :meth:`run` before ``config.iterations``, or None.
        self.stopped_by: int | None = None
        self.rank, self.world_size = _distributed()
        torch.manual_seed(config.seed)
        self.device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available()
                                   else "cpu")
        config.out.mkdir(parents=True, exist_ok=True)
        self.last = config.out / LAST
        self.network = HSMNet().to(self.device)
        self.optimizer = torch.optim.Adam(self.network.parameters(), lr=config.learning_rate, betas=(0.9, 0.999))
        self.step, self.seconds = 0, 0.0
        self.history: dict[str, Any] = {"loss": [], "validation": [], "dataset_validation": [],
                                        "snapshot_scores": []}
        self._start()
        if self.step >= config.iterations:
            raise ValueError(f"nothing to train: {self.last} is at step {self.step} and iterations is "
                             f"{config.iterations}; ask for more iterations to continue the run")
        if self.device.type == "cpu":
            self.network.use_channels_last()  # 19 % faster steps on the CPU; same function and weights
        self.model = DistributedDataParallel(self.network) if self.world_size > 1 else self.network
        self.validation_sets: list[ValidationSet] = []
        self.unlabeled_sources: list[Source] = []
        # Rank 0 reads the datasets into the run directory; the other processes then reuse what it stored.
        if self.rank == 0:
            self._read_data()
        if self.world_size > 1:
            dist.barrier()
        if self.rank != 0:
            self._read_data()
        self.train_paths = [path for source in self.sources for path in source.paths]
        self.dataset = self._training_dataset()
        self.sampler = SourceSampler([len(source.paths) for source in self.sources],
                                     [source.weight for source in self.sources], seed=config.seed, rank=self.rank,
                                     world_size=self.world_size, min_draws=config.batch_size * self.world_size)
        if config.unlabeled:
            self.self_supervision = SelfSupervision(
                config.loss(), teacher_path=self.history.get("initialised_from", {}).get("path"), device=self.device,
                bf16=config.precision == "bf16")
            self._unlabeled_batches = self._endless_unlabeled_batches()
        self._record_segment()

    def _endless_unlabeled_batches(self) -> Iterator[list[Any]]:
        """Batches of the unlabeled pairs, epoch after epoch (each source weighed alike), crops and
        search ranges drawn as the labelled batches draw theirs (a resumed run starts them afresh)."""
        config = self.config
        dataset = PairPool([path for source in self.unlabeled_sources for path in source.paths],
                           augmentation=config.augmentation, seed=config.seed)
        sampler = SourceSampler([len(source.paths) for source in self.unlabeled_sources],
                                [1.0] * len(self.unlabeled_sources), seed=config.seed + 1, rank=self.rank,
                                world_size=self.world_size, min_draws=config.batch_size * self.world_size)
        for epoch in itertools.count():
            sampler.set_epoch(epoch)
            yield from epoch_batches(dataset, sampler, batch_size=config.batch_size, crops=config.crops,
                                     search_ranges=config.search_ranges, seed=config.seed + 1, epoch=epoch)

    def _takes_unlabeled(self) -> bool:
        """Whether the coming step trains on an unlabeled batch: drawn by ``(seed, step)`` alone
        (the same on every process) with the config's unlabeled share."""
        share = self.config.unlabeled_share()
        return share > 0 and float(np.random.default_rng([self.config.seed, self.step]).uniform()) < share

    def _training_dataset(self) -> StereoPool | PairPool:
        """What the batches draw from: augmented crops of the training frames (``train_paths``)."""
        config = self.config
        return StereoPool(self.train_paths, augmentation=config.augmentation, seed=config.seed,
                          min_known_fraction=config.min_known_fraction, exclude_occluded=config.exclude_occluded)

    def _read_data(self) -> None:
        """The training sources (pool first, then the datasets, their frames stored in the run) and,
        on rank 0, the validation sets."""
        config = self.config
        self.sources = dataset_sources(config.datasets, config.dataset_weights, out=config.out,
                                       validation_split=config.validation_split, seed=config.seed,
                                       min_known_fraction=config.min_known_fraction,
                                       resizes=config.dataset_resizes,
                                       progress=self.progress and self.rank == 0)
        if config.train_pool is not None:
            pool = pool_source(config.train_pool, weight=config.pool_weight)
            if not pool.paths:
                raise ValueError(f"no rendered pairs in {config.train_pool}")
            self.sources.insert(0, pool)
        self.unlabeled_sources = pair_sources(config.unlabeled, out=config.out, validation_split=0.0, seed=config.seed,
                                              progress=self.progress and self.rank == 0)
        if self.rank == 0:
            self.validation_sets = validation_sets(
                pool=config.validation_pool, pool_frames=config.validation_frames, sources=self.sources,
                datasets=config.validation_datasets, frames=config.validation_frames, out=config.out,
                progress=self.progress)

    def _start(self) -> None:
        """Resume the run, or begin a new one from ``init_weights`` (a fine-tune: its own step
        count from 0, Adam's moments afresh, the weights' own history kept in the metadata). A
        run directory holding the other kind of run (:attr:`kind`) is refused."""
        config = self.config
        if self.last.exists():
            state_dict, _, training_state = load_resumable(self.last)
            recorded = "self-supervised" if PHOTOMETRIC_VALIDATION in training_state["history"] else "supervised"
            if recorded != self.kind:
                raise ValueError(f"{self.last} holds a {recorded} run, not a {self.kind} one: "
                                 "give this run another --out")
            self.network.load_state_dict(state_dict)
            self.optimizer.load_state_dict(training_state["optimizer"])
            self.step, self.history, self.seconds = (training_state["step"], training_state["history"],
                                                     training_state["seconds"])
        elif config.init_weights is not None:
            state_dict, metadata = load_checkpoint(config.init_weights)
            self.network.load_state_dict(state_dict)
            self.history["initialised_from"] = {
                "path": str(config.init_weights), "iterations": metadata.get("iterations"),
                "search_ranges": metadata.get("search_ranges", [metadata.get("max_disparity")]),
                "code_version": metadata.get("code_version")}

    def _record_segment(self) -> None:
        """Each start (fresh or resumed) is one segment of the run; a run resumed with other flags
        (batch, processes, schedule, data) says so in its metadata."""
        config = self.config
        self.history.setdefault("segments", []).append({
            "from_step": self.step, "batch_size": config.batch_size * self.world_size, "world_size": self.world_size,
            "learning_rate": config.learning_rate, "learning_rate_milestones": list(config.learning_rate_milestones),
            "learning_rate_decay": config.learning_rate_decay, "scenes": len(self.train_paths),
            "train_pool": _optional_path(config.train_pool), "validation_pool": _optional_path(config.validation_pool),
            "sources": [source.describe() for source in self.sources],
            "validation_sets": [validation.label for validation in self.validation_sets],
            "crops": [list(crop) for crop in config.crops], "search_ranges": list(config.search_ranges),
            "precision": config.precision, "unlabeled": [source.describe() for source in self.unlabeled_sources],
            "unlabeled_share": config.unlabeled_share(),
        })

    def metadata(self) -> dict[str, Any]:
        config, history = self.config, self.history
        return {
            "data": {"train_pool": _optional_path(config.train_pool), "scenes": len(self.train_paths),
                     "sources": [source.describe() for source in self.sources],
                     "unlabeled": [source.describe() for source in self.unlabeled_sources],
                     "unlabeled_share": config.unlabeled_share(),
                     "self_supervised_loss": dataclasses.asdict(config.loss()) if config.unlabeled else None,
                     "validation_sets": {validation.label: len(validation.frames)
                                         for validation in self.validation_sets},
                     "validation_split": config.validation_split, "min_known_fraction": config.min_known_fraction,
                     "exclude_occluded": config.exclude_occluded},
            "augmentations": config.augmentation.describe(),
            "iterations": self.step, "batch_size": config.batch_size * self.world_size,
            "crops": [list(crop) for crop in config.crops],
            "search_ranges": list(config.search_ranges), "validation_ranges": list(config.validation_ranges),
            "precision": config.precision, "batch_norm": config.batch_norm,
            "initialised_from": history.get("initialised_from"),
            "learning_rate": config.learning_rate,
            "learning_rate_milestones": list(config.learning_rate_milestones),
            "learning_rate_decay": config.learning_rate_decay,
            "final_learning_rate": learning_rate_at(config, self.step),
            "training_seconds": self.seconds, "metrics": history["validation"][-1][1] if history["validation"] else {},
            "dataset_metrics": history["dataset_validation"][-1][1] if history.get("dataset_validation") else {},
            "snapshot_rule": SNAPSHOT_RULE, "best_snapshot": self.best_snapshot(),
            "code_version": _code_version(), "torch": str(torch.__version__), "machine": platform.platform(),
            "world_size": self.world_size, "segments": history["segments"],
        }

    def save(self, path: Path, *, with_training_state: bool = True) -> None:
        state = {"optimizer": self.optimizer.state_dict(), "step": self.step, "history": self.history,
                 "seconds": self.seconds}
        save_checkpoint(path, self.network, metadata=self.metadata(),
                        training_state=state if with_training_state else None)

    def _batches(self, epoch: int) -> DataLoader:
        self.sampler.set_epoch(epoch)
        return epoch_batches(self.dataset, self.sampler, batch_size=self.config.batch_size, crops=self.config.crops,
                             search_ranges=self.config.search_ranges, seed=self.config.seed, epoch=epoch)

    def _loss(self, predictions: list[torch.Tensor], batch: list[torch.Tensor], search_range: int) -> torch.Tensor:
        """The loss of the network's ``predictions`` for ``batch`` (the dataset's tensors on the
        device: left, right, ground truth) at ``search_range``: the multi-scale smooth-L1; for an
        unlabeled batch (left, right) the self-supervised loss."""
        if len(batch) == 2:
            return self._self_supervised_loss(predictions, batch, search_range)
        loss, _ = multiscale_loss(predictions, batch[2], max_disparity=search_range)
        return loss

    def _self_supervised_loss(self, predictions: list[torch.Tensor], batch: list[torch.Tensor],
                              search_range: int) -> torch.Tensor:
        """:attr:`self_supervision`'s loss of ``predictions`` for the normalised views ``batch``;
        its terms go to the history (``terms``, by step)."""
        left, right = batch
        loss, terms = self.self_supervision(predictions, left, right, search_range=search_range)
        self.history.setdefault("terms", []).append((self.step + 1, dataclasses.asdict(terms)))
        return loss

    def _train_step(self, batch: list[torch.Tensor], bar: tqdm) -> float:
        """One optimiser step on ``batch`` (the dataset's tensors, the search range last); returns the loss."""
        started = time.monotonic()
        if self._takes_unlabeled():
            batch = next(self._unlabeled_batches)  # this step's labelled batch is left for the unlabeled one
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate_at(self.config, self.step)
        *tensors, ranges = batch
        search_range = int(ranges[0])
        tensors = [tensor.to(self.device) for tensor in tensors]
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16,
                            enabled=self.config.precision == "bf16"):
            predictions = self.model(tensors[0], tensors[1], max_disparity=search_range)
        loss = self._loss(predictions, tensors, search_range)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # A step whose gradient is not finite is dropped (as AMP's gradient scaler does), and
        # counted: the weights never take in a NaN.
        if math.isfinite(float(nn.utils.clip_grad_norm_(self.network.parameters(), math.inf))):
            self.optimizer.step()
        else:
            self.history.setdefault("skipped_steps", []).append(self.step + 1)
            bar.write(f"step {self.step + 1}: gradient not finite at search range {search_range}; step skipped")
        self.step += 1
        self.seconds += time.monotonic() - started
        value = float(loss.detach())
        if math.isfinite(value):
            self.history["loss"].append((self.step, value))
        return value

    def _validate(self, bar: tqdm) -> None:
        """Validation (:meth:`_score`), its snapshot-rule score, curves, and a weights-only
        snapshot per validation (so the best can ship)."""
        if (score := self._score(bar)) is not None:
            self.history.setdefault("snapshot_scores", []).append((self.step, score))
            plot_curves(self.history, self.config.out / "curves.png")
        self.save(self.config.out / SNAPSHOTS / f"step_{self.step:06d}.pt", with_training_state=False)

    def _score(self, bar: tqdm) -> float | None:
        """Every validation set scored (see :func:`score_stages`) into the history; returns the
        snapshot rule's score, None where nothing was validated."""
        pool = None
        datasets: dict[str, dict[str, Any]] = {}
        for validation in self.validation_sets:
            results = score_stages(self.network, validation, search_ranges=self.config.validation_ranges,
                                   device=self.device)
            if validation.within_range:
                pool = pool_summary(results)
            else:
                datasets[validation.label] = {"benchmark": validation.benchmark, "results": results}
        if pool is not None:
            self.history["validation"].append((self.step, pool))
            bar.write(f"step {self.step}: validation {json.dumps(pool)}")
        if datasets:
            self.history.setdefault("dataset_validation", []).append((self.step, datasets))
            for label, entry in datasets.items():
                headline = HEADLINE[entry["benchmark"]]
                scores = ", ".join(f"{search_range} px {by_stage['3']['all'][headline]:.2f}"
                                   for search_range, by_stage in entry["results"].items())
                bar.write(f"step {self.step}: {label}: stage-3 {headline} % {scores}")
        return snapshot_score(pool=pool, datasets=datasets) if pool is not None or datasets else None

    def best_snapshot(self) -> dict[str, float] | None:
        """``{"step", "score"}`` of the validation the snapshot rule scores best, or None."""
        scores = self.history.get("snapshot_scores", [])
        if not scores:
            return None
        step, score = min(scores, key=lambda entry: (entry[1], -entry[0]))
        return {"step": step, "score": score}

    def run(self) -> Path:
        """Train to ``config.iterations`` (or a stop signal); returns ``out/last.pt``."""
        config = self.config
        set_training_mode(self.network, batch_norm=config.batch_norm)
        bar = tqdm(total=config.iterations, initial=self.step, desc="training", unit="step",
                   disable=not self.progress or self.rank != 0)
        last_saved = time.monotonic()
        epoch = self.step // (len(self.sampler) // config.batch_size)
        signalled = False
        with _StopSignals() as signals:
            while self.step < config.iterations and not signalled:
                for batch in self._batches(epoch):
                    loss = self._train_step(batch, bar)
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.3f}")
                    if self.rank == 0 and (self.step % config.validate_every == 0 or self.step == config.iterations):
                        self._validate(bar)
                        set_training_mode(self.network, batch_norm=config.batch_norm)
                    signalled = _on_any_rank(signals.requested, world_size=self.world_size, device=self.device)
                    stopping = signalled or self.step >= config.iterations
                    if self.rank == 0 and (time.monotonic() - last_saved > config.checkpoint_every_s or stopping):
                        self.save(self.last)
                        last_saved = time.monotonic()
                    if stopping:
                        break
                epoch += 1
        if signalled:
            # Another rank's signal stopped this one: its own is unknown, SIGTERM is what a launcher sends.
            self.stopped_by = signals.number or signal.SIGTERM
            bar.write(f"stopped by a signal at step {self.step}; {self.last} holds the run")
        bar.close()
        self._finish()
        return self.last

    def _finish(self) -> None:
        if self.world_size > 1:
            # DDP keeps parameters in step but each process updates batch-norm statistics from its
            # own batches; rank 0's are the ones saved, so make every process hold them.
            for buffer in self.network.buffers():
                dist.broadcast(buffer, src=0)
        if self.config.rank_weights_dir is not None:
            self.config.rank_weights_dir.mkdir(parents=True, exist_ok=True)
            torch.save({key: value.cpu() for key, value in self.network.state_dict().items()},
                       self.config.rank_weights_dir / f"rank_{self.rank}.pt")
        if self.world_size > 1:
            dist.barrier()
            dist.destroy_process_group()


def train(config: TrainConfig, *, progress: bool = True) -> Path:
    """Train (or resume from ``out/last.pt``) until ``config.iterations`` or a stop signal;
    returns the checkpoint (:attr:`Trainer.stopped_by` says which)."""
    return Trainer(config, progress=progress).run()
