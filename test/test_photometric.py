"""Self-supervised losses on small synthetic pairs, and unlabeled pairs read without ground truth."""

from __future__ import annotations

import builtins
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hsm_ros.datasets import FORMATS, DatasetError, unlabeled_pairs
from hsm_ros.datasets.pairs import READERS
from hsm_ros.datasets.synthetic import textured_pair
from hsm_ros.model.network import HSMNet
from hsm_ros.training.loss import SCALE_WEIGHTS
from hsm_ros.training.photometric import (
    SelfSupervisedLoss,
    TeacherAnswer,
    distillation_loss,
    left_right_consistent,
    photometric_loss,
    smoothness_loss,
    teacher_answer,
    unit_view,
    visible_in_right,
    warp_right_to_left,
)

HEIGHT, WIDTH, SHIFT = 24, 48, 6


def _shifted_pair() -> tuple[torch.Tensor, torch.Tensor]:
    left, right = textured_pair(HEIGHT, WIDTH, shift=SHIFT, seed=3)
    return unit_view(left), unit_view(right)


def _constant(value: float) -> torch.Tensor:
    return torch.full((1, HEIGHT, WIDTH), float(value))


# Warping and the photometric term -------------------------------------------------------------------

def test_a_uint8_view_becomes_channels_first_in_unit_range_even_when_read_only():
    image = np.array([[[0, 128, 255], [255, 0, 51]]], dtype=np.uint8)  # (1, 2, 3): one row, two pixels
    image.flags.writeable = False
    view = unit_view(image)
    assert view.shape == (1, 3, 1, 2) and view.dtype == torch.float32
    assert view[0, :, 0, 0].tolist() == pytest.approx([0, 128 / 255, 1])
    assert view[0, :, 0, 1].tolist() == pytest.approx([1, 0, 0.2])


def test_warp_samples_right_at_x_minus_d_and_marks_samples_outside():
    left, right = _shifted_pair()
    warped, inside = warp_right_to_left(right, _constant(SHIFT))
    # left(x) = right(x - SHIFT) for x >= SHIFT; the SHIFT leftmost columns sample outside.
    torch.testing.assert_close(warped[..., SHIFT:], left[..., SHIFT:])
    assert not inside[..., :SHIFT].any() and inside[..., SHIFT:].all()


def test_photometric_loss_is_least_at_the_true_disparity_and_grows_with_the_error():
    left, right = _shifted_pair()
    losses = {error: float(photometric_loss(left, right, _constant(SHIFT + error)).loss)
              for error in (-3, -1, -0.5, 0, 0.5, 1, 3)}
    assert losses[0] < 0.1 * losses[0.5], losses
    assert losses[0] < losses[0.5] < losses[1] < losses[3], losses
    assert losses[0] < losses[-0.5] < losses[-1] < losses[-3], losses


def test_an_exposure_ratio_between_the_cameras_is_not_blamed_on_the_disparity():
    """The right camera 30 % darker: with exposure matching the true disparity rebuilds the left
    view as well as with equal exposures and stays the least; without it the ratio is an error
    at every pixel."""
    left, right = _shifted_pair()
    equal = float(photometric_loss(left, right, _constant(SHIFT)).loss)
    darker = right * 0.7
    matched = {error: float(photometric_loss(left, darker, _constant(SHIFT + error)).loss) for error in (-1, 0, 1)}
    unmatched = float(photometric_loss(left, darker, _constant(SHIFT), exposure=False).loss)
    assert matched[0] < 1.1 * equal + 1e-6 and matched[0] < 0.1 * min(matched[-1], matched[1]), (equal, matched)
    assert unmatched > 10 * matched[0], (unmatched, matched)


