"""``hsm_train``: train or fine-tune HSM on rendered synthetic pairs and on datasets with ground truth
(Middlebury, KITTI, plain folders, bags; resumable; ``torchrun`` for several processes)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..choices import DEFAULT_MAX_DISPARITY
from ..training.config import PRECISIONS, AdaptConfig, Augmentation, TrainConfig
from . import parse_size
from .signals import tool_main

if TYPE_CHECKING:
    from ..datasets.textures import TextureLibrary


def build_parser(defaults: type[TrainConfig] = TrainConfig) -> argparse.ArgumentParser:
    """hsm_train's options; every training option defaults to ``defaults``' value
    (:class:`AdaptConfig`'s where the command line adapts, see :func:`adapting`)."""
    parser = argparse.ArgumentParser(prog="hsm_train", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="run directory: last.pt, curves.png")
    parser.add_argument("--pool", type=Path, help="directory of rendered pairs (train/ and validation/)")
    parser.add_argument("--dataset", action="append", default=[], metavar="PATH",
                        help="train on this dataset too (repeatable): a bag, a Middlebury 2014/2001/2003 scene or "
                             "folder of scenes, a KITTI 2012/2015 training folder, a left/right/disparity folder; "
                             "unknown ground truth stays out of the loss")
    parser.add_argument("--dataset-weight", type=float, nargs="+", default=[], metavar="W",
                        help="sampling weight of each --dataset, in their order (default 1 each); a source's share of "
                             "every epoch is its weight over the sum of all weights")
    parser.add_argument("--dataset-resize", type=float, nargs="+", default=[], metavar="F",
                        help="resize each --dataset's frames by this factor once, before augmentation, in their "
                             "order (default 1 each; the ground truth scaled with them): a small set brought to the "
                             "resolution it should serve, as the paper enlarges its low-resolution sets")
    parser.add_argument("--pool-weight", type=float, default=defaults.pool_weight, metavar="W",
                        help="sampling weight of the synthetic pool beside --dataset "
                             f"(default {defaults.pool_weight:g})")
    parser.add_argument("--validation-split", type=float, default=defaults.validation_split, metavar="FRACTION",
                        help="hold this share of each --dataset's frames out for validation (drawn by --seed)")
    parser.add_argument("--validation-dataset", action="append", default=[], metavar="PATH",
                        help="validate on this dataset too (repeatable), scored with its benchmark's metrics")
    parser.add_argument("--validation-frames", type=int, default=defaults.validation_frames, metavar="N",
                        help=f"frames of each validation set scored (default {defaults.validation_frames})")
    parser.add_argument("--min-known-fraction", type=float, default=defaults.min_known_fraction, metavar="F",
                        help="a crop with ground truth inside the search range at fewer than this share of its "
                             f"pixels is drawn again (default {defaults.min_known_fraction:g})")
    parser.add_argument("--exclude-occluded", action="store_true",
                        help="leave the pixels a dataset marks occluded (KITTI disp_noc, Middlebury mask0nocc) out "
                             "of the loss")
    parser.add_argument("--adapt", nargs="+", metavar="PATH",
                        help="self-supervised fine-tuning on the unlabeled stereo pairs at these paths (a bag, a "
                             "left/right folder, a KITTI or Middlebury layout; ground truth is never read) instead "
                             "of --pool/--dataset; with it the defaults below become --adapt's "
                             f"(crop {AdaptConfig.crops[0][1]}x{AdaptConfig.crops[0][0]}, search range "
                             f"{AdaptConfig.search_ranges[0]}, {AdaptConfig.iterations} iterations, batch "
                             f"{AdaptConfig.batch_size}, learning rate {AdaptConfig.learning_rate:g}, validation split "
                             f"{AdaptConfig.validation_split:g}, validate every {AdaptConfig.validate_every}); "
                             "--init-weights defaults to the shipped weights")
    parser.add_argument("--unlabeled", nargs="+", default=[], metavar="PATH",
                        help="also train on the unlabeled stereo pairs at these paths (as --adapt reads them; ground "
                             "truth is never read) through the self-supervised loss below, the starting weights "
                             "(--init-weights) as the distillation teacher")
    parser.add_argument("--unlabeled-weight", type=float, default=defaults.unlabeled_weight, metavar="W",
                        help="with --unlabeled: their sampling weight beside --dataset-weight and --pool-weight: the "
                             f"share of steps on unlabeled batches (default {defaults.unlabeled_weight:g})")
    parser.add_argument("--photometric-weight", type=float, default=AdaptConfig.photometric_weight, metavar="W",
                        help="with --adapt or --unlabeled: weight of the SSIM + L1 error of the right view warped "
                             f"onto the left (default {AdaptConfig.photometric_weight:g})")
    parser.add_argument("--smoothness-weight", type=float, default=AdaptConfig.smoothness_weight, metavar="W",
                        help="with --adapt or --unlabeled: weight of the edge-aware disparity smoothness "
                             f"(default {AdaptConfig.smoothness_weight:g})")
    parser.add_argument("--distillation-weight", type=float, default=AdaptConfig.distillation_weight, metavar="W",
                        help="with --adapt or --unlabeled: weight of the smooth-L1 towards the starting weights' "
                             f"confident stage-3 answers (default {AdaptConfig.distillation_weight:g}; 0 switches the teacher off)")
    parser.add_argument("--max-entropy", type=float, default=AdaptConfig.max_entropy, metavar="NATS",
                        help="with --adapt or --unlabeled: the teacher's pixels below this stage-3 entropy are "
                             f"distilled (default {AdaptConfig.max_entropy:g})")
    parser.add_argument("--render", type=int, default=0, metavar="N",
                        help="first render N training scenes (and 16 validation scenes) into the pool if missing")
    parser.add_argument("--render-size", default="576x288", help="WxH of rendered scenes (default 576x288)")
    parser.add_argument("--render-mesh-share", type=float, default=0.5, metavar="F",
                        help="with --render: the share of scenes from the mesh world (solids, shading, shadows, "
                             "highlights; needs embreex), the rest planar (default 0.5)")
    parser.add_argument("--textures", type=Path, metavar="DIR",
                        help="with --render: the scenes' photographs also come from this texture library (built by "
                             "python scripts/texture_library.py --out DIR); default: scikit-image's 16 alone")
    parser.add_argument("--iterations", type=int, default=defaults.iterations)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="per process")
    crops = [f"{width}x{height}" for height, width in defaults.crops]
    parser.add_argument("--crop", nargs="+", default=crops, metavar="WxH",
                        help=f"training crop(s), multiples of 64 (default {' '.join(crops)}); with several, one is "
                             "drawn per batch, so the network sees several extents")
    ranges = " ".join(map(str, defaults.search_ranges))
    parser.add_argument("--search-ranges", type=int, nargs="+", default=list(defaults.search_ranges), metavar="PX",
                        help=f"network search ranges, multiples of 64 (default {ranges}); one is drawn per batch and "
                             "the scaling augmentation fits each scene's disparities to it")
    parser.add_argument("--validation-ranges", type=int, nargs="+", default=list(defaults.validation_ranges),
                        metavar="PX", help="search ranges each validation scores (default: the smallest and largest of "
                                           f"--search-ranges and {DEFAULT_MAX_DISPARITY}, the range hsm_disparity and "
                                           "hsm_node search by default)")
    parser.add_argument("--precision", choices=PRECISIONS, default=defaults.precision,
                        help=f"bf16 autocast for the network (softmax, regression and loss in fp32); auto = bf16 on "
                             f"CPUs with AMX or AVX-512 BF16, fp32 elsewhere (default {defaults.precision})")
    parser.add_argument("--render-max-disparity", type=float, metavar="PX",
                        help="with --render: the largest disparity of rendered scenes (default: the largest search "
                             "range)")
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--lr-milestones", type=int, nargs="*", default=list(defaults.learning_rate_milestones),
                        metavar="STEP", help="steps at which the learning rate is multiplied by --lr-decay")
    parser.add_argument("--lr-decay", type=float, default=defaults.learning_rate_decay,
                        help=f"factor applied at each milestone (default {defaults.learning_rate_decay:g})")
    parser.add_argument("--validate-every", type=int, default=defaults.validate_every)
    parser.add_argument("--checkpoint-every", type=float, default=defaults.checkpoint_every_s,
                        help="seconds between checkpoints")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    for name in ("chromatic", "y-disparity", "masking", "scaling", "sensor"):
        parser.add_argument(f"--no-{name}", action="store_true", help=f"switch off the {name} augmentation")
    parser.add_argument("--init-weights", type=Path, metavar="FILE",
                        help="without RUN/last.pt: start from these weights (e.g. the shipped ones)")
    parser.add_argument("--batch-norm", choices=("auto", "train", "frozen"), default="auto",
                        help="train: batch statistics, running statistics updated (the paper's training); frozen: "
                             "the weights' running statistics kept and used (fine-tuning with small batches); auto "
                             "(default): what a resumed run recorded, else frozen with --init-weights or --adapt and "
                             "train otherwise")
    parser.add_argument("--export-weights", type=Path, metavar="FILE",
                        help="write RUN/last.pt's weights and metadata (no training state) to FILE and stop")
    parser.add_argument("--snapshot", type=int, metavar="STEP",
                        help="with --export-weights: export RUN/snapshots/step_STEP.pt instead of RUN/last.pt")
    parser.add_argument("--validated-ranges", type=int, nargs="+", metavar="PX",
                        help="with --export-weights: the network search ranges the weights were validated at "
                             "(hsm_bench accuracy --search-ranges); the matcher warns outside them")
    parser.add_argument("--recalibrate-batch-norm", type=int, default=0, metavar="N",
                        help="with --export-weights: first average the batch-norm statistics over N training "
                             "batches of the final weights (needs --pool or the run's --dataset and "
                             "--validation-split)")
    parser.add_argument("--rank-weights-dir", type=Path, help=argparse.SUPPRESS)
    return parser


