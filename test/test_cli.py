"""hsm_disparity on real image files, in process and as the installed executable."""

from __future__ import annotations

import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import textured_pair

from hsm_ros.cli.disparity import main
from hsm_ros.evaluation.visualize import BAR_HEIGHT, colorize_disparity, scene_max_disparity, with_colour_bar
from hsm_ros.inference.matcher import StereoMatcher


@pytest.fixture()
def pair_files(tmp_path: Path) -> tuple[Path, Path]:
    left, right = textured_pair(96, 160, shift=8)
    cv2.imwrite(str(tmp_path / "left.png"), left)
    cv2.imwrite(str(tmp_path / "right.png"), right)
    return tmp_path / "left.png", tmp_path / "right.png"


def test_writes_one_npy_and_png_per_stage(pair_files, tmp_path, reference_dir, capsys):
    left, right = pair_files
    out = tmp_path / "out"
    # precision: any (the files, dtypes, shapes and printed bin spacings are compared)
    code = main([str(left), str(right), "--out", str(out), "--weights", str(reference_dir / "random_official.tar"),
                 "--max-disparity", "128", "--stages", "2"])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["stage_1.npy", "stage_1.png", "stage_2.npy", "stage_2.png"]
    for stage in (1, 2):
        disparity = np.load(out / f"stage_{stage}.npy")
        assert disparity.dtype == np.float32 and disparity.shape == (96, 160)
        assert cv2.imread(str(out / f"stage_{stage}.png")).shape == (96 + BAR_HEIGHT, 160, 3)  # the colour bar under it
    printed = capsys.readouterr().out
    assert "colours 0-" in printed and "px (the finest stage's 99th percentile" in printed
    assert "1/32" in printed and "1/16" in printed and "1/8" not in printed


def test_cli_matches_library(pair_files, tmp_path, reference_dir):
    left, right = pair_files
    main([str(left), str(right), "--out", str(tmp_path / "out"), "--weights",
          str(reference_dir / "random_official.tar"), "--max-disparity", "128", "--stages", "1", "--precision", "fp32"])
    matcher = StereoMatcher(weights=reference_dir / "random_official.tar", max_disparity=128, precision="fp32")
    expected = next(matcher.stages(cv2.imread(str(left)), cv2.imread(str(right)), channel_order="bgr"))
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "stage_1.npy"), expected.disparity)


def test_cli_eager_backend_is_the_trained_network(pair_files, tmp_path):
    left, right = pair_files
    for backend in ("eager", "fast"):
        assert main([str(left), str(right), "--out", str(tmp_path / backend), "--max-disparity", "128",
                     "--stages", "1", "--backend", backend, "--precision", "fp32"]) == 0
    eager, fast = (np.load(tmp_path / backend / "stage_1.npy") for backend in ("eager", "fast"))
    matcher = StereoMatcher(max_disparity=128, backend="eager", precision="fp32")
    expected = next(matcher.stages(cv2.imread(str(left)), cv2.imread(str(right)), channel_order="bgr"))
    np.testing.assert_array_equal(eager, expected.disparity)
    assert np.abs(fast - eager).max() < 5e-3


def _fails(argv: list[str], capsys) -> str:
    assert main(argv) == 1  # precision: any (error paths: the status and message are compared)
    error = capsys.readouterr().err.strip()
    assert error.startswith("hsm_disparity: error:") and "\n" not in error, error
    return error


def test_unreadable_and_non_image_files(pair_files, tmp_path, capsys):
    left, _ = pair_files
    (tmp_path / "notes.png").write_text("not an image")
    assert "cannot read image" in _fails([str(left), str(tmp_path / "absent.png"), "--out", str(tmp_path / "o"),
                                          "--random-weights"], capsys)
    assert "cannot read image" in _fails([str(left), str(tmp_path / "notes.png"), "--out", str(tmp_path / "o"),
                                          "--random-weights"], capsys)
    # --out naming a file (the left image, say): said in words, not "[Errno 17] File exists".
    said = _fails([str(left), str(left), "--out", str(left), "--random-weights"], capsys)
    assert f"--out {left} is a file: give a folder for the stage files" in said and "Errno" not in said


def test_different_sizes(pair_files, tmp_path, capsys):
    left, _ = pair_files
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((50, 50, 3), np.uint8))
    assert "differ in size" in _fails([str(left), str(tmp_path / "small.png"), "--out", str(tmp_path / "o"),
                                       "--random-weights"], capsys)


