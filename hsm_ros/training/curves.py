"""A training run's curves (``RUN/curves.png``): the loss and every validation series per step."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..evaluation import visualize
from .validation import dataset_series, validation_series

#: The history entry of a self-supervised run (``hsm_train --adapt``): its photometric validation scores.
PHOTOMETRIC_VALIDATION = "photometric_validation"


def _plot_photometric(axis: Any, history: dict[str, Any], *, beside: bool) -> None:
    """A self-supervised run's held-out photometric error per search range: on ``axis``'s second
    y axis ``beside`` ground-truth series there, else on ``axis`` itself (no axis left empty)."""
    entries = history.get(PHOTOMETRIC_VALIDATION, [])
    if not entries:
        return
    twin = axis.twinx() if beside else axis
    for search_range in sorted({key for _, scores in entries for key in scores}, key=float):
        points = [(step, scores[search_range]) for step, scores in entries if search_range in scores]
        twin.plot(*zip(*points), marker="s", linestyle="--", label=f"held-out photometric, {search_range} px")
    twin.set_ylabel("held-out photometric error (SSIM + L1)")
    twin.legend(fontsize=7, loc="upper right")


def plot_curves(history: dict[str, Any], path: Path) -> None:
    """``path``: :func:`curves_figure` of ``history``."""
    figure = curves_figure(history)
    figure.savefig(path, dpi=80)
    visualize.pyplot().close(figure)


def curves_figure(history: dict[str, Any]) -> Any:
    """The training loss and every validation series per step (a self-supervised run's
    photometric score on a second axis beside them, or alone), with resumed segments and
    learning-rate steps marked: a matplotlib figure of two axes."""
    pyplot = visualize.pyplot()

    figure, (loss_axis, validation_axis) = pyplot.subplots(1, 2, figsize=(11, 4))
    steps, losses = zip(*history["loss"]) if history["loss"] else ((), ())
    if losses:
        window = max(1, len(losses) // 50)
        smoothed = np.convolve(losses, np.ones(window) / window, mode="valid")
        loss_axis.plot(steps, losses, alpha=0.25, label="loss")
        loss_axis.plot(steps[window - 1:], smoothed, label=f"mean of {window}")
    loss_axis.set_xlabel("step")
    loss_axis.set_ylabel("training loss (over the four decoder outputs)")
    loss_axis.set_yscale("log")
    loss_axis.legend()
    series = {**validation_series(history["validation"]), **dataset_series(history.get("dataset_validation", []))}
    for label, points in series.items():
        validation_axis.plot(*zip(*points), marker="o", label=label)
    validation_axis.set_xlabel("step")
    if series:
        validation_axis.set_ylabel("validation error (%): bad-4.0, KITTI D1-all")
    # Where the run was resumed with other settings, and where the learning rate stepped down.
    segments = history.get("segments", [])
    for previous, segment in zip(segments, segments[1:]):
        for axis in (loss_axis, validation_axis):
            axis.axvline(segment["from_step"], color="grey", linestyle=":", linewidth=1)
        crops = segment.get("crops")  # crops and pools were not recorded in the first segments
        label = f"batch {segment['batch_size']}" + (f", {len(crops)} crops" if crops and len(crops) > 1 else "")
        if segment.get("validation_pool", previous.get("validation_pool")) != previous.get("validation_pool"):
            label += ", new validation set"
        validation_axis.annotate(label, (segment["from_step"], 1.0),
                                 xycoords=("data", "axes fraction"), rotation=90, va="top", fontsize=7, color="grey")
    milestones = history["segments"][-1]["learning_rate_milestones"] if history.get("segments") else []
    for milestone in milestones:
        for axis in (loss_axis, validation_axis):
            axis.axvline(milestone, color="red", linestyle="--", linewidth=1)
    if series:  # an adapt run without ground truth has none: its photometric score takes the axis
        validation_axis.legend(fontsize=7)
    _plot_photometric(validation_axis, history, beside=bool(series))
    figure.tight_layout()
    return figure