def parse_crops(texts: list[str]) -> tuple[tuple[int, int], ...]:
    """``["384x192", ...]`` -> ``((192, 384), ...)`` as ``(height, width)``, each a multiple of 64."""
    crops = []
    for text in texts:
        width, height = parse_size(text)
        if width % 64 or height % 64:
            raise argparse.ArgumentTypeError(f"crop {text} must be a multiple of 64 in both directions")
        crops.append((height, width))
    return tuple(crops)


def crops_misfit(crops: tuple[tuple[int, int], ...], pair: Path) -> str | None:
    """Why ``crops`` do not fit the rendered ``pair`` (the pool's pairs share one size), or None."""
    import numpy as np

    with np.load(pair) as stored:
        pool_height, pool_width = stored["disparity"].shape
    too_large = [f"{width}x{height}" for height, width in crops if width > pool_width or height > pool_height]
    return f"crops {too_large} do not fit in the pool's {pool_width}x{pool_height} pairs" if too_large else None


def _error(message: str, status: int = 2) -> int:
    """Print ``message`` as hsm_train's error; returns the exit ``status``."""
    print(f"hsm_train: error: {message}", file=sys.stderr)
    return status


def batch_norm_mode(args: argparse.Namespace) -> str:
    """``--batch-norm`` resolved: "auto" is what a resumed run recorded, else "frozen" for a
    fine-tune (``--init-weights``) and "train" for a run from scratch."""
    if args.batch_norm != "auto":
        return args.batch_norm
    from ..inference.checkpoint import load_checkpoint
    from ..training.train import LAST

    if (args.out / LAST).is_file() and "batch_norm" in (recorded := load_checkpoint(args.out / LAST)[1]):
        return str(recorded["batch_norm"])
    return "frozen" if args.init_weights is not None or args.adapt else "train"