def _occluding_scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, slice]:
    """A background at disparity 2 behind a foreground band at disparity 8 (columns 24..35 of
    the left view): left and right views, both views' true disparities, and the band of left
    columns (18..23) whose background the foreground hides from the right camera."""
    background, foreground, start, stop = 2, 8, 24, 36
    rng = np.random.default_rng(5)
    far = cv2.GaussianBlur(rng.integers(0, 256, (HEIGHT, WIDTH + 16, 3), dtype=np.uint8), (3, 3), 0)
    near = cv2.GaussianBlur(rng.integers(0, 256, (HEIGHT, WIDTH + 16, 3), dtype=np.uint8), (3, 3), 0)
    left, right = far[:, 8:8 + WIDTH].copy(), far[:, 8 + background:8 + background + WIDTH].copy()
    left[:, start:stop] = near[:, start:stop]
    right[:, start - foreground:stop - foreground] = near[:, start:stop]
    disparity, right_disparity = _constant(background), _constant(background)
    disparity[..., start:stop] = foreground
    right_disparity[..., start - foreground:stop - foreground] = foreground
    return unit_view(left), unit_view(right), disparity, right_disparity, slice(start - (foreground - background), start)


def test_occluded_band_is_out_of_the_mask_and_its_warp_error_carries_no_gradient():
    left, right, disparity, right_disparity, band = _occluding_scene()
    visible = visible_in_right(disparity)[0, 0]
    assert not visible[:, band].any()
    assert visible[:, :band.start].all() and visible[:, band.stop:].all()
    consistent = left_right_consistent(disparity, right_disparity, threshold=1.0)[0, 0]
    assert not consistent[:, band].any() and consistent[:, band.stop:].all()
    for right_view in (None, right_disparity):
        estimate = disparity.clone().requires_grad_()
        result = photometric_loss(left, right, estimate, right_disparity=right_view)
        assert not result.mask[0, 0][:, band].any()
        result.loss.backward()
        # SSIM's 3x3 window reaches one column into the band from each side.
        assert (estimate.grad[0][:, band.start + 1:band.stop - 1] == 0).all()
        assert result.loss.item() < 0.05


def test_automask_drops_pixels_the_unwarped_right_view_explains():
    left, _ = _shifted_pair()
    # Identical views: the identity explains every pixel, so no warp error counts.
    result = photometric_loss(left, left, _constant(1.0))
    assert not result.mask.any()
    assert photometric_loss(left, left, _constant(1.0), automask=False).mask.any()


# Smoothness --------------------------------------------------------------------------------------

