"""The paper's robustness study (§4.4) as sweeps: perturb the target (right) view level by level
(:mod:`hsm_ros.evaluation.perturb`) and score every stage and OpenCV SGBM on the same frames.

Metrics per level are over every ground-truth pixel, averaged over frames: ``avgerr`` (px, over
predicted pixels), ``bad4`` (%, a missing prediction is bad) and ``density`` (% predicted). The
relative change is stated as the paper states it: the last level against the unperturbed one.
SGBM is scored as it comes (``SGBM2``, sparse) and with its holes filled (``SGBM2 filled``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets import Frame
from ..inference.matcher import StereoMatcher
from . import visualize
from .metrics import kitti_interpolate_background
from .perturb import PERTURBATIONS, Perturbation
from .report import SCORERS, mean_per_key, predictions, sgbm_range

METRICS = ("avgerr", "bad4", "density")
LABELS = {"avgerr": "avgerr px", "bad4": "bad-4 %", "density": "density %"}


def _score(frames: Sequence[Frame], matcher: StereoMatcher, perturb: Callable[[np.ndarray], np.ndarray] | None
           ) -> dict[str, dict[str, float]]:
    """Method -> metric -> mean over ``frames``, with ``perturb`` applied to each right view."""
    records: dict[str, list[dict[str, float]]] = {}
    for frame in frames:
        right = frame.right if perturb is None else perturb(frame.right)
        found = predictions(frame.left, right, matcher=matcher, sgbm=True)
        # SGBM leaves holes, over which its avgerr says nothing; filled as KITTI's devkit fills a
        # sparse map, it is dense like the network and their avgerr compare.
        found.append(("SGBM2 filled", kitti_interpolate_background(found[-1][1]), 0.0))
        for name, disparity, _ in found:
            # hsm_eval's generic scorer: the sweeps compare levels, so every dataset shares one metric set.
            records.setdefault(name, []).append(SCORERS["generic"].score(disparity, frame, None))
    return {name: {key: value for key, value in mean_per_key(runs).items() if key in METRICS}
            for name, runs in records.items()}


def _at_level(perturbation: Perturbation, level: float) -> Callable[[np.ndarray], np.ndarray]:
    """``perturbation`` at ``level``: a function of the image alone."""
    return lambda image: perturbation.apply(image, level)


def relative_change(values: Sequence[float]) -> float:
    """Percent change of the last value from the first (NaN when the first is 0 or undefined)."""
    first, last = values[0], values[-1]
    return 100.0 * (last - first) / first if first and np.isfinite(first) else float("nan")


def sweep(frames: Sequence[Frame], *, matcher: StereoMatcher, kinds: Sequence[str], levels: int | None = None,
          progress: Callable[[str], None] = lambda message: None) -> dict[str, Any]:
    """Each sweep in ``kinds`` (keys of :data:`~hsm_ros.evaluation.perturb.PERTURBATIONS`) at ``levels``
    levels (None = all; else spread over the range, first and last kept); the unperturbed
    level is scored once and shared. ``progress`` hears one line per level."""
    if not frames:
        raise ValueError("a sweep needs at least one frame")
    unknown = [kind for kind in kinds if kind not in PERTURBATIONS]
    if unknown:
        raise ValueError(f"unknown perturbation {', '.join(unknown)} (known: {', '.join(PERTURBATIONS)})")
    progress("unperturbed")
    baseline = _score(frames, matcher, None)
    sweeps: dict[str, Any] = {}
    for kind in kinds:
        perturbation = PERTURBATIONS[kind]
        chosen = perturbation.subsampled(levels)
        scores = [baseline]
        for level in chosen[1:]:
            progress(f"{kind} {perturbation.label(level)}")
            scores.append(_score(frames, matcher, _at_level(perturbation, level)))
        methods = {name: {metric: [score[name][metric] for score in scores] for metric in METRICS}
                   for name in baseline}
        sweeps[kind] = {
            "description": perturbation.description, "levels": list(chosen),
            "labels": [perturbation.label(level) for level in chosen], "methods": methods,
            "relative_change_percent": {name: {metric: relative_change(values[metric]) for metric in ("avgerr", "bad4")}
                                        for name, values in methods.items()},
        }
    return {"frames": len(frames), "max_disparity": matcher.network_max_disparity / matcher.scale,
            "sgbm_max_disparity": sgbm_range(matcher), "scale": matcher.scale, "sweeps": sweeps}


def summary_line(kind: str, result: dict[str, Any]) -> str:
    """E.g. ``at 0.4°: stage 3 +12 % avgerr (+30 % bad-4); SGBM2 ...``."""
    parts = [f"{name} {change['avgerr']:+.0f} % avgerr ({change['bad4']:+.0f} % bad-4)"
             for name, change in result["relative_change_percent"].items()]
    return f"{kind}, at {result['labels'][-1]} against unperturbed: " + "; ".join(parts)


def format_sweeps(report: dict[str, Any]) -> str:
    """Markdown: per sweep a table of avgerr / bad-4 (density for SGBM) per level and method."""
    frames = f"{report['frames']} frame" + ("s" if report["frames"] != 1 else "")
    lines = [f"{frames} of {report.get('dataset', '?')}, search range {report['max_disparity']:g} px "
             f"(SGBM {report['sgbm_max_disparity']} px), input scale {report['scale']:g}. Cells: avgerr px / bad-4 % "
             "(over every ground-truth pixel; a missing prediction is bad for bad-4, avgerr is over predicted pixels; "
             "SGBM's density % in brackets)."]
    for kind, result in report["sweeps"].items():
        names = list(result["methods"])
        lines += ["", f"### {kind}: {result['description']}", "",
                  f"| {kind} | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for index, label in enumerate(result["labels"]):
            cells = []
            for name in names:
                values = result["methods"][name]
                cell = f"{values['avgerr'][index]:.2f} / {values['bad4'][index]:.1f}"
                if values["density"][index] < 100:
                    cell += f" ({values['density'][index]:.0f})"
                cells.append(cell)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += ["", summary_line(kind, result) + "."]
    return "\n".join(lines)


def write_sweeps(report: dict[str, Any], out: str | Path) -> list[Path]:
    """robustness.json, robustness.md and one robustness_KIND.png per sweep in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "robustness.json", out / "robustness.md"]
    written[0].write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    written[1].write_text(format_sweeps(report) + "\n")
    for kind, result in report["sweeps"].items():
        written.append(_plot(kind, result, out / f"robustness_{kind}.png"))
    return written


def _plot(kind: str, result: dict[str, Any], path: Path) -> Path:
    pyplot = visualize.pyplot()

    figure, axes = pyplot.subplots(1, 2, figsize=(10, 3.6))
    for name, values in result["methods"].items():
        style = "--" if name.startswith("SGBM2") else "-"
        for axis, metric in zip(axes, ("avgerr", "bad4")):
            axis.plot(result["levels"], values[metric], style, marker="o", label=name)
    for axis, metric in zip(axes, ("avgerr", "bad4")):
        axis.set_xticks(result["levels"], result["labels"], rotation=30, fontsize=8)
        axis.set_ylabel(LABELS[metric])
        axis.set_xlabel(kind)
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.suptitle(f"{kind}: {result['description']}", fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    pyplot.close(figure)
    return path