def export(args: argparse.Namespace) -> int:
    """``--export-weights``: RUN/last.pt's (or a snapshot's) weights and metadata, without the
    training state."""
    from ..inference.checkpoint import CheckpointError, load_network, save_checkpoint
    from ..training.data import StereoPool
    from ..training.sources import dataset_sources
    from ..training.train import LAST, SNAPSHOTS, recalibrate_batch_norm
    source = args.out / LAST if args.snapshot is None else args.out / SNAPSHOTS / f"step_{args.snapshot:06d}.pt"
    if args.validated_ranges and any(value < 128 or value % 64 for value in args.validated_ranges):
        return _error(f"--validated-ranges must be multiples of 64, at least 128, got {args.validated_ranges}")
    try:
        network, metadata = load_network(source)
    except CheckpointError as error:
        return _error(str(error), 1)
    metadata = {**metadata, "exported_from": str(source)}
    if args.validated_ranges:
        metadata["validated_search_ranges"] = sorted(args.validated_ranges)
    if args.recalibrate_batch_norm:
        paths = sorted((args.pool / "train").glob("*.npz")) if args.pool else []
        if not paths and not args.dataset:
            return _error("--recalibrate-batch-norm needs --pool with rendered pairs in POOL/train or the run's "
                          "--dataset paths")
        try:
            crops = parse_crops(args.crop)
            if paths and (misfit := crops_misfit(crops, paths[0])) is not None:
                raise ValueError(misfit)
            # The run's own training frames (stored in RUN, the same split): held-out frames stay out.
            sources = dataset_sources(tuple(args.dataset), (1.0,) * len(args.dataset), out=args.out,
                                      validation_split=args.validation_split, seed=args.seed, min_known_fraction=0.0,
                                      resizes=tuple(args.dataset_resize))
        except (argparse.ArgumentTypeError, ValueError) as error:
            return _error(str(error))
        paths += [path for source in sources for path in source.paths]
        dataset = StereoPool(paths, augmentation=Augmentation(), seed=args.seed,
                             min_known_fraction=args.min_known_fraction)
        recalibrate_batch_norm(network, dataset, crops=crops, batches=args.recalibrate_batch_norm,
                               batch_size=args.batch_size, search_ranges=tuple(args.search_ranges), seed=args.seed)
        metadata["batch_norm_recalibrated"] = {"batches": args.recalibrate_batch_norm, "batch_size": args.batch_size,
                                               "crops": [list(crop) for crop in crops],
                                               "search_ranges": list(args.search_ranges)}
    save_checkpoint(args.export_weights, network, metadata=metadata)
    print(f"wrote {args.export_weights} ({args.export_weights.stat().st_size / 2**20:.1f} MiB), "
          f"{metadata['iterations']} iterations")
    return 0