def test_smoothness_is_zero_on_a_constant_disparity_and_cheaper_at_image_edges():
    image = torch.full((1, 3, HEIGHT, WIDTH), 0.5)
    assert float(smoothness_loss(_constant(7.0), image)) == 0
    step = _constant(4.0)
    step[..., WIDTH // 2:] = 12.0
    edged = image.clone()
    edged[..., WIDTH // 2:] = 1.0  # an image edge where the disparity steps
    assert float(smoothness_loss(step, edged)) < 0.8 * float(smoothness_loss(step, image))
    # Scale-free: the disparity is divided by its mean.
    torch.testing.assert_close(smoothness_loss(step * 3, image), smoothness_loss(step, image))


# Distillation ------------------------------------------------------------------------------------

def _teacher() -> TeacherAnswer:
    disparity = torch.linspace(0, 30, HEIGHT * WIDTH).view(1, HEIGHT, WIDTH)
    entropy = torch.full((1, HEIGHT, WIDTH), 0.2)
    entropy[..., : WIDTH // 2] = 2.0  # the left half unconfident
    # Each scale its own answer, as a network's coarse outputs differ from its finest.
    return TeacherAnswer(disparities=tuple(disparity + offset for offset in (3.0, 2.0, 1.0, 0.0)), entropy=entropy)


def test_distillation_is_zero_at_the_teacher_and_counts_confident_pixels_only():
    teacher = _teacher()
    finest = teacher.disparities[-1]
    confident = teacher.confident(max_entropy=1.0)
    assert float(distillation_loss(finest, finest, confident)) == 0
    moved = finest.clone()
    moved[..., : WIDTH // 2] += 5  # only where the teacher is unconfident
    assert float(distillation_loss(moved, finest, confident)) == 0
    everywhere = distillation_loss(moved, finest, teacher.confident(max_entropy=3.0))
    assert float(everywhere) > 0
    # Across the network's outputs, with the supervised loss's weights, each output against the
    # teacher's at its scale: here only the finest is off.
    _, terms = SelfSupervisedLoss(photometric=0.0, smoothness=0.0, max_entropy=3.0)(
        [*teacher.disparities[:3], moved], moved, moved, teacher=teacher)
    assert terms.distillation == pytest.approx(SCALE_WEIGHTS[-1] * float(everywhere))


def test_distillation_steps_pin_the_student_to_the_teachers_confident_answer():
    teacher = _teacher()
    noise = torch.randn(teacher.entropy.shape, generator=torch.Generator().manual_seed(0))
    starts = [target + noise for target in teacher.disparities]
    students = [torch.nn.Parameter(start.clone()) for start in starts]
    # Smooth-L1 is a mean over the confident half: these rates halve each scale's error each step.
    optimiser = torch.optim.SGD([{"params": [student], "lr": HEIGHT * WIDTH / 4 / weight}
                                 for student, weight in zip(students, SCALE_WEIGHTS)])
    loss_fn = SelfSupervisedLoss(photometric=0.0, smoothness=0.0, distillation=1.0, max_entropy=1.0)
    images = torch.rand(1, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(1))
    for _ in range(25):
        optimiser.zero_grad()
        total, terms = loss_fn(students, images, images, teacher=teacher)
        total.backward()
        optimiser.step()
    confident = slice(WIDTH // 2, None)
    for student, start, target in zip(students, starts, teacher.disparities):
        torch.testing.assert_close(student.detach()[..., confident], target[..., confident], atol=1e-3, rtol=0)
        torch.testing.assert_close(student.detach()[..., : WIDTH // 2], start[..., : WIDTH // 2])
    assert terms.distillation < 1e-6 and terms.total == pytest.approx(terms.distillation)
    # Started at the teacher, the student does not move.
    at_teacher = [torch.nn.Parameter(target.clone()) for target in teacher.disparities]
    total, _ = loss_fn(at_teacher, images, images, teacher=teacher)
    total.backward()
    assert total.item() == 0 and all((student.grad == 0).all() for student in at_teacher)


def test_a_student_equal_to_its_teacher_is_at_zero_distillation_at_every_scale():
    torch.manual_seed(0)
    network = HSMNet().eval()
    left, right = (unit_view(view) for view in textured_pair(128, 128, shift=10, seed=2))
    teacher = teacher_answer(network, left, right, max_disparity=128)
    assert len(teacher.disparities) == len(SCALE_WEIGHTS)
    predictions = network(left, right, max_disparity=128)
    for prediction, target in zip(predictions, teacher.disparities):
        torch.testing.assert_close(prediction, target, atol=0, rtol=0)
    _, terms = SelfSupervisedLoss(photometric=0.0, smoothness=0.0, max_entropy=10.0)(predictions, left, right,
                                                                                     teacher=teacher)
    assert terms.distillation == 0


def test_loss_on_the_network_outputs_backpropagates_with_every_term():
    torch.manual_seed(0)
    network, teacher_network = HSMNet().eval(), HSMNet().eval()  # two draws of the weights
    left, right = (unit_view(view) for view in textured_pair(128, 128, shift=10, seed=2))
    teacher = teacher_answer(teacher_network, left, right, max_disparity=128)
    assert all(disparity.shape == teacher.entropy.shape == (1, 128, 128) for disparity in teacher.disparities)
    predictions = network(left, right, max_disparity=128)
    total, terms = SelfSupervisedLoss(max_entropy=10.0)(predictions, left, right, teacher=teacher)
    total.backward()
    gradients = [parameter.grad for parameter in network.parameters() if parameter.grad is not None]
    assert gradients and all(torch.isfinite(gradient).all() for gradient in gradients)
    assert terms.photometric > 0 and terms.smoothness > 0 and terms.distillation > 0 and 0 <= terms.counted_fraction <= 1
    with pytest.raises(ValueError, match="distillation weight 1.0 needs a teacher"):
        SelfSupervisedLoss()(predictions, left, right)
    with pytest.raises(ValueError, match="smoothness weight must be >= 0, got -1"):
        SelfSupervisedLoss(smoothness=-1)


# Unlabeled pairs ---------------------------------------------------------------------------------

def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]))


@pytest.fixture
def no_ground_truth_opened(monkeypatch):
    """Fails the test on any open or cv2/numpy read of a path with 'disp' in its name."""
    def guard(read):
        def guarded(path, *args, **kwargs):
            assert "disp" not in Path(str(path)).name, f"opened ground truth {path}"
            return read(path, *args, **kwargs)
        return guarded

    monkeypatch.setattr(builtins, "open", guard(builtins.open))
    monkeypatch.setattr(cv2, "imread", guard(cv2.imread))
    monkeypatch.setattr(np, "load", guard(np.load))


def test_folder_pairs_never_open_the_ground_truth(tmp_path, no_ground_truth_opened):
    left, right = textured_pair(12, 16, shift=2)
    for stem in ("a", "b"):
        _write_rgb(tmp_path / "left" / f"{stem}.png", left)
        _write_rgb(tmp_path / "right" / f"{stem}.png", right)
    _write_rgb(tmp_path / "left" / "c.png", left)  # no right view: not a pair
    (tmp_path / "disparity").mkdir()
    for stem in ("a", "b"):
        (tmp_path / "disparity" / f"{stem}.pfm").write_bytes(b"garbage")
    pairs = list(unlabeled_pairs(tmp_path))
    assert [pair.name for pair in pairs] == ["a", "b"]
    np.testing.assert_array_equal(pairs[0].left, left)
    np.testing.assert_array_equal(pairs[1].right, right)
    # Without the disparity folder it is a plain pair folder, read the same way.
    for path in (tmp_path / "disparity").iterdir():
        path.unlink()
    (tmp_path / "disparity").rmdir()
    assert [pair.name for pair in unlabeled_pairs(tmp_path, max_pairs=1)] == ["a"]


def test_kitti_and_middlebury_pairs_never_open_the_ground_truth(tmp_path, no_ground_truth_opened):
    left, right = textured_pair(12, 16, shift=2)
    kitti = tmp_path / "kitti" / "training"
    for name in ("000000_10.png", "000000_11.png"):
        _write_rgb(kitti / "image_2" / name, left)
        _write_rgb(kitti / "image_3" / name, right)
    (kitti / "disp_occ_0").mkdir()
    (kitti / "disp_occ_0" / "000000_10.png").write_bytes(b"garbage")
    assert [pair.name for pair in unlabeled_pairs(tmp_path / "kitti")] == ["000000_10", "000000_11"]
    scene = tmp_path / "Motorcycle"
    _write_rgb(scene / "im0.png", left)
    _write_rgb(scene / "im1.png", right)
    (scene / "disp0GT.pfm").write_bytes(b"garbage")
    (scene / "calib.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\ncam1=[1 0 0; 0 1 0; 0 0 1]\ndoffs=0\n"
                                     "baseline=1\nwidth=16\nheight=12\nndisp=64\n")
    pair, = unlabeled_pairs(scene)
    assert pair.name == "Motorcycle" and pair.max_disparity == 64


def test_bag_pairs_need_no_ground_truth_topic(tmp_path):
    from hsm_ros.messages import BagReader, BagWriter

    sample = Path(__file__).resolve().parents[1] / "bags" / "sample"
    with BagReader(sample) as reader, BagWriter(tmp_path / "unlabeled") as writer:
        for message in reader.messages():
            if message.topic != "/ground_truth/disparity":
                writer.write(message.topic, message.decode(), message.log_time_ns)
    labelled = list(unlabeled_pairs(sample, max_pairs=2))
    unlabeled = list(unlabeled_pairs(tmp_path / "unlabeled", max_pairs=2))
    assert len(unlabeled) == 2 and [pair.name for pair in unlabeled] == [pair.name for pair in labelled]
    np.testing.assert_array_equal(unlabeled[1].left, labelled[1].left)
    assert unlabeled[0].focal_length > 0 and unlabeled[0].baseline > 0


def test_pair_readers_cover_every_dataset_format_in_order(tmp_path):
    assert tuple(READERS) == FORMATS
    (tmp_path / "left").mkdir()
    with pytest.raises(DatasetError, match="no stereo pairs; looked for\n  - a folder: left/NAME.png, right/NAME.png"):
        unlabeled_pairs(tmp_path)