def test_bad_checkpoint(pair_files, tmp_path, capsys):
    left, right = pair_files
    (tmp_path / "bad.pt").write_bytes(b"\x00" * 100)
    assert "bad.pt" in _fails([str(left), str(right), "--out", str(tmp_path / "o"), "--weights",
                               str(tmp_path / "bad.pt")], capsys)


def test_missing_shipped_weights_are_said_plainly(pair_files, tmp_path, capsys, monkeypatch):
    import hsm_ros.inference.checkpoint

    monkeypatch.setattr(hsm_ros.inference.checkpoint, "DEFAULT_WEIGHTS", tmp_path / "absent" / "hsm_ros_default.pt")
    left, right = pair_files
    error = _fails([str(left), str(right), "--out", str(tmp_path / "o")], capsys)
    assert "shipped weights" in error and "missing from this installation" in error and "absent" in error


def test_installed_executable(pair_files, tmp_path):
    executable = shutil.which("hsm_disparity", path=str(Path(sys.executable).parent))
    assert executable, "hsm_disparity is not installed next to this Python (pip install -e .)"
    left, right = pair_files
    done = subprocess.run([executable, str(left), str(right), "--out", str(tmp_path / "o"), "--random-weights",
                           "--max-disparity", "64", "--stages", "1"],  # precision: any (a message and a shape)
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "random weights" in done.stderr
    assert np.load(tmp_path / "o" / "stage_1.npy").shape == (96, 160)


def test_a_search_range_outside_the_validated_ones_is_said_once_in_the_tools_words(pair_files, tmp_path, capsys,
                                                                                   random_network):
    from hsm_ros.inference.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "rig.pt", random_network, metadata={"validated_search_ranges": [128]})
    left, right = pair_files
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a Python warning fails the run
        assert main([str(left), str(right), "--out", str(tmp_path / "o"), "--weights", str(tmp_path / "rig.pt"),
                     "--max-disparity", "256", "--stages", "1"]) == 0  # precision: any (the warning is compared)
    error = capsys.readouterr().err
    assert error.count("hsm_disparity: warning: ") == 1 and "validated at 128 px only" in error


@pytest.mark.parametrize("tool", ["disparity", "evaluate", "export", "process", "make_bag"])
@pytest.mark.parametrize(("option", "value"), [("--max-disparity", "0"), ("--scale", "-0.5"), ("--max-disparity", "nan")])
def test_a_non_positive_range_or_scale_is_a_usage_error_in_every_tool(tool, option, value, capsys):
    """Exit 2 with the option named, as argparse's other refusals (a bad value used to be exit 1,
    found only when the matcher was built)."""
    import importlib

    module = importlib.import_module(f"hsm_ros.cli.{tool}")
    if option == "--scale" and tool == "make_bag":
        pytest.skip("hsm_make_bag has no --scale")
    positional = {"disparity": ["left.png", "right.png"], "evaluate": ["skimage:motorcycle"], "export": [],
                  "process": ["in.mcap", "--out", "out"], "make_bag": ["out"]}[tool]
    with pytest.raises(SystemExit) as stopped:
        module.build_parser().parse_args([*positional, option, value, *(["--size", "64x64"] if tool == "export" else [])])
    assert stopped.value.code == 2
    assert f"argument {option}: must be positive, got {value}" in capsys.readouterr().err


def test_the_pictures_scale_to_the_scene_and_carry_their_scale():
    """A 7-60 px scene searched at 256 px: its colours span the whole map (bug caught: a scale
    fixed to the search range, a washed-out blue picture), and the bar says the range."""
    disparity = np.tile(np.linspace(7, 60, 200, dtype=np.float32), (50, 1))
    top = scene_max_disparity(disparity)
    assert 59 < top <= 60
    turbo = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_TURBO)[0]
    picture = colorize_disparity(disparity, top)
    np.testing.assert_array_equal(picture[0, -1], turbo[1], err_msg="the scene's far end is the hot end")
    barred = with_colour_bar(picture, top)
    assert barred.shape == (50 + BAR_HEIGHT, 200, 3)
    np.testing.assert_array_equal(barred[50, 0], turbo[0])
    np.testing.assert_array_equal(barred[50, -1], turbo[1])
    assert scene_max_disparity(np.full((4, 4), np.inf, np.float32)) == 1.0, "nothing valid: a 1 px scale"