def _pool_folders(pool: Path) -> tuple[Path, Path]:
    """The training and validation folders of the rendered pool ``pool``."""
    return pool / "train", pool / "validation"


def training_config(args: argparse.Namespace) -> TrainConfig:
    """The run the options ask for; ArgumentTypeError or ValueError names a bad option. The
    render options are checked too, so that nothing is rendered for a run that cannot start."""
    from ..training.sources import check_dataset_path

    crops = parse_crops(args.crop)
    parse_size(args.render_size)
    if not 0 <= args.render_mesh_share <= 1:
        raise ValueError(f"--render-mesh-share must be in [0, 1], got {args.render_mesh_share:g}")
    for option, paths in (("--dataset", args.dataset), ("--validation-dataset", args.validation_dataset)):
        for path in paths:
            check_dataset_path(path, option=option)
    train_pool, validation_pool = _pool_folders(args.pool) if args.pool else (None, None)
    augmentation = Augmentation(chromatic=not args.no_chromatic, y_disparity=not args.no_y_disparity,
                                masking=not args.no_masking, scaling=not args.no_scaling, sensor=not args.no_sensor)
    config_type, adapt_options = (AdaptConfig, adaptation_options(args)) if args.adapt else (TrainConfig, {})
    for path in args.unlabeled:
        check_unlabeled_path(path, option="--unlabeled")
    return config_type(train_pool=train_pool, validation_pool=validation_pool, out=args.out,
                       datasets=tuple(args.dataset), dataset_weights=tuple(args.dataset_weight),
                       dataset_resizes=tuple(args.dataset_resize),
                       pool_weight=args.pool_weight, validation_split=args.validation_split,
                       validation_datasets=tuple(args.validation_dataset),
                       validation_frames=args.validation_frames, min_known_fraction=args.min_known_fraction,
                       exclude_occluded=args.exclude_occluded,
                       iterations=args.iterations, batch_size=args.batch_size, crops=crops,
                       search_ranges=tuple(args.search_ranges), validation_ranges=tuple(args.validation_ranges),
                       precision=args.precision, learning_rate=args.learning_rate,
                       learning_rate_milestones=tuple(args.lr_milestones), learning_rate_decay=args.lr_decay,
                       augmentation=augmentation, checkpoint_every_s=args.checkpoint_every,
                       validate_every=args.validate_every, seed=args.seed,
                       rank_weights_dir=args.rank_weights_dir, init_weights=args.init_weights,
                       batch_norm=batch_norm_mode(args), unlabeled=tuple(args.unlabeled),
                       unlabeled_weight=args.unlabeled_weight, photometric_weight=args.photometric_weight,
                       smoothness_weight=args.smoothness_weight, distillation_weight=args.distillation_weight,
                       max_entropy=args.max_entropy, **adapt_options)


