"""hsm_train --adapt: self-supervised fine-tuning on a tiny unlabeled folder, in process (tiny
crops, a 128 px range, 2-3 steps)."""

from __future__ import annotations

import builtins
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hsm_ros.cli.train import main
from hsm_ros.datasets import Pair
from hsm_ros.datasets.synthetic import textured_pair
from hsm_ros.inference.checkpoint import load_checkpoint, load_training_state
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.training.augment import shared_chromatic
from hsm_ros.training.config import Augmentation
from hsm_ros.training.data import PairPool, save_pair

TINY = ["--iterations", "2", "--crop", "128x128", "--search-ranges", "128", "--validation-ranges", "128",
        "--validate-every", "2", "--validation-split", "0.34", "--batch-size", "1"]


@pytest.fixture(autouse=True)
def _two_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def folder(tmp_path) -> Path:
    """Three 192x128 unlabeled pairs (left/right PNGs) beside a disparity/ folder of ground truth."""
    root = tmp_path / "pairs"
    for index in range(3):
        left, right = textured_pair(128, 192, shift=4 + index, seed=index)
        for side, image in (("left", left), ("right", right)):
            (root / side).mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(root / side / f"f{index}.png"), np.ascontiguousarray(image[:, :, ::-1]))
        (root / "disparity").mkdir(exist_ok=True)
        np.save(root / "disparity" / f"f{index}.npy", np.full((128, 192), 4.0 + index, np.float32))
    return root


def test_a_short_adapt_run_checkpoints_resumes_and_exports_weights_the_matcher_loads(folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["--out", str(run), "--adapt", str(folder), *TINY]) == 0
    state = load_training_state(run / "last.pt")
    assert state["step"] == 2 and len(state["history"]["terms"]) == 2
    (step, scores), = state["history"]["photometric_validation"]
    assert step == 2 and set(scores) == {"128"} and 0 < scores["128"] < 1
    # Without ground truth the snapshot rule follows the photometric score.
    assert state["history"]["snapshot_scores"] == [(2, pytest.approx(scores["128"]))]
    assert (run / "curves.png").is_file()
    assert main(["--out", str(run), "--adapt", str(folder), *TINY, "--iterations", "3"]) == 0
    state = load_training_state(run / "last.pt")
    assert state["step"] == 3 and [segment["from_step"] for segment in state["history"]["segments"]] == [0, 2]
    _, metadata = load_checkpoint(run / "last.pt")
    assert metadata["batch_norm"] == "frozen" and metadata["adaptation"]["held_out_pairs"] == 1
    # A supervised run into the same directory is refused, naming what the directory holds.
    capsys.readouterr()
    assert main(["--out", str(run), "--dataset", str(folder), *TINY, "--iterations", "4"]) == 2
    assert "holds a self-supervised run, not a supervised one" in capsys.readouterr().err
    assert load_training_state(run / "last.pt")["step"] == 3
    assert main(["--out", str(run), "--export-weights", str(tmp_path / "adapted.pt")]) == 0
    left, right = textured_pair(128, 192, shift=4)
    # precision: any (only the stage and shape are compared)
    *_, final = StereoMatcher(weights=tmp_path / "adapted.pt", max_disparity=128).stages(left, right)
    assert final.stage == 3 and final.disparity.shape == (128, 192)


@pytest.fixture
def no_ground_truth_opened(monkeypatch):
    """Fails the test on any open or cv2/numpy read of a path under a 'disparity' folder."""
    def guard(read):
        def guarded(path, *args, **kwargs):
            assert "disparity" not in Path(str(path)).parts, f"opened ground truth {path}"
            return read(path, *args, **kwargs)
        return guarded

    monkeypatch.setattr(builtins, "open", guard(builtins.open))
    monkeypatch.setattr(cv2, "imread", guard(cv2.imread))
    monkeypatch.setattr(np, "load", guard(np.load))


def test_adapting_never_opens_the_ground_truth_beside_the_pairs(folder, tmp_path, no_ground_truth_opened):
    assert main(["--out", str(tmp_path / "run"), "--adapt", str(folder), *TINY]) == 0


def test_a_pair_keeps_its_match_under_the_shared_chromatic_augmentation():
    left, right = textured_pair(32, 48, shift=3)
    toned_left, toned_right = shared_chromatic(left, right, np.random.default_rng(1), Augmentation())
    np.testing.assert_allclose(toned_left[:, 3:], toned_right[:, :-3], atol=1e-4)


