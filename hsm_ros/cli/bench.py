"""``hsm_bench``: ``node`` (hsm_node through DDS vs the matcher alone), ``anytime`` (the error of
hsm_node's answer against the deadline, per scale policy), ``model`` (per-stage latency of each
backend beside the published way of computing the network), ``accuracy`` (vs SGBM, the
search-range matrix, or the weights' accuracy table), ``regions`` (far vehicles refined inside a
deadline against the whole frame)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..choices import EXPORTED_BACKENDS, TORCH_BACKENDS
from ..inference.precision import PRECISIONS
from . import add_backend_arguments, check_backend, parse_size
from .signals import tool_main

if TYPE_CHECKING:
    from ..inference.checkpoint import Weights


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_bench", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    node = commands.add_parser("node", help="hsm_node through real DDS vs the matcher alone")
    node.add_argument("bag", type=Path, nargs="?", help="bag to take the frames from (default: synthetic frames)")
    node.add_argument("--weights", help="checkpoint the node and the matcher load (default: the shipped weights)")
    node.add_argument("--size", type=parse_size, default=(640, 480),
                      help="synthetic frame size WxH when no bag is given (default 640x480)")
    node.add_argument("--frames", type=int, default=12, help="frames per run, after 2 warm-up frames (default 12)")
    node.add_argument("--max-disparity", type=int, help="search range in pixels (default: the node's default)")
    node.add_argument("--load", type=int, nargs="+", default=[0], metavar="N",
                      help="competing busy processes during the node runs; one set of runs per value (default 0)")
    node.add_argument("--deadline-ms", type=float, nargs="+", default=[0.0],
                      help="one node run per deadline (0 = none; default 0)")
    node.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                      help="a further node parameter, as -p takes it (repeatable), e.g. scale_policy:=fixed "
                           "(backend and exported: --backend, --exported)")
    add_backend_arguments(node)
    node.add_argument("--final-only", action="store_true",
                      help="subscribe to disparity and disparity/info only, not to the stage topics: the node's "
                           "overhead without a subscriber taking every stage")
    node.add_argument("--cold-starts", type=int, metavar="RUNS",
                      help="start a fresh node for each of RUNS runs per deadline and count --frames frames from "
                           "its first (no warm-up frames): first-frame lateness and p99 from start-up")
    node.add_argument("--json", type=Path, help="also write the report here")
    anytime = commands.add_parser("anytime", help="error of hsm_node's disparity against the deadline, fixed "
                                  "input scales vs scale_policy auto")
    anytime.add_argument("--weights", help="checkpoint the node loads (default: the shipped weights)")
    anytime.add_argument("--size", type=parse_size, default=(1280, 720), help="scene size WxH (default 1280x720)")
    anytime.add_argument("--max-disparity", type=int,
                         help="the node's search range (default: the node's default); scenes are made for 90%% of it")
    anytime.add_argument("--scenes", type=int, default=8, help="distinct driving scenes (default 8)")
    anytime.add_argument("--frames", type=int, default=64, help="measured frames per run (default 64)")
    anytime.add_argument("--warmup", type=int, default=24,
                         help="frames per run before measuring, for the stage costs, the margin and the risk of a "
                              "late answer to be learned (20 frames each; default 24)")
    anytime.add_argument("--deadline-ms", type=float, nargs="+", default=[50, 100, 150, 250, 400, 600, 1000],
                         help="deadlines, one node run per deadline and policy (default 50 100 150 250 400 600 1000)")
    anytime.add_argument("--policies", nargs="+", default=["F", "H", "Q", "auto"], choices=["F", "H", "Q", "auto"],
                         help="fixed input scales 1 (F), 0.5 (H), 0.25 (Q) and scale_policy auto (default all)")
    add_backend_arguments(anytime)
    anytime.add_argument("--pool", type=Path, nargs="+", metavar="JSON",
                         help="run nothing: pool the frames of earlier runs' --json reports (same machine, size "
                              "and cells) into one profile, frame pairs kept per run")
    anytime.add_argument("--figure", type=Path, help="also plot the profile here (PNG)")
    anytime.add_argument("--json", type=Path, help="also write the report here")
    model = commands.add_parser("model", help="per-stage latency and GFLOP/s of the network, per backend")
    model.add_argument("--weights", help="checkpoint (default: the shipped weights)")
    model.add_argument("--sizes", type=parse_size, nargs="+", default=[(640, 384)],
                       help="input sizes WxH, multiples of 64 (default 640x384)")
    model.add_argument("--max-disparity", type=int, default=128, help="search range in pixels (default 128)")
    model.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    model.add_argument("--backend", nargs="+", default=["fast"], choices=(*TORCH_BACKENDS, *EXPORTED_BACKENDS),
                       help="backends to time (default fast); onnxruntime and openvino export the stages for each "
                            "size first and run them in fp32 with torch's thread count, tensorrt (--device cuda) "
                            "as fp16 and fp32 engines")
    model.add_argument("--baseline", action="store_true",
                       help="also time the published way (loop-built volume, unfused batch norm) as the first row")
    model.add_argument("--ablation", action="store_true",
                       help="also time fast with each of its rewrites switched off in turn (CPU)")
    model.add_argument("--precision", nargs="+", default=["fp32", "auto"], choices=PRECISIONS,
                       help="precisions to time (default fp32 and auto: bf16 on CPUs with native bf16, fp16 on "
                            "CUDA; a repeated precision is timed once)")
    model.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    model.add_argument("--repeats", type=int, default=5, help="timed runs per row (default 5)")
    model.add_argument("--warmup", type=int, default=1, help="untimed runs first (default 1)")
    model.add_argument("--json", type=Path, help="also write the report here")
    accuracy = commands.add_parser("accuracy", help="per-stage accuracy vs SGBM: synthetic held-out + motorcycle")
    accuracy.add_argument("--weights", help="checkpoint (default: the shipped weights)")
    accuracy.add_argument("--pool", type=Path, help="held-out rendered pairs (hsm_train's pool/validation)")
    accuracy.add_argument("--frames", type=int, default=16, help="synthetic frames to score (default 16; with --calibrate: driving scenes per search "
                               "range, and half as many layered ones)")
    accuracy.add_argument("--strip-heights", type=int, nargs="+", default=[], metavar="ROWS",
                          help="also score motorcycle on full-width strips of these heights (top and bottom "
                               "averaged): accuracy against image extent")
    accuracy.add_argument("--search-ranges", type=int, nargs="+", metavar="PX",
                          help="score the search-range matrix instead: driving scenes at each --sizes (and layered "
                               "ones at the first) made for disparities of ~90%% of each range, and motorcycle, at "
                               "every range")
    accuracy.add_argument("--sizes", type=parse_size, nargs="*", metavar="WxH",
                          help="with --search-ranges: scene sizes (default 768x512 1280x720 1536x1024; none: no "
                               "synthetic rows); with --calibrate: the one scene size (default 1280x720)")
    accuracy.add_argument("--dataset", action="append", default=[], metavar="PATH",
                          help="your own pairs with ground truth (repeatable; anything hsm_eval reads, e.g. a folder "
                               "of left/, right/, disparity/), all their frames: with --search-ranges a row for each; "
                               "with --calibrate the table is measured on them alone instead of synthetic scenes "
                               "and motorcycle, so that scale_policy auto ranks its choices by your camera's images")
    accuracy.add_argument("--calibrate", action="store_true",
                          help="measure the weights' accuracy table instead: bad-4 of every (input scale 1, 0.5, "
                               "0.25; last stage) at each --search-ranges (default 128 256 512) on synthetic scenes "
                               "and motorcycle, or on --dataset, which hsm_node's scale_policy auto ranks its choices "
                               "by; written beside the weights (see --output)")
    accuracy.add_argument("--output", type=Path,
                          help="with --calibrate: where to write the table (default: beside the weights, "
                               "<stem>.accuracy.json, where hsm_node finds it)")
    accuracy.add_argument("--figure", type=Path, help="with --search-ranges: write the stage-3 heat map here (PNG)")
    accuracy.add_argument("--json", type=Path, help="also write the report here")
    regions = commands.add_parser("regions", help="far vehicles refined at full resolution inside a deadline, "
                                  "against the whole frame at full resolution and the whole-frame plan alone")
    regions.add_argument("--size", type=parse_size, default=(1280, 720), help="scene size WxH (default 1280x720)")
    regions.add_argument("--frames", type=int, default=8, help="driving frames with far vehicles (default 8)")
    regions.add_argument("--passes", type=int, default=2,
                         help="runs of the frames per row, the last scored (the first teach the costs; default 2)")
    regions.add_argument("--max-disparity", type=int, help="search range (default: the node's default)")
    regions.add_argument("--deadline-ms", type=float, nargs="+",
                         help="deadlines (default: twice and 1.25 times the measured half-scale whole frame)")
    regions.add_argument("--figure", type=Path,
                         help="also draw the first frame's far vehicles in each row here (PNG), regions outlined")
    regions.add_argument("--json", type=Path, help="also write the report here")
    return parser


def regions_main(args: argparse.Namespace) -> int:
    from ..bench import regions

    try:
        if min(args.frames, args.passes) < 1:
            raise ValueError(f"--frames and --passes must be at least 1, got {args.frames}, {args.passes}")
        if args.deadline_ms is not None and min(args.deadline_ms) <= 0:
            raise ValueError(f"--deadline-ms must be positive, got {args.deadline_ms}")
        report = regions.regions_benchmark(size=args.size, frames=args.frames, deadlines_ms=args.deadline_ms,
                                           passes=args.passes, max_disparity=args.max_disparity, figure=args.figure)
    except ValueError as error:
        print(f"hsm_bench: error: {error}", file=sys.stderr)
        return 1
    report["command"] = args.command_line
    return _emit(f"`{args.command_line}`\n\n" + regions.regions_table(report), report, args.json)


def accuracy_main(args: argparse.Namespace) -> int:
    from ..bench import accuracy
    from ..inference.checkpoint import CheckpointError, Weights

    try:
        weights = Weights.load(args.weights)
        if args.calibrate:
            return calibrate_main(args, weights)
        if args.output:
            raise ValueError("--output goes with --calibrate")
        if args.dataset and not args.search_ranges:
            raise ValueError("--dataset goes with --search-ranges or --calibrate")
        if args.search_ranges:
            args.sizes = [(768, 512), (1280, 720), (1536, 1024)] if args.sizes is None else args.sizes
            report = accuracy.range_matrix(weights, sizes=args.sizes, search_ranges=args.search_ranges,
                                           frames=args.frames, datasets=args.dataset)
            if args.figure:
                accuracy.plot_matrix(report, args.figure)
            return _emit(accuracy.format_matrix_report(report), report, args.json)
        report = accuracy.run(weights, pool=args.pool, frames=args.frames, strip_heights=args.strip_heights)
    except (FileNotFoundError, CheckpointError, ValueError) as error:
        print(f"hsm_bench: error: {error}", file=sys.stderr)
        return 1
    return _emit(accuracy.format_table(report), report, args.json)


def calibrate_main(args: argparse.Namespace, weights: Weights) -> int:
    from ..bench import accuracy

    sizes = args.sizes or [(1280, 720)]
    if len(sizes) != 1:
        raise ValueError(f"--calibrate takes one --sizes, got {len(sizes)}")
    output = args.output or weights.table_path
    if output is None:
        raise ValueError("--calibrate of weights that are not read from a file needs --output")
    table = accuracy.calibrate(weights, search_ranges=args.search_ranges or [128, 256, 512], size=sizes[0],
                               frames=args.frames, datasets=args.dataset, command=args.command_line)
    table.save(output)
    print(accuracy.format_calibration(table))
    print(f"\nwrote {output}")
    return 0


def anytime_main(args: argparse.Namespace) -> int:
    from ..bench import anytime
    from ..choices import DEFAULT_MAX_DISPARITY
    from ..inference.checkpoint import default_weights_path

    try:
        if args.pool:
            return _pooled_anytime(args)
        if min(args.scenes, args.frames) < 1 or args.warmup < 0:
            raise ValueError(f"--scenes and --frames must be at least 1 and --warmup at least 0, got {args.scenes}, "
                             f"{args.frames}, {args.warmup}")
        frames = anytime.profile_frames(size=args.size, max_disparity=args.max_disparity or DEFAULT_MAX_DISPARITY,
                                        scenes=args.scenes, count=args.frames + args.warmup)
        report = anytime.run(frames, weights=args.weights or str(default_weights_path()),
                             max_disparity=args.max_disparity, deadlines_ms=args.deadline_ms, policies=args.policies,
                             warmup=args.warmup, parameters=args.network)
    except (FileNotFoundError, ValueError, TimeoutError) as error:
        print(f"hsm_bench: error: {error}", file=sys.stderr)
        return 1
    if args.figure:
        anytime.plot(report, args.figure)
    return _emit(anytime.format_table(report), report, args.json)


def _pooled_anytime(args: argparse.Namespace) -> int:
    from ..bench import anytime

    reports = []
    for path in args.pool:
        try:
            reports.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: not a readable hsm_bench anytime --json report ({error})") from error
        if not isinstance(reports[-1], dict) or "cells" not in reports[-1]:
            raise ValueError(f"{path}: not an hsm_bench anytime --json report (no cells)")
    try:
        report = anytime.pool(reports)
    except KeyError as error:
        raise ValueError(f"a report lacks {error} (written by an older hsm_bench anytime?)") from error
    if args.figure:
        anytime.plot(report, args.figure)
    return _emit(anytime.format_table(report), report, args.json)


def model_main(args: argparse.Namespace) -> int:
    import torch

    from ..bench import model as model_benchmark
    from ..inference.backends import parse_device
    from ..inference.checkpoint import CheckpointError, Weights

    try:
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"--threads must be at least 1, got {args.threads}")
            torch.set_num_threads(args.threads)
        for width, height in args.sizes:
            if width % 64 or height % 64 or min(width, height) < 128:
                raise ValueError(f"sizes must be multiples of 64 and at least 128, got {width}x{height}")
        device = parse_device(args.device)
        network = Weights.load(args.weights).network(device=device)
        report = model_benchmark.run(
            network, sizes=args.sizes, max_disparity=args.max_disparity,
            backends=args.backend + (list(model_benchmark.ABLATIONS) if args.ablation else []),
            baseline=args.baseline, device=device, precisions=args.precision, repeats=args.repeats,
            warmup=args.warmup,
        )
    except (FileNotFoundError, CheckpointError, ValueError) as error:
        print(f"hsm_bench: error: {error}", file=sys.stderr)
        return 1
    return _emit(model_benchmark.format_table(report), report, args.json)


def _network_parameters(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, str]:
    """The node parameters of ``--backend`` and ``--exported`` (as the node and the matcher beside
    it take them); an argparse error (exit 2) where the two do not go together, or where
    ``--param`` names either as well."""
    check_backend(parser, args.backend, args.exported)
    named = sorted({text.partition(":=")[0] for text in getattr(args, "param", [])} & {"backend", "exported"})
    if named:
        parser.error(f"--param {', '.join(name + ':=' for name in named)}: give --backend and --exported instead")
    return {"backend": args.backend, **({} if args.exported is None else {"exported": str(args.exported)})}


def _emit(table: str, report: dict, json_path: Path | None) -> int:
    """Print the table; write the report as JSON too when asked."""
    print(table)
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2) + "\n")
    return 0


def node_main(args: argparse.Namespace) -> int:
    import numpy as np

    from ..bench import node as node_benchmark  # imports rclpy: only when asked for
    from ..datasets.frame import Frame
    from ..datasets.synthetic import textured_pair

    if args.frames < 1:
        print("hsm_bench: error: --frames must be at least 1", file=sys.stderr)
        return 2
    warmup = 0 if args.cold_starts else 2
    try:
        if args.weights is None:
            from ..inference.checkpoint import default_weights_path

            args.weights = str(default_weights_path())
        if args.bag is not None:
            from ..datasets.bags import evaluation_frames

            recorded = list(evaluation_frames(args.bag, max_frames=args.frames + warmup))
            if not recorded:
                raise ValueError(f"{args.bag}: no complete stereo frame")
            frames = [recorded[index % len(recorded)] for index in range(args.frames + warmup)]
        else:
            width, height = args.size
            truth = np.full((height, width), 16.0, np.float32)
            truth[:, :16] = np.nan  # the columns the right view does not see
            frames = []
            for seed in range(args.frames + warmup):
                left, right = textured_pair(height, width, shift=16, seed=seed)
                frames.append(Frame(name=f"textured {seed}", left=left, right=right, ground_truth=truth))
        parameters = dict(args.network)
        for text in args.param:
            name, separator, value = text.partition(":=")
            if not separator or not name:
                raise ValueError(f"--param takes NAME:=VALUE, got {text!r}")
            parameters[name] = value
        if args.cold_starts:
            report = node_benchmark.cold_starts(frames, weights=args.weights, max_disparity=args.max_disparity,
                                                deadlines_ms=args.deadline_ms, runs=args.cold_starts,
                                                parameters=parameters)
            return _emit(node_benchmark.format_cold_starts(report), report, args.json)
        report = node_benchmark.run(frames, weights=args.weights, max_disparity=args.max_disparity,
                                    deadlines_ms=args.deadline_ms, warmup=warmup, loads=args.load,
                                    parameters=parameters, stage_topics=not args.final_only)
    except (FileNotFoundError, ValueError, TimeoutError) as error:  # BagError is a ValueError
        print(f"hsm_bench: error: {error}", file=sys.stderr)
        return 1
    return _emit(node_benchmark.format_table(report), report, args.json)


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = " ".join(["hsm_bench", *(sys.argv[1:] if argv is None else argv)])  # what a table records
    if args.command in ("node", "anytime"):
        args.network = _network_parameters(parser, args)
    if args.command == "accuracy":
        return accuracy_main(args)
    if args.command == "model":
        return model_main(args)
    if args.command == "anytime":
        return anytime_main(args)
    if args.command == "regions":
        return regions_main(args)
    return node_main(args)


if __name__ == "__main__":
    sys.exit(main())