def adapting(argv: list[str] | None) -> bool:
    """Whether the command line ``argv`` (None = this process's) asks for ``--adapt``."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--adapt", nargs="*")
    return parser.parse_known_args(argv)[0].adapt is not None


def adaptation_options(args: argparse.Namespace) -> dict[str, Any]:
    """:class:`AdaptConfig`'s own settings from ``--adapt``; ValueError naming an option given
    beside ``--adapt`` that has no meaning there or a path without stereo pairs (the layout only:
    nothing is read)."""
    given = {"--pool": args.pool, "--dataset": args.dataset, "--render": args.render,
             "--dataset-weight": args.dataset_weight, "--exclude-occluded": args.exclude_occluded,
             "--unlabeled": args.unlabeled}
    if clashes := [f"{option} {value}" for option, value in given.items() if value]:
        raise ValueError(f"--adapt trains on its unlabeled pairs alone; drop {', '.join(clashes)}")
    for path in args.adapt:
        check_unlabeled_path(path, option="--adapt")
    return {"adapt": tuple(args.adapt)}


def check_unlabeled_path(path: str, *, option: str) -> None:
    """A ValueError naming ``option`` and ``path`` unless it holds stereo pairs (the layout only:
    nothing is read); the Motorcycle pair is refused: it stays the yardstick."""
    from ..datasets import DatasetError, Motorcycle, unlabeled_pairs

    if Motorcycle.recognises(Path(path)):
        raise ValueError(f"{option} {path}: the Motorcycle pair is the accuracy yardstick, never training data")
    try:
        unlabeled_pairs(path)
    except DatasetError as error:
        raise ValueError(f"{option} {error}") from None


def render(args: argparse.Namespace, textures: TextureLibrary | None) -> None:
    """``--render``: the 16 validation scenes and ``--render`` training scenes of ``--pool``, where
    missing, the training scenes wearing ``textures`` too."""
    from ..training.data import render_pool

    train_pool, validation_pool = _pool_folders(args.pool)
    width, height = parse_size(args.render_size)
    render_max = args.render_max_disparity or max(args.search_ranges)
    # The validation scenes keep scikit-image's photographs: pools with and without a library validate alike.
    render_pool(validation_pool, count=16, width=width, height=height, max_disparity=render_max, seed=1000,
                mesh_share=args.render_mesh_share)
    render_pool(train_pool, count=args.render, width=width, height=height, max_disparity=render_max,
                seed=args.seed, mesh_share=args.render_mesh_share, textures=textures)


def pool_error(config: TrainConfig) -> tuple[str, int] | None:
    """Why ``config``'s training pool cannot be trained on, with the exit status (1: no rendered
    pairs, 2: the crops do not fit them); None where it can or no pool is given."""
    if config.train_pool is None:
        return None
    pairs = sorted(config.train_pool.glob("*.npz"))
    if not pairs:
        return f"no rendered pairs in {config.train_pool} (use --render N)", 1
    misfit = crops_misfit(config.crops, pairs[0])
    return None if misfit is None else (misfit, 2)


@tool_main()
def main(argv: list[str] | None = None) -> int:
    """``hsm_train``: export a run's weights, or check every option, render the pool if asked and
    train; the exit status is 2 for a bad option, 1 for missing data."""
    args = build_parser(AdaptConfig if adapting(argv) else TrainConfig).parse_args(argv)
    if args.export_weights is not None:
        if args.adapt is not None:
            return _error(f"--export-weights {args.export_weights} exports RUN's weights; --adapt {' '.join(args.adapt)} "
                          "trains: give one of them")
        return export(args)
    if args.pool is None and not args.dataset and args.adapt is None:
        return _error("--pool or --dataset is required for training")
    from ..training.adapt import Adapter
    from ..training.train import Trainer

    try:
        config = training_config(args)
    except (argparse.ArgumentTypeError, ValueError) as error:
        return _error(str(error))
    if args.init_weights is not None and not args.init_weights.is_file():
        return _error(f"--init-weights {args.init_weights} is not a file")
    if not args.validation_dataset and args.adapt is not None:
        print("hsm_train: warning: no --validation-dataset: only the held-out pairs' photometric score validates the "
              "run; a few frames with ground truth (at least --validation-dataset skimage:motorcycle) show what it "
              "does to accuracy", file=sys.stderr)
    elif not args.validation_dataset:
        print("hsm_train: warning: no --validation-dataset: synthetic validation cannot see what a recipe does to "
              "real images; add real pairs with ground truth (at least --validation-dataset skimage:motorcycle)",
              file=sys.stderr)
    if args.render and args.pool is None:
        return _error("--render needs --pool")
    if args.textures is not None and not args.render:
        return _error(f"--textures {args.textures} dresses the scenes --render renders; give --render N")
    from ..datasets.textures import TextureError, TextureLibrary

    try:
        textures = None if args.textures is None else TextureLibrary.open(args.textures)
        if args.render:
            render(args, textures)
    except TextureError as error:
        return _error(str(error))
    except ValueError as error:  # a pool rendered with other textures
        return _error(str(error), 1)
    if (problem := pool_error(config)) is not None:
        return _error(*problem)
    try:
        runner = Adapter(config) if isinstance(config, AdaptConfig) else Trainer(config)
        path = runner.run()
    except ValueError as error:
        return _error(str(error))
    print(f"checkpoint: {path}")
    # Saved and resumable, yet stopped short: the status a shell gives an interrupted job (130, 143).
    return 0 if runner.stopped_by is None else 128 + runner.stopped_by


if __name__ == "__main__":
    sys.exit(main())
