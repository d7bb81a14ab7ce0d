"""Training: the paper's augmentations, the multi-scale loss, resuming, and DDP over two processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, load_checkpoint, load_training_state
from hsm_ros.training.augment import augment_pair, chromatic, draw_scale, mask_rectangle, rigid_jitter, sensor_effects
from hsm_ros.training.config import Augmentation, TrainConfig, learning_rate_at
from hsm_ros.training.data import SMALLEST_SCENE_DISPARITY, render_pool, scene_max_disparity
from hsm_ros.training.loss import SCALE_WEIGHTS, multiscale_loss
from hsm_ros.training.train import recalibrate_batch_norm

NONE = Augmentation(chromatic=False, y_disparity=False, masking=False, scaling=False, sensor=False)


def _pair(height=80, width=120, seed=0):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    return left, right, rng.uniform(0, 50, (height, width)).astype(np.float32)


def test_without_augmentation_it_is_a_plain_crop():
    left, right, disparity = _pair()
    out_left, out_right, out_disparity = augment_pair(left, right, disparity, crop=(64, 96), augmentation=NONE,
                                                      rng=np.random.default_rng(1))
    top, start = next((t, s) for t in range(17) for s in range(25)
                      if np.array_equal(out_disparity, disparity[t:t + 64, s:s + 96]))
    np.testing.assert_array_equal(out_left, left[top:top + 64, start:start + 96])
    np.testing.assert_array_equal(out_right, right[top:top + 64, start:start + 96])


def test_chromatic_draws_each_view_independently_within_the_paper_ranges():
    image = np.full((10, 10, 3), 100, np.uint8)
    rng = np.random.default_rng(0)
    outputs = [chromatic(image, rng, Augmentation()) for _ in range(200)]
    means = np.array([output.mean() for output in outputs])
    assert len(np.unique(means.round(3))) > 150, "views must get their own draws"
    # brightness [0.5, 2] and gamma [0.8, 1.2] on a flat 100/255 image bound the result
    assert means.min() >= 255 * 0.5 * (100 / 255) ** 1.2 - 1 and means.max() <= 255 * 2 * (100 / 255) ** 0.8 + 1


def test_y_disparity_moves_by_at_most_two_pixels():
    image = np.zeros((60, 60, 3), np.float32)
    image[30, 30] = 255.0
    for seed in range(20):
        moved = rigid_jitter(image, np.random.default_rng(seed), Augmentation())
        row, column = np.unravel_index(np.argmax(moved[:, :, 0]), moved.shape[:2])
        assert abs(row - 30) <= 2 + 1 and abs(column - 30) <= 2 + 1  # shift 2 px + rotation 0.1 deg


def test_masking_sets_a_rectangle_to_the_mean_colour():
    image = np.random.default_rng(0).uniform(0, 255, (200, 200, 3)).astype(np.float32)
    masked = mask_rectangle(image, np.random.default_rng(1), Augmentation())
    changed = np.any(masked != image, axis=-1)
    rows, columns = np.nonzero(changed)
    height, width = rows.max() - rows.min() + 1, columns.max() - columns.min() + 1
    assert 50 <= height <= 150 and 50 <= width <= 150
    np.testing.assert_allclose(masked[rows[0], columns[0]], image.reshape(-1, 3).mean(axis=0), rtol=1e-5)


def test_asymmetric_augmentations_touch_only_the_target_view_and_keep_the_ground_truth():
    left, right, disparity = _pair(160, 200)
    only_target = Augmentation(chromatic=False, scaling=False, sensor=False)
    for seed in range(6):
        out_left, out_right, out_disparity = augment_pair(left, right, disparity, crop=(160, 200),
                                                          augmentation=only_target, rng=np.random.default_rng(seed))
        np.testing.assert_array_equal(out_left, left)
        np.testing.assert_array_equal(out_disparity, disparity)


def test_chromatic_changes_both_views_each_with_its_own_draw():
    flat = np.full((64, 64, 3), 100, np.uint8)
    chromatic_only = Augmentation(y_disparity=False, masking=False, scaling=False, sensor=False)
    differences = []
    for seed in range(10):
        out_left, out_right, _ = augment_pair(flat, flat, np.zeros((64, 64), np.float32), crop=(64, 64),
                                              augmentation=chromatic_only, rng=np.random.default_rng(seed))
        assert not np.allclose(out_left, flat) and not np.allclose(out_right, flat), "a view was left untouched"
        differences.append(abs(float(out_left.mean()) - float(out_right.mean())))
    assert min(differences) > 0.01, "both views got the same draw"


def test_y_disparity_jitters_the_target_view_about_half_the_time():
    left, right, disparity = _pair(100, 100)
    jitter_only = Augmentation(chromatic=False, masking=False, scaling=False, sensor=False)
    moved = sum(not np.array_equal(augment_pair(left, right, disparity, crop=(100, 100), augmentation=jitter_only,
                                                rng=np.random.default_rng(seed))[1], right) for seed in range(40))
    assert 10 <= moved <= 30  # p = 0.5


def test_scaling_scales_the_ground_truth():
    left, right, disparity = _pair(100, 100)
    disparity[:] = 10.0
    scaled_only = Augmentation(chromatic=False, y_disparity=False, masking=False, sensor=False, min_scale=1.2,
                               max_scale=1.2)
    _, _, out = augment_pair(left, right, disparity, crop=(64, 64), augmentation=scaled_only,
                             rng=np.random.default_rng(0))
    assert out.shape == (64, 64) and np.allclose(out, 12.0)


def test_sensor_effects_draw_each_view_its_own_camera_within_the_ranges():
    rng = np.random.default_rng(0)
    image = rng.uniform(40, 200, (96, 128, 3)).astype(np.float32)
    augmentation = Augmentation()
    outputs = [sensor_effects(image, np.random.default_rng(seed), augmentation) for seed in range(60)]
    assert all(out.dtype == np.float32 and out.shape == image.shape and out.min() >= 0 and out.max() <= 255
               for out in outputs)
    # White balance: each channel's gain within 0.85-1.15, away from the vignetted corners.
    gains = np.array([out[32:64, 48:80].mean(axis=(0, 1)) / image[32:64, 48:80].mean(axis=(0, 1)) for out in outputs])
    assert gains.min() > 0.8 and gains.max() < 1.2 and np.ptp(gains, axis=1).mean() > 0.05  # per channel
    # Noise and blur: some draws sharpen nothing and add noise, others smooth.
    roughness = [float(np.abs(np.diff(out - image, axis=1)).mean()) for out in outputs]
    assert min(roughness) < 5 < max(roughness)
    # The two views of a pair get different cameras; the ground truth is untouched.
    left, right, disparity = _pair(96, 128)
    sensor_only = Augmentation(chromatic=False, y_disparity=False, masking=False, scaling=False)
    out_left, out_right, out_disparity = augment_pair(left, left, disparity, crop=(96, 128), augmentation=sensor_only,
                                                      rng=np.random.default_rng(3))
    assert not np.array_equal(out_left, out_right)
    np.testing.assert_array_equal(out_disparity, disparity)


def test_range_fill_reaches_the_small_shares_real_scenes_fill_at_the_default_range():
    """Real scenes at 256 px fill 2-25 % of the range: the drawn share is log-uniform over 2-95 %
    (as many draws under 14 % as above), and a pool's scenes reach small largest disparities, the
    only ones the scales [0.225, 1.2] can bring under 25 % of 256 px."""
    disparity = np.linspace(1.0, 100.0 / 0.99, 200 * 300, dtype=np.float32).reshape(200, 300)
    unclamped = Augmentation(widest_scales=(1e-3, 1e3))
    fills = np.array([100.0 * draw_scale(disparity, crop=(16, 16), augmentation=unclamped,
                                         rng=np.random.default_rng(seed), search_range=256) / 256
                      for seed in range(400)])
    assert fills.min() >= 0.02 - 1e-3 and fills.max() <= 0.95 + 1e-3
    assert 0.42 < (fills < np.sqrt(0.02 * 0.95)).mean() < 0.58 and (fills < 0.25).mean() > 0.55
    drawn = np.array([scene_max_disparity(np.random.default_rng(seed), 384.0) for seed in range(400)])
    assert drawn.min() >= SMALLEST_SCENE_DISPARITY and drawn.max() <= 384.0
    assert 0.3 < (drawn < 0.25 * 256 / 0.67).mean() < 0.7  # fill under 25 % at 256 px in a 512x256 crop of 768x512


def test_multiscale_loss_weights_and_mask():
    assert sum(SCALE_WEIGHTS) == pytest.approx(1.0) and SCALE_WEIGHTS[-1] == pytest.approx(64 / 85)
    target = torch.tensor([[[10.0, float("nan"), 200.0, 50.0]]])
    perfect = [target.nan_to_num(0.0).clone().requires_grad_() for _ in range(4)]
    loss, terms = multiscale_loss(perfect, target, max_disparity=128)
    assert float(loss.detach()) == 0.0 and terms == [0.0] * 4
    off = [(target.nan_to_num(0.0) + 3.0).requires_grad_() for _ in range(4)]
    loss, terms = multiscale_loss(off, target, max_disparity=128)
    assert terms == [pytest.approx(2.5)] * 4 and float(loss) == pytest.approx(2.5)  # smooth-L1 of 3 px
    loss.backward()
    assert off[3].grad[0, 0, 2] == 0 and off[3].grad[0, 0, 1] == 0  # >= max_disparity and NaN masked
    assert off[3].grad[0, 0, 0] == pytest.approx(64 / 85 / 2)


@pytest.fixture(scope="module")
def tiny_pool(tmp_path_factory) -> Path:
    pool = tmp_path_factory.mktemp("pool")
    for name, count, seed in (("train", 4, 0), ("validation", 1, 1000)):
        render_pool(pool / name, count=count, width=256, height=128, max_disparity=128, seed=seed, progress=False)
    return pool


def _train(pool: Path, out: Path, iterations: int, *, launcher: list[str] | None = None, extra=()) -> None:
    arguments = ["--out", str(out), "--pool", str(pool), "--iterations", str(iterations), "--batch-size", "2",
                 "--crop", "128x128", "--render-size", "256x128", "--validate-every", str(iterations), *extra]
    command = (launcher or [sys.executable, "-m"]) + ["hsm_ros.cli.train", *arguments]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]


def test_resume_continues_the_run(tiny_pool, tmp_path):
    _train(tiny_pool, tmp_path / "run", 2)
    first = load_training_state(tmp_path / "run" / "last.pt")
    assert first["step"] == 2 and len(first["history"]["loss"]) == 2
    _train(tiny_pool, tmp_path / "run", 3, extra=["--lr-milestones", "3", "--lr-decay", "0.5"])
    state = load_training_state(tmp_path / "run" / "last.pt")
    assert state["step"] == 3 and state["history"]["loss"][:2] == first["history"]["loss"]
    _, metadata = load_checkpoint(tmp_path / "run" / "last.pt")
    assert metadata["iterations"] == 3 and metadata["augmentations"]["chromatic"] is True
    assert metadata["learning_rate_milestones"] == [3] and metadata["final_learning_rate"] == pytest.approx(5e-4)
    assert [segment["from_step"] for segment in metadata["segments"]] == [0, 2]
    snapshots = sorted(path.name for path in (tmp_path / "run" / "snapshots").iterdir())
    assert snapshots == ["step_000002.pt", "step_000003.pt"]
    content = torch.load(tmp_path / "run" / "snapshots" / "step_000003.pt", weights_only=True)
    assert "training_state" not in content and content["metadata"]["iterations"] == 3
    # Validated at the training range and at 256 px, the range hsm_disparity and hsm_node search by default.
    assert set(metadata["metrics"]) == {"128", "256"} and set(metadata["metrics"]["128"]) == {"1", "2", "3"}
    assert metadata["search_ranges"] == [128] and (tmp_path / "run" / "curves.png").is_file()


def test_learning_rate_steps_down_at_each_milestone(tmp_path):
    config = TrainConfig(train_pool=tmp_path, validation_pool=tmp_path, out=tmp_path, learning_rate=1e-3,
                         learning_rate_milestones=(100, 200), learning_rate_decay=0.5)
    rates = [learning_rate_at(config, step) for step in (0, 99, 100, 199, 200, 10_000)]
    assert rates == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4])
    assert learning_rate_at(TrainConfig(train_pool=tmp_path, validation_pool=tmp_path, out=tmp_path), 10**6) == 1e-3


def test_sigterm_saves_the_run_and_exits_as_an_interrupted_job(tiny_pool, tmp_path):
    """Bug caught: a stopped run that exits 0, which a script takes for a finished one."""
    arguments = ["--out", str(tmp_path / "run"), "--pool", str(tiny_pool), "--iterations", "1000", "--batch-size", "2",
                 "--crop", "128x128", "--validate-every", "1000", "--checkpoint-every", "1000"]
    process = subprocess.Popen([sys.executable, "-m", "hsm_ros.cli.train", *arguments], stderr=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    seen = ""
    while "| 1/1000" not in seen and process.poll() is None:
        seen += process.stderr.read(1)
    process.send_signal(signal.SIGTERM)
    output, errors = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, errors[-2000:]
    assert "stopped by a signal" in seen + errors + output and "Traceback" not in errors
    state = load_training_state(tmp_path / "run" / "last.pt")
    assert 1 <= state["step"] < 1000 and len(state["history"]["loss"]) == state["step"]


def test_recalibrated_batch_norm_is_the_plain_average_over_batches(tiny_pool):
    from hsm_ros.model import HSMNet
    from hsm_ros.training.data import StereoPool

    torch.manual_seed(0)
    network = HSMNet()
    norm = network.encoder.stem[1].bn
    norm.running_var.fill_(1e4)  # statistics that fit nothing
    seen = []
    norm.register_forward_pre_hook(lambda module, inputs: seen.append(inputs[0].detach().clone()))
    dataset = StereoPool(sorted((tiny_pool / "train").glob("*.npz")), augmentation=None)
    recalibrate_batch_norm(network, dataset, crops=((128, 128),), batches=2, batch_size=2, search_ranges=(128,))
    assert len(seen) == 2 and not network.training and norm.momentum == 0.1
    means = [batch.mean(dim=(0, 2, 3)) for batch in seen]
    variances = [batch.var(dim=(0, 2, 3), unbiased=True) for batch in seen]
    torch.testing.assert_close(norm.running_mean, (means[0] + means[1]) / 2, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(norm.running_var, (variances[0] + variances[1]) / 2, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="batch_size >= 2"):
        recalibrate_batch_norm(network, dataset, crops=((128, 128),), batches=1, batch_size=1, search_ranges=(128,))


def test_two_process_ddp_keeps_weights_identical(tiny_pool, tmp_path):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                str(29500 + os.getpid() % 1000), "-m"]
    _train(tiny_pool, tmp_path / "ddp", 2, launcher=launcher,
           extra=["--rank-weights-dir", str(tmp_path / "ranks"), "--crop", "128x128", "192x128"])
    ranks = [torch.load(tmp_path / "ranks" / f"rank_{rank}.pt", weights_only=True) for rank in (0, 1)]
    initial = {}
    torch.manual_seed(0)
    from hsm_ros.model import HSMNet

    initial = HSMNet().state_dict()
    changed = 0
    for key, value in ranks[0].items():
        assert torch.equal(value, ranks[1][key]), f"{key} differs between the two processes"
        changed += not torch.equal(value, initial[key])
    assert changed > 100, "the weights did not train"
    _, metadata = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert metadata["world_size"] == 2 and metadata["batch_size"] == 4


def test_export_strips_the_training_state(tiny_pool, tmp_path):
    _train(tiny_pool, tmp_path / "run", 1)
    from hsm_ros.cli.train import main

    assert main(["--out", str(tmp_path / "run"), "--export-weights", str(tmp_path / "weights.pt")]) == 0
    content = torch.load(tmp_path / "weights.pt", weights_only=True)
    assert "training_state" not in content and content["metadata"]["iterations"] == 1
    assert main(["--out", str(tmp_path / "run"), "--export-weights", str(tmp_path / "precise.pt"), "--pool",
                 str(tiny_pool), "--crop", "128x128", "--batch-size", "2", "--recalibrate-batch-norm", "2"]) == 0
    precise = torch.load(tmp_path / "precise.pt", weights_only=True)
    assert precise["metadata"]["batch_norm_recalibrated"] == {"batches": 2, "batch_size": 2, "crops": [[128, 128]],
                                                               "search_ranges": [128]}
    key = "decoders.3.blocks.0.conv1.bn.running_mean"
    assert not torch.equal(precise["state_dict"][key], content["state_dict"][key])
    assert main(["--out", str(tmp_path / "run"), "--export-weights", str(tmp_path / "x.pt"),
                 "--recalibrate-batch-norm", "2"]) == 2
    assert main(["--out", str(tmp_path / "run"), "--export-weights", str(tmp_path / "snapshot.pt"), "--snapshot", "1",
                 "--validated-ranges", "256", "128"]) == 0
    snapshot = torch.load(tmp_path / "snapshot.pt", weights_only=True)["metadata"]
    assert snapshot["validated_search_ranges"] == [128, 256] and snapshot["exported_from"].endswith("step_000001.pt")
    assert main(["--out", str(tmp_path / "run"), "--export-weights", str(tmp_path / "y.pt"),
                 "--validated-ranges", "100"]) == 2


def test_crop_batches_agree_across_processes_and_vary_between_batches(tiny_pool):
    from torch.utils.data import DistributedSampler

    from hsm_ros.training.data import CropBatchSampler, StereoPool
    from hsm_ros.training.train import epoch_batches

    crops = [(64, 64), (64, 128), (128, 64)]
    ranges = [128, 192, 256]
    indices = list(range(40))
    per_rank = []
    for rank in (0, 1):
        sampler = CropBatchSampler(DistributedSampler(indices, num_replicas=2, rank=rank, shuffle=False),
                                   batch_size=2, crops=crops, search_ranges=ranges, seed=5)
        batches = list(sampler)
        assert len(batches) == len(sampler) == 10
        assert all(len({(crop, search_range) for _, crop, search_range in batch}) == 1 for batch in batches)
        per_rank.append([batch[0][1:] for batch in batches])
    assert per_rank[0] == per_rank[1], "the two processes drew different crops or ranges for the same step"
    assert len({crop for crop, _ in per_rank[0]}) > 1, "every batch got the same crop"
    assert len({search_range for _, search_range in per_rank[0]}) > 1, "every batch got the same search range"
    with pytest.raises(ValueError, match="at least one crop"):
        CropBatchSampler(indices, batch_size=2, crops=[], seed=0)

    dataset = StereoPool(sorted((tiny_pool / "train").glob("*.npz")), augmentation=None)
    batches = [(tuple(left.shape[-2:]), int(search_range[0])) for left, right, disparity, search_range in
               epoch_batches(dataset, range(4), batch_size=1, crops=tuple(crops), search_ranges=tuple(ranges), seed=0,
                             epoch=0)]
    shapes = {shape for shape, _ in batches}
    assert shapes <= set(crops) and len(shapes) > 1 and {value for _, value in batches} <= set(ranges)


def test_crops_that_do_not_fit_the_pool_are_refused(tiny_pool, tmp_path):
    done = subprocess.run([sys.executable, "-m", "hsm_ros.cli.train", "--out", str(tmp_path / "run"), "--pool",
                           str(tiny_pool), "--crop", "128x128", "384x128"], capture_output=True, text=True)
    assert done.returncode == 2 and "384x128" in done.stderr and "256x128" in done.stderr
    done = subprocess.run([sys.executable, "-m", "hsm_ros.cli.train", "--out", str(tmp_path / "run"), "--pool",
                           str(tiny_pool), "--crop", "100x128"], capture_output=True, text=True)
    assert done.returncode == 2 and "multiple of 64" in done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("search_range", [128, 512])
def test_scaling_fits_the_scene_to_the_batch_search_range(search_range):
    from hsm_ros.training.augment import draw_scale

    disparity = np.linspace(0.0, 200.0, 400 * 600, dtype=np.float32).reshape(400, 600)
    largest = float(np.percentile(disparity[disparity > 0], 99))
    augmentation = Augmentation()
    for seed in range(20):
        scale = draw_scale(disparity, crop=(64, 64), augmentation=augmentation, rng=np.random.default_rng(seed),
                           search_range=search_range)
        low, high = augmentation.widest_scales
        fill = largest * scale / search_range
        # Either the drawn share of the range, or the scale clipped to the widest scales.
        assert augmentation.range_fill[0] - 1e-6 <= fill <= augmentation.range_fill[1] + 1e-6 or scale in (low, high)
    # Without a search range the scale stays in the pool's jitter.
    scale = draw_scale(disparity, crop=(64, 64), augmentation=augmentation, rng=np.random.default_rng(0),
                       search_range=None)
    assert augmentation.min_scale <= scale <= augmentation.max_scale


def test_init_weights_start_a_new_count_and_an_empty_request_is_refused(tiny_pool, tmp_path):
    from hsm_ros.cli.train import main

    _train(tiny_pool, tmp_path / "base", 2)
    assert main(["--out", str(tmp_path / "base"), "--export-weights", str(tmp_path / "base.pt")]) == 0
    _train(tiny_pool, tmp_path / "tune", 1, extra=["--init-weights", str(tmp_path / "base.pt")])
    state = load_training_state(tmp_path / "tune" / "last.pt")
    assert state["step"] == 1 and len(state["history"]["loss"]) == 1
    _, metadata = load_checkpoint(tmp_path / "tune" / "last.pt")
    assert metadata["iterations"] == 1 and metadata["initialised_from"]["iterations"] == 2
    # A fine-tune freezes batch normalisation, a run from scratch trains it, and a resumed run
    # keeps what it recorded, with or without --init-weights.
    assert metadata["batch_norm"] == "frozen" and load_checkpoint(tmp_path / "base" / "last.pt")[1]["batch_norm"] == "train"
    _train(tiny_pool, tmp_path / "tune", 2)
    assert load_checkpoint(tmp_path / "tune" / "last.pt")[1]["batch_norm"] == "frozen"
    done = subprocess.run([sys.executable, "-m", "hsm_ros.cli.train", "--out", str(tmp_path / "tune"), "--pool",
                           str(tiny_pool), "--iterations", "2", "--crop", "128x128"], capture_output=True, text=True)
    assert done.returncode == 2 and "nothing to train" in done.stderr


def test_bad_options_are_refused_before_any_pool_is_rendered(tmp_path):
    for bad in (["--search-ranges", "100"], ["--lr-decay", "0"], ["--iterations", "0"]):
        done = subprocess.run([sys.executable, "-m", "hsm_ros.cli.train", "--out", str(tmp_path / "run"), "--pool",
                               str(tmp_path / "pool"), "--render", "2", *bad], capture_output=True, text=True)
        assert done.returncode == 2 and bad[1] in done.stderr, done.stderr
        assert not (tmp_path / "pool").exists()


def test_bf16_autocast_keeps_the_regression_in_float32_and_close_to_fp32():
    from hsm_ros.model import HSMNet

    torch.manual_seed(0)
    network = HSMNet().use_channels_last().train()
    left, right = torch.randn(2, 2, 3, 128, 256).unbind(0)
    reference = network(left, right, max_disparity=128)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        predictions = network(left, right, max_disparity=128)
    for low, high in zip(predictions, reference):
        assert low.dtype == torch.float32 and torch.isfinite(low).all()
        assert (low - high).abs().mean() < 1.0  # px, over a 0..128 px range
    sum(prediction.mean() for prediction in predictions).backward()
    assert all(torch.isfinite(parameter.grad).all() for parameter in network.parameters() if parameter.grad is not None)


# Fine-tuning on datasets ------------------------------------------------------------------------------

def _synthetic_frames(count: int, *, width: int = 256, height: int = 128, seed: int = 0):
    from hsm_ros.datasets.synthetic import drive

    return list(drive(width=width, height=height, max_disparity=96, frames=count, seed=seed))


def test_unknown_ground_truth_stays_out_of_the_loss(tmp_path):
    """A KITTI frame with LiDAR-like ground truth (0 = unknown in the file), through the reader, the
    run's frame store, the crop (padded: it is taller than the frame) and the loss: the target is
    NaN exactly where nothing is known, and the loss and its gradient are those of the known
    pixels alone."""
    from hsm_ros.datasets.write import write_kitti
    from hsm_ros.training.data import StereoPool
    from hsm_ros.training.sources import dataset_sources

    frame, = _synthetic_frames(1, width=192, height=120)
    write_kitti([frame], tmp_path / "kitti", keep=0.2, seed=3)
    source, = dataset_sources((str(tmp_path / "kitti"),), (1.0,), out=tmp_path / "run", validation_split=0,
                              seed=0, min_known_fraction=0.0, progress=False)
    stored = np.load(source.paths[0])["disparity"]
    known = np.isfinite(stored)
    assert 0.15 < known.mean() < 0.25
    _, _, target, _ = StereoPool(list(source.paths), augmentation=None)[0, (128, 256), 128]
    expected = torch.full((128, 256), float("nan"))
    expected[8:, :192] = torch.from_numpy(stored)  # padded on top and on the right, as the matcher pads
    torch.testing.assert_close(target, expected, equal_nan=True)
    predictions = [(torch.rand(1, 128, 256) * 90).requires_grad_() for _ in range(4)]
    loss, _ = multiscale_loss(predictions, target[None], max_disparity=128)
    inside = torch.isfinite(expected) & (expected < 128)
    alone = sum(weight * torch.nn.functional.smooth_l1_loss(prediction[0][inside], expected[inside])
                for weight, prediction in zip(SCALE_WEIGHTS, predictions))
    assert float(loss.detach()) == pytest.approx(float(alone.detach()), rel=1e-6)
    loss.backward()
    assert torch.all(predictions[3].grad[0][~inside] == 0) and torch.all(predictions[3].grad[0][inside] != 0)


def test_sparse_ground_truth_is_resampled_without_inventing_values():
    from hsm_ros.training.augment import resample_ground_truth

    rng = np.random.default_rng(0)
    dense = rng.uniform(1.0, 60.0, (120, 200)).astype(np.float32)
    sparse = np.where(rng.uniform(size=dense.shape) < 0.2, dense, np.float32(np.nan)).astype(np.float32)
    sparse[:30] = np.nan  # no LiDAR return from the sky
    for size in ((60, 36), (45, 27), (240, 144)):  # 0.3x, 0.225x (the paper's smallest scale) and 1.2x
        factor = np.float32(size[0] / 200)
        out = resample_ground_truth(sparse, size)
        assert out.shape == (size[1], size[0]) and out.dtype == np.float32
        measured = set((sparse[np.isfinite(sparse)] * factor).tolist())
        assert set(out[np.isfinite(out)].tolist()) <= measured, "a value was interpolated, not measured"
        assert np.isnan(out[: int(size[1] * 30 / 120) - 1]).all(), "the unknown sky got values"
        if size[0] < 200:  # shrinking keeps the points: nearly every output pixel's footprint holds one
            assert np.isfinite(out[int(size[1] * 30 / 120) + 1:]).mean() > 0.85
    # The scaling augmentation resamples that way too.
    halve = Augmentation(chromatic=False, y_disparity=False, masking=False, sensor=False, min_scale=0.5, max_scale=0.5)
    _, _, out = augment_pair(*_pair(120, 200)[:2], sparse, crop=(60, 100), augmentation=halve,
                             rng=np.random.default_rng(0))
    assert set(out[np.isfinite(out)].tolist()) <= set((sparse[np.isfinite(sparse)] * np.float32(0.5)).tolist())


def test_scaling_may_shrink_a_frame_smaller_than_the_crop():
    """A 375-row KITTI frame and a 384-row crop: the range-fitting scale is not overruled by the
    rows (they are padded), only the width keeps covering the crop."""
    from hsm_ros.training.augment import draw_scale

    disparity = np.full((375, 1242), 200.0, np.float32)
    scales = [draw_scale(disparity, crop=(384, 512), augmentation=Augmentation(), rng=np.random.default_rng(seed),
                         search_range=128) for seed in range(10)]
    assert all(512 / 1242 <= scale < 0.7 for scale in scales), scales


def test_a_crop_with_too_few_known_pixels_is_drawn_again_then_refused(tmp_path):
    from hsm_ros.training.data import CROP_DRAWS, StereoPool

    left, right, disparity = _pair(64, 256)
    disparity[:, 64:] = np.nan  # ground truth in the left quarter only
    np.savez(tmp_path / "quarter.npz", left=left, right=right, disparity=disparity)
    pool = StereoPool([tmp_path / "quarter.npz"], augmentation=NONE, min_known_fraction=0.5)
    for epoch in range(8):
        pool.epoch = epoch
        _, _, target, _ = pool[0, (64, 64), 128]
        assert torch.isfinite(target).float().mean() >= 0.5
    disparity[:, 8:] = np.nan
    np.savez(tmp_path / "sliver.npz", left=left, right=right, disparity=disparity)
    with pytest.raises(ValueError, match=rf"sliver.npz.*{CROP_DRAWS} draws of a 64x64 crop.*below --min-known"):
        StereoPool([tmp_path / "sliver.npz"], augmentation=NONE, min_known_fraction=0.5)[0, (64, 64), 128]


def test_source_weights_set_each_sources_share_of_an_epoch():
    from hsm_ros.training.data import SourceSampler

    def counts(sampler):
        drawn = list(sampler)
        return [sum(index < 2 for index in drawn), sum(index >= 2 for index in drawn)], drawn

    (small, large), drawn = counts(SourceSampler([2, 10], [1.0, 1.0], seed=0))
    assert (small, large) == (6, 6) and sorted(i for i in drawn if i < 2) == [0, 0, 0, 1, 1, 1]
    assert counts(SourceSampler([2, 10], [3.0, 1.0], seed=0))[0] == [9, 3]
    large_only = [index for index in SourceSampler([2, 10], [1.0, 5.0], seed=0) if index >= 2]
    assert len(large_only) == 10 and len(set(large_only)) == 10, "a frame repeated before all had come"
    one, other = (SourceSampler([2, 10], [1.0, 1.0], seed=4, rank=rank, world_size=2) for rank in (0, 1))
    assert len(list(one)) == len(list(other)) == 6
    assert sorted(list(one) + list(other)) == sorted(SourceSampler([2, 10], [1.0, 1.0], seed=4))
    epochs = []
    for epoch in (0, 1):
        sampler = SourceSampler([2, 10], [1.0, 1.0], seed=4)
        sampler.set_epoch(epoch)
        epochs.append(list(sampler))
    assert epochs[0] != epochs[1]
    assert len(list(SourceSampler([3], [1.0], seed=0, min_draws=8))) == 8  # one batch of 8 from 3 frames
    with pytest.raises(ValueError, match=r"positive, got \[1.0, 0.0\]"):
        SourceSampler([2, 10], [1.0, 0.0], seed=0)


def test_validation_split_is_deterministic_and_disjoint():
    from hsm_ros.training.sources import split_frames

    training, held_out = split_frames(20, fraction=0.25, seed=7, label="x")
    assert len(held_out) == 5 and not set(training) & set(held_out)
    assert sorted(training + held_out) == list(range(20))
    assert split_frames(20, fraction=0.25, seed=7, label="x") == (training, held_out)
    assert split_frames(20, fraction=0.25, seed=8, label="x")[1] != held_out
    assert len(split_frames(3, fraction=0.01, seed=0, label="x")[1]) == 1
    with pytest.raises(ValueError, match="leaves no training frame in one.bag"):
        split_frames(1, fraction=0.5, seed=0, label="one.bag")


@pytest.fixture(scope="module")
def layouts(tmp_path_factory) -> dict[str, Path]:
    """Tiny KITTI (sparse, 20 % known) and Middlebury 2014 fixtures written from synthetic frames."""
    from hsm_ros.datasets.write import write_kitti, write_middlebury2014

    root = tmp_path_factory.mktemp("layouts")
    frames = _synthetic_frames(5, seed=2)
    write_kitti(frames[:3], root / "kitti", keep=0.2)
    write_kitti(frames[3:4], root / "kitti_validation", keep=0.2)
    named = [type(frame)(**{**frame.__dict__, "name": f"scene{index}"}) for index, frame in enumerate(frames)]
    write_middlebury2014(named[:3], root / "middlebury", ndisp=96)
    return {"kitti": root / "kitti", "kitti_validation": root / "kitti_validation", "middlebury": root / "middlebury"}


def test_fine_tune_on_kitti_middlebury_and_a_bag_validated_as_hsm_eval_scores(layouts, tmp_path):
    from hsm_ros.cli.evaluate import main as evaluate
    from hsm_ros.cli.train import main

    shipped = Path(__file__).resolve().parents[1] / "hsm_ros" / "weights" / "hsm_ros_default.pt"
    sample = Path(__file__).resolve().parents[1] / "bags" / "sample"
    run = tmp_path / "run"
    assert main(["--out", str(run), "--dataset", str(layouts["kitti"]), "--dataset", str(layouts["middlebury"]),
                 "--dataset", str(sample), "--dataset-weight", "2", "1", "1", "--validation-split", "0.34",
                 "--validation-dataset", str(layouts["kitti_validation"]), "--validation-frames", "1",
                 "--init-weights", str(shipped), "--iterations", "2", "--batch-size", "2", "--crop", "128x128",
                 "--learning-rate", "1e-6", "--validate-every", "2", "--precision", "fp32"]) == 0
    state = load_training_state(run / "last.pt")
    _, metadata = load_checkpoint(run / "last.pt")
    sources = metadata["data"]["sources"]
    assert [(source["format"], source["weight"], source["frames"], source["held_out"]) for source in sources] == [
        ("kitti", 2.0, 2, 1), ("middlebury2014", 1.0, 2, 1), ("rosbag2-mcap", 1.0, 4, 2)]
    assert metadata["segments"][-1]["sources"] == sources and state["step"] == 2
    (step, entries), = state["history"]["dataset_validation"]
    assert set(entries) == {f"{layouts['kitti']} (held out)", f"{layouts['middlebury']} (held out)",
                            f"{sample} (held out)", str(layouts["kitti_validation"])}
    assert set(entries[str(layouts["kitti_validation"])]["results"]["128"]) == {"1", "2", "3"}
    middlebury = entries[f"{layouts['middlebury']} (held out)"]["results"]["128"]["3"]
    assert set(middlebury) == {"all", "nonocc"} and "bad0.5" in middlebury["all"]
    assert metadata["best_snapshot"]["step"] == 2 and (run / "curves.png").is_file()
    # The snapshot's weights through hsm_eval give the numbers the run recorded (validation runs
    # the matcher as users do: at precision auto, whatever the training precision).
    evaluate([str(layouts["kitti_validation"]), "--weights", str(run / "snapshots" / "step_000002.pt"),
              "--max-disparity", "128", "--precision", "auto", "--out", str(tmp_path / "eval")])
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    for stage in ("1", "2", "3"):
        recorded = entries[str(layouts["kitti_validation"])]["results"]["128"][stage]["all"]
        assert recorded == pytest.approx(report["methods"][f"stage {stage}"]["all"], nan_ok=True, abs=1e-3)
    assert main(["--out", str(run), "--export-weights", str(tmp_path / "tuned.pt"), "--dataset",
                 str(layouts["kitti"]), "--validation-split", "0.34", "--recalibrate-batch-norm", "1", "--crop",
                 "128x128", "--batch-size", "2"]) == 0
    assert load_checkpoint(tmp_path / "tuned.pt")[1]["batch_norm_recalibrated"]["batches"] == 1


@pytest.mark.parametrize("bad, named", [
    (["--dataset", "{tmp}/absent"], "--dataset {tmp}/absent: no such bag or dataset"),
    (["--dataset", "skimage:motorcycle"], "skimage:motorcycle: the Motorcycle pair is the accuracy yardstick"),
    (["--dataset", "{kitti}", "--dataset-weight", "1", "2"], "2 weights [1.0, 2.0] for 1 datasets"),
    (["--dataset", "{kitti}", "--dataset-weight", "-1"], "positive, got [-1.0, 1.0]"),
    (["--dataset", "{kitti}", "--validation-split", "1.5"], "validation_split must be in [0, 1), got 1.5"),
    (["--dataset", "{kitti}", "--validation-dataset", "{kitti}"], "both a training and a validation dataset"),
    ([], "--pool or --dataset is required"),
])
def test_bad_dataset_options_are_refused_up_front(layouts, tmp_path, bad, named):

    values = {"tmp": tmp_path, "kitti": layouts["kitti"]}
    arguments = [value.format(**values) for value in bad]
    done = subprocess.run([sys.executable, "-m", "hsm_ros.cli.train", "--out", str(tmp_path / "run"), "--iterations",
                           "1", "--crop", "128x128", *arguments], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and named.format(**values) in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no weights shipped")
def test_a_short_fine_tune_from_the_shipped_weights_keeps_motorcycle_at_the_default_range(tmp_path):
    """scripts/train_real.sh's fine-tune, shortened (12 steps of batch 2, a small mixed pool):
    motorcycle at 256 px, what hsm_disparity searches by default, moves by at most a point at
    stage 3. Batch-norm running statistics following small batches instead took it from 10.7 %
    to 98 % in 30 steps with the weights themselves unchanged (learning rate 1e-12)."""
    from hsm_ros.bench.accuracy import motorcycle, score
    from hsm_ros.inference.matcher import StereoMatcher

    run = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "hsm_ros.cli.train", "--out", str(run), "--pool", str(tmp_path / "pool"),
                           "--render", "8", "--render-size", "448x320", "--init-weights", str(DEFAULT_WEIGHTS),
                           "--iterations", "12", "--batch-size", "2", "--crop", "384x256",
                           "--search-ranges", "128", "192", "256", "--validation-ranges", "256",
                           "--learning-rate", "1e-4", "--validate-every", "12",
                           "--validation-dataset", "skimage:motorcycle", "--validation-frames", "1"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    state = load_training_state(run / "last.pt")
    (step, entries), = state["history"]["dataset_validation"]
    tuned = entries["skimage:motorcycle"]["results"]["256"]["3"]["all"]["bad4"]
    # Validation scores at precision auto, as users run the matcher: the shipped weights too.
    shipped = score([motorcycle()], StereoMatcher(max_disparity=256, precision="auto"), benchmark="middlebury",
                    sgbm=False)
    assert step == 12 and abs(tuned - shipped["stage 3"]["bad4"]) <= 1.0, (tuned, shipped["stage 3"]["bad4"])
    _, metadata = load_checkpoint(run / "last.pt")
    assert metadata["batch_norm"] == "frozen"


def test_hsm_train_without_options_trains_with_the_library_defaults(tmp_path, monkeypatch):
    """Every option's default is TrainConfig's: the run the command line starts is the run
    ``TrainConfig`` describes with only the data given."""
    import cv2

    import hsm_ros.training.train as training
    from hsm_ros.cli.train import main

    for folder in ("left", "right"):
        (tmp_path / "own" / folder).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "own" / folder / "a.png"), np.zeros((64, 64, 3), np.uint8))
    (tmp_path / "own" / "disparity").mkdir()
    np.save(tmp_path / "own" / "disparity" / "a.npy", np.ones((64, 64), np.float32))
    started = []

    class Recorder:
        """The trainer the command line builds, recording its config instead of training."""

        stopped_by = None

        def __init__(self, config: TrainConfig) -> None:
            started.append(config)

        def run(self) -> Path:
            return tmp_path / "last.pt"

    monkeypatch.setattr(training, "Trainer", Recorder)
    assert main(["--out", str(tmp_path / "run"), "--dataset", str(tmp_path / "own")]) == 0
    assert started == [TrainConfig(out=tmp_path / "run", datasets=(str(tmp_path / "own"),))]


def test_a_resized_frame_scales_views_ground_truth_masks_and_hints_together():
    """Bug caught: the disparity values kept at their old size (``resample_ground_truth`` without
    the factor): an enlarged Middlebury pair would teach half its disparities."""
    from hsm_ros.datasets import Frame
    from hsm_ros.training.augment import resize_frame

    rng = np.random.default_rng(0)
    truth = np.full((30, 40), 5.0, np.float32)
    truth[:, :10] = np.nan
    mask = np.zeros((30, 40), bool)
    mask[15:] = True
    frame = Frame(name="f", left=rng.integers(0, 255, (30, 40, 3), dtype=np.uint8),
                  right=rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), ground_truth=truth, nonoccluded=mask,
                  max_disparity=64.0, focal_length=100.0, baseline=0.5)
    enlarged = resize_frame(frame, 2.0)
    assert enlarged.left.shape == enlarged.right.shape == (60, 80, 3) and enlarged.left.dtype == np.uint8
    assert np.isnan(enlarged.ground_truth[:, :20]).all()
    np.testing.assert_allclose(enlarged.ground_truth[:, 20:], 10.0)
    assert enlarged.nonoccluded is not None and enlarged.nonoccluded[30:].all() and not enlarged.nonoccluded[:30].any()
    assert (enlarged.max_disparity, enlarged.focal_length, enlarged.baseline) == (128.0, 200.0, 0.5)
    assert resize_frame(frame, 1.0) is frame
    with pytest.raises(ValueError, match="-1"):
        resize_frame(frame, -1.0)


def test_a_dataset_is_stored_at_its_resize_factor_and_a_store_at_another_factor_is_not_reused(tmp_path):
    """Bug caught: the store of an earlier run at factor 1 reused for factor 2 (the store's source
    label without the factor): the run would train on the frames at the wrong size."""
    from hsm_ros.datasets.write import write_kitti
    from hsm_ros.training.sources import dataset_sources

    frame, = _synthetic_frames(1, width=192, height=120)
    write_kitti([frame], tmp_path / "kitti", keep=1.0, seed=3)
    sizes = []
    for factor in (1.0, 2.0):
        source, = dataset_sources((str(tmp_path / "kitti"),), (1.0,), out=tmp_path / "run", validation_split=0,
                                  seed=0, min_known_fraction=0.0, resizes=(factor,), progress=False)
        sizes.append(np.load(source.paths[0])["disparity"].shape)
        assert source.describe()["resize"] == factor
    assert sizes == [(120, 192), (240, 384)]
    with pytest.raises(ValueError, match=r"resize factor .* per dataset, got \[1.0, 2.0\] for 1 datasets"):
        TrainConfig(out=tmp_path / "bad", datasets=(str(tmp_path / "kitti"),), dataset_resizes=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"got \[9.0\]"):
        TrainConfig(out=tmp_path / "bad", datasets=(str(tmp_path / "kitti"),), dataset_resizes=(9.0,))
