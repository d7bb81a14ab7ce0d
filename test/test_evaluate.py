"""hsm_eval on the committed sample bag: report files, every method, consistent numbers."""

import json
from pathlib import Path

import numpy as np

from hsm_ros.cli.evaluate import main
from hsm_ros.datasets.bags import evaluation_frames
from hsm_ros.evaluation.metrics import disparity_metrics
from hsm_ros.evaluation.sgbm import sgbm_disparity

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"


def test_report_figures_and_consistency(tmp_path, reference_dir, capsys):
    out = tmp_path / "eval"
    # precision: any (the report's files, orderings and methods are compared: they hold at every precision)
    code = main([str(SAMPLE), "--out", str(out), "--weights", str(reference_dir / "random_official.tar"),
                 "--max-disparity", "96", "--frames", "2", "--sgbm"])
    assert code == 0
    assert {p.name for p in out.iterdir()} == {"report.json", "report.md", "first_frame.png", "errors_by_range.png"}
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == 2 and list(report["methods"]) == ["stage 1", "stage 2", "stage 3", "SGBM2"]
    for method in report["methods"].values():
        metrics = method["all"]
        assert 100 >= metrics["bad1"] >= metrics["bad2"] >= metrics["bad4"] >= 0
        assert metrics["A50"] <= metrics["A90"] <= metrics["A95"] <= metrics["A99"]
        assert set(method["ranges"]) == {"0-25 m", "25-60 m", "60-115 m"}
    assert report["methods"]["SGBM2"]["all"]["density"] < 100  # SGBM leaves pixels unmatched
    assert "| SGBM2 |" in (out / "report.md").read_text() and "| stage 3 |" in capsys.readouterr().out


def test_sgbm_is_a_real_anchor_on_the_synthetic_scene():
    frame = next(evaluation_frames(SAMPLE))
    disparity = sgbm_disparity(frame.left, frame.right, max_disparity=96, channel_order="rgb")
    metrics = disparity_metrics(disparity, frame.ground_truth, np.isfinite(disparity))
    assert metrics["bad4"] < 25, metrics  # where SGBM answers, it is mostly right


def test_bad_bag(tmp_path, capsys):
    assert main([str(tmp_path / "absent"), "--random-weights", "--out", str(tmp_path / "eval")]) == 1  # precision: any (an error path)
    assert "no such bag" in capsys.readouterr().err


def test_without_a_hint_the_search_range_is_the_products_default(tmp_path, capsys):
    """A bag gives no search-range hint: hsm_eval then scores at what hsm_node runs by default."""
    from hsm_ros.choices import DEFAULT_MAX_DISPARITY

    out = tmp_path / "eval"
    # precision: any (the search range is compared)
    assert main([str(SAMPLE), "--out", str(out), "--random-weights", "--frames", "1"]) == 0
    assert json.loads((out / "report.json").read_text())["max_disparity"] == DEFAULT_MAX_DISPARITY == 256


def test_a_report_already_there_is_kept_unless_overwrite_is_given(tmp_path, capsys):
    """Bug caught: a second hsm_eval into the same --out silently replacing the first report."""
    out = tmp_path / "eval"
    # precision: fp32 (the two reports are compared)
    assert main([str(SAMPLE), "--out", str(out), "--random-weights", "--frames", "1", "--precision", "fp32"]) == 0
    first = (out / "report.json").read_text()
    capsys.readouterr()
    assert main([str(SAMPLE), "--out", str(out), "--random-weights", "--frames", "1", "--max-disparity", "64",
                 "--precision", "fp32"]) == 1
    assert (f"hsm_eval: error: {out} already holds report.json (replace it with --overwrite, or give another --out)"
            in capsys.readouterr().err)
    assert (out / "report.json").read_text() == first
    assert main([str(SAMPLE), "--out", str(out), "--random-weights", "--frames", "1", "--max-disparity", "64",
                 "--precision", "fp32", "--overwrite"]) == 0
    assert (out / "report.json").read_text() != first