def test_both_views_are_cut_by_one_window(tmp_path):
    left, right = textured_pair(128, 256, shift=5)
    save_pair(tmp_path / "pair.npz", Pair(name="a", left=left, right=right))
    pool = PairPool([tmp_path / "pair.npz"], augmentation=Augmentation(chromatic=False))
    cut_left, cut_right, _ = pool[0, (128, 128), 128]
    np.testing.assert_allclose(cut_left[:, :, 5:], cut_right[:, :, :-5], atol=1e-6)


@pytest.mark.parametrize(("extra", "named"), [
    (["--pool", "POOL"], "--pool POOL"),
    (["--dataset", "{folder}"], "--dataset"),
    (["--exclude-occluded"], "--exclude-occluded"),
    (["--export-weights", "x.pt"], "--export-weights x.pt"),
    (["--distillation-weight", "-1"], "distillation weight must be >= 0, got -1"),
    (["--validation-split", "0"], "validation_split must be in (0, 1) when adapting (held-out pairs score every validation), got 0.0"),
])
def test_bad_adapt_combinations_are_refused_with_the_values(folder, tmp_path, capsys, extra, named):
    extra = [part.format(folder=folder) for part in extra]
    assert main(["--out", str(tmp_path / "run"), "--adapt", str(folder), *extra]) == 2
    assert named in capsys.readouterr().err


def test_an_adapt_path_without_pairs_is_refused_naming_it(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["--out", str(tmp_path / "run"), "--adapt", str(tmp_path / "empty")]) == 2
    assert f"--adapt {tmp_path / 'empty'}: no stereo pairs" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "run"), "--adapt", "skimage:motorcycle"]) == 2
    assert "accuracy yardstick" in capsys.readouterr().err


def test_a_run_beside_labelled_frames_takes_unlabeled_batches_at_their_share(folder, tmp_path):
    """``--unlabeled`` beside ``--dataset``: the steps drawn for the unlabeled share (by seed and
    step) train on the self-supervised loss with the starting weights as teacher, the others on
    the ground truth. Bug caught: the unlabeled share ignored (``_takes_unlabeled`` always
    False): no step would record self-supervised terms."""
    from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS

    unlabeled = tmp_path / "unlabeled"
    for side in ("left", "right"):
        (unlabeled / side).mkdir(parents=True)
        for path in sorted((folder / side).glob("*.png")):
            (unlabeled / side / path.name).write_bytes(path.read_bytes())
    run = tmp_path / "run"
    assert main(["--out", str(run), "--dataset", str(folder), "--unlabeled", str(unlabeled), "--unlabeled-weight", "3",
                 "--init-weights", str(DEFAULT_WEIGHTS), "--iterations", "4", "--crop", "128x128", "--search-ranges",
                 "128", "--validation-ranges", "128", "--validate-every", "4", "--validation-split", "0.34",
                 "--batch-size", "1"]) == 0
    state = load_training_state(run / "last.pt")
    share = 3 / (1 + 3)
    expected = [step + 1 for step in range(4) if np.random.default_rng([0, step]).uniform() < share]
    assert 0 < len(expected) < 4  # both kinds of step are in the run
    assert [step for step, _ in state["history"]["terms"]] == expected
    assert all(terms["distillation"] >= 0 and terms["photometric"] > 0 for _, terms in state["history"]["terms"])
    assert len(state["history"]["loss"]) == 4
    _, metadata = load_checkpoint(run / "last.pt")
    assert metadata["data"]["unlabeled_share"] == share and metadata["data"]["unlabeled"][0]["frames"] == 3


@pytest.mark.parametrize("extra, named", [
    (["--unlabeled-weight", "0"], "unlabeled_weight must be positive, got 0"),
    ([], "distils the starting weights: give init_weights"),
])
def test_bad_unlabeled_options_are_refused_with_the_values(folder, tmp_path, capsys, extra, named):
    code = main(["--out", str(tmp_path / "run"), "--dataset", str(folder), "--unlabeled", str(folder), *extra,
                 *(["--init-weights", str(tmp_path / "w.pt")] if extra else [])])
    assert code == 2 and named in capsys.readouterr().err


def test_the_curves_of_a_run_without_ground_truth_leave_no_axis_empty():
    """Bug caught: the photometric score on a second y axis beside a first one that holds nothing
    (a self-supervised run has no ground-truth series)."""
    from hsm_ros.training.curves import PHOTOMETRIC_VALIDATION, curves_figure

    history = {"loss": [(1, 0.5), (2, 0.4)], "validation": [], PHOTOMETRIC_VALIDATION: [(2, {"128": 0.2})]}
    figure = curves_figure(history)
    _, validation_axis = figure.axes[:2]
    assert len(figure.axes) == 2 and validation_axis.lines and "photometric" in validation_axis.get_ylabel()
