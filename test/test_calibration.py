"""Accuracy tables: the file format, the tie to one weights file, and their measurement."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hsm_ros.anytime.calibration import AccuracyTable, AccuracyTableError, file_sha256, find_table, table_path
from hsm_ros.bench import accuracy
from hsm_ros.choices import DEFAULT_MAX_DISPARITY
from hsm_ros.cli.bench import main
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS
from hsm_ros.inference.matcher import StereoMatcher

ENTRIES = {(1.0, 1): 60.0, (1.0, 3): 5.0, (0.5, 3): 15.0}


@pytest.fixture()
def weights(tmp_path):
    path = tmp_path / "rig.pt"
    path.write_bytes(b"some weights")
    return path


def test_a_table_lives_beside_its_weights_and_round_trips(weights):
    assert table_path(weights) == weights.parent / "rig.accuracy.json"
    assert find_table(weights) is None
    table = AccuracyTable(weights_sha256=file_sha256(weights), metric="bad4", errors={128: ENTRIES, 512: {
        (1.0, 3): 9.0}}, inputs="a test", command="hsm_bench accuracy --calibrate")
    table.save(table_path(weights))
    assert find_table(weights) == table
    # The nearest calibrated range by ratio: 200 px is nearer 128 than 512.
    assert table.errors_for(200) == ENTRIES and table.errors_for(400) == {(1.0, 3): 9.0}


def test_a_table_of_other_weights_is_refused(weights):
    AccuracyTable(weights_sha256=file_sha256(weights), metric="bad4", errors={128: ENTRIES}).save(table_path(weights))
    weights.write_bytes(b"retrained")
    with pytest.raises(AccuracyTableError, match="measured for other weights.*--calibrate --weights"):
        find_table(weights)


@pytest.mark.parametrize(("document", "message"), [
    ("not json", "not JSON"),
    ({"format": "something else"}, "not an accuracy table"),
    ({"format": "hsm_ros accuracy table 1", "metric": "bad4", "weights_sha256": "x"}, "malformed.*search_ranges"),
    ({"format": "hsm_ros accuracy table 1", "metric": "bad4", "weights_sha256": "x",
      "search_ranges": {"128": [{"scale": 2.0, "stage": 1, "bad4": 1.0}]}}, "scale 2.0"),
    ({"format": "hsm_ros accuracy table 1", "metric": "bad4", "weights_sha256": "x",
      "search_ranges": {"128": [{"scale": 1.0, "stage": 1, "bad4": float("nan")}]}}, "finite"),
    ({"format": "hsm_ros accuracy table 1", "metric": "sharpness", "weights_sha256": "x",
      "search_ranges": {"128": []}}, "metric must be one of"),
])
def test_a_file_that_is_not_a_table_is_an_error_naming_it(weights, document, message):
    path = table_path(weights)
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    with pytest.raises(AccuracyTableError, match=message) as error:
        find_table(weights)
    assert str(path) in str(error.value)


def test_the_shipped_weights_ship_their_table():
    table = find_table(DEFAULT_WEIGHTS)  # checks the SHA-256 against the shipped weights
    assert table is not None and table.metric == "bad4"
    entries = table.errors_for(DEFAULT_MAX_DISPARITY)
    assert set(entries) == {(scale, stage) for scale in (1.0, 0.5, 0.25) for stage in (1, 2, 3)}
    # Finer stages are better at each scale, and full scale is the best at stage 3.
    for scale in (1.0, 0.5, 0.25):
        assert entries[(scale, 1)] > entries[(scale, 2)] > entries[(scale, 3)]
    assert min(entries, key=entries.get) == (1.0, 3)


def test_calibrate_scores_each_scale_as_hsm_bench_accuracy_does(tmp_path, capsys):
    output = tmp_path / "table.json"
    assert main(["accuracy", "--calibrate", "--sizes", "256x128", "--search-ranges", "64", "--frames", "1",
                 "--output", str(output)]) == 0
    assert f"wrote {output}" in capsys.readouterr().out
    table = AccuracyTable.load(output, weights=DEFAULT_WEIGHTS)
    assert set(table.errors) == {64} and len(table.errors[64]) == 9
    # Each entry is the mean over the calibration frames of score() with the matcher at that scale
    # and at precision auto, which hsm_bench accuracy runs.
    frames = accuracy.calibration_frames(size=(256, 128), search_range=64, frames=1)
    matcher = StereoMatcher(max_disparity=64, scale=0.5, precision="auto")
    expected = np.mean([accuracy.score([frame], matcher, benchmark=benchmark, sgbm=False)["stage 2"]["bad4"]
                        for frame, benchmark in frames])
    assert table.errors[64][(0.5, 2)] == pytest.approx(expected)
    assert len(frames) == 3, "one driving, one layered scene and motorcycle (its 60 px fit in 64)"


def test_calibrate_needs_one_size(capsys):
    assert main(["accuracy", "--calibrate", "--sizes", "256x128", "320x192"]) == 1
    assert "one --sizes" in capsys.readouterr().err


def test_calibrate_on_the_users_own_frames(tmp_path, capsys):
    """--dataset: the table comes from the given pairs alone, each entry score() over them."""
    frame = accuracy.scene_frames("driving", 256, 128, largest_disparity=50, count=1, seed=3)[0]
    for folder, image in (("left", frame.left), ("right", frame.right)):
        (tmp_path / "own" / folder).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "own" / folder / "a.png"), image[:, :, ::-1])
    (tmp_path / "own" / "disparity").mkdir()
    np.save(tmp_path / "own" / "disparity" / "a.npy", frame.ground_truth)
    output = tmp_path / "table.json"
    assert main(["accuracy", "--calibrate", "--dataset", str(tmp_path / "own"), "--search-ranges", "64",
                 "--sizes", "256x128", "--frames", "1", "--output", str(output)]) == 0  # sizes, frames: unused
    table = AccuracyTable.load(output, weights=DEFAULT_WEIGHTS)
    assert table.inputs.startswith(f"1 pairs of {tmp_path / 'own'} at every search range")
    [(own, benchmark)] = accuracy.dataset_frames([str(tmp_path / "own")])
    # At precision auto, as hsm_bench accuracy runs the matcher.
    expected = accuracy.score([own], StereoMatcher(max_disparity=64, scale=0.5, precision="auto"), benchmark=benchmark,
                              sgbm=False)
    assert table.errors[64][(0.5, 3)] == pytest.approx(expected["stage 3"]["bad4"])
    assert main(["accuracy", "--calibrate", "--dataset", str(tmp_path / "nothing")]) == 1
    assert "nothing" in capsys.readouterr().err
