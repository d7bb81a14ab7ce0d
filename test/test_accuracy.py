"""hsm_bench accuracy: the per-stage scores and the motorcycle strips by height."""

import dataclasses

import numpy as np
import pytest

from hsm_ros.bench import accuracy
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, Weights
from hsm_ros.inference.matcher import StereoMatcher

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no weights shipped yet")


@pytest.fixture(scope="module")
def crop():
    """A 200x300 corner of the motorcycle pair, so the network runs on 256x320 inputs."""
    frame = accuracy.motorcycle()
    window = (slice(150, 350), slice(300, 600))
    return dataclasses.replace(frame, name="corner", **{key: np.ascontiguousarray(getattr(frame, key)[window])
                                                        for key in ("left", "right", "ground_truth")})


def test_a_strip_as_tall_as_the_image_scores_like_the_image(crop):
    matcher = StereoMatcher(max_disparity=128, precision="fp32")
    whole = accuracy.score([crop], matcher, benchmark="middlebury")
    strips = accuracy.strip_scores(crop, matcher, heights=[200, 130], benchmark="middlebury")
    assert set(strips) == {"200", "130"}
    for stage in ("stage 1", "stage 2", "stage 3", "SGBM2"):
        assert strips["200"][stage] == pytest.approx(whole[stage])
    # Two different 130-row strips: their mean is not the whole image's score.
    assert strips["130"]["stage 3"] != pytest.approx(whole["stage 3"])
    table = accuracy.format_table({"motorcycle": whole, "motorcycle_strips": strips})
    assert "| 130 |" in table and "| 200 |" in table


def test_strips_taller_than_the_image_are_refused(crop):
    with pytest.raises(ValueError, match=r"\[1, 200\].*\[201, 0\]"):
        accuracy.strip_scores(crop, StereoMatcher(max_disparity=128), heights=[201, 0, 100])


def test_hsm_bench_and_hsm_eval_give_a_pair_the_same_scores(crop, tmp_path):
    from hsm_ros.datasets import Dataset
    from hsm_ros.evaluation.report import evaluate

    class OnePair(Dataset):
        format, benchmark, layout = "one pair", "middlebury", "-"

        @classmethod
        def recognises(cls, path):
            return False

        def frames(self, *, max_frames=None):
            yield crop

    matcher = StereoMatcher(max_disparity=128, precision="fp32")
    bench = accuracy.score([crop], matcher, benchmark="middlebury")
    report = evaluate(OnePair(tmp_path), matcher=matcher, out=tmp_path / "eval", sgbm=True)
    for method in ("stage 1", "stage 3", "SGBM2"):
        for key in accuracy.COLUMNS:
            assert bench[method][key] == pytest.approx(report["methods"][method]["all"][key]), (method, key)


def test_the_range_matrix_scores_every_cell_whose_range_covers_the_row(tmp_path):
    report = accuracy.range_matrix(Weights.load(DEFAULT_WEIGHTS), sizes=[(256, 128)], search_ranges=[128, 192], frames=1,
                                   motorcycle_row=False, progress=False)
    rows = report["rows"]
    assert [row["kind"] for row in rows] == ["driving", "driving", "layered", "layered"]
    assert report["columns"] == ["128", "192", "defaults"]
    for row in rows:
        assert f"disparities to {row['largest_disparity']:.0f} px" in row["name"]
        for column, cell in row["cells"].items():
            if column == "defaults":
                assert cell is not None
            else:
                assert (cell is None) == (int(column) < row["largest_disparity"]), (row["name"], column)
                if cell is not None:
                    assert set(cell) == {"stage 1", "stage 2", "stage 3", "SGBM2"}
    assert any(cell is None for row in rows for cell in row["cells"].values()), "no row exceeded a range"
    tables = accuracy.format_matrix_report(report)
    assert "| target (stage-3 bad-4) | met |" in tables and "not measured" in tables  # no 1536x1024 row
    accuracy.plot_matrix(report, tmp_path / "matrix.png")
    assert (tmp_path / "matrix.png").stat().st_size > 1000


def test_a_dataset_row_scores_its_frames_as_hsm_eval_would(crop, tmp_path):
    """``hsm_bench accuracy --search-ranges 128 --sizes --dataset FOLDER``: one row for the folder,
    its frames scored with its benchmark's metrics (generic for a plain folder), no synthetic rows."""
    import cv2

    from hsm_ros.cli.bench import main as hsm_bench

    for side in ("left", "right", "disparity"):
        (tmp_path / "real" / side).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "real" / "left" / "corner.png"), crop.left[..., ::-1])
    cv2.imwrite(str(tmp_path / "real" / "right" / "corner.png"), crop.right[..., ::-1])
    np.save(tmp_path / "real" / "disparity" / "corner.npy", crop.ground_truth)
    assert hsm_bench(["accuracy", "--search-ranges", "128", "--sizes", "--dataset", str(tmp_path / "real"),
                      "--json", str(tmp_path / "real.json")]) == 0
    import json

    report = json.loads((tmp_path / "real.json").read_text())
    rows = report["rows"]
    assert [row["kind"] for row in rows] == ["dataset", "middlebury"]  # the folder, then motorcycle
    assert rows[0]["name"].startswith("real (1 pairs, 300x200-300x200)") and rows[0]["benchmark"] == "generic"
    # hsm_bench accuracy runs the matcher at precision auto (and has no --precision).
    expected = accuracy.score([crop], StereoMatcher(max_disparity=128, precision="auto"), benchmark="generic")
    for method in ("stage 3", "SGBM2"):
        assert rows[0]["cells"]["128"][method] == pytest.approx(expected[method], abs=1e-3), method
    assert hsm_bench(["accuracy", "--dataset", str(tmp_path / "real")]) == 1  # needs --search-ranges
