"""hsm_bench node end to end on a tiny frame: the report has every stage and sane numbers."""

import json
from pathlib import Path

import pytest
from conftest import requires_bf16

from hsm_ros.bench.node import matcher_alone
from hsm_ros.cli.bench import main
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS


def test_node_benchmark_report(tmp_path, reference_dir, capsys):
    report_path = tmp_path / "report.json"
    sample = Path(__file__).resolve().parents[1] / "bags" / "sample"
    code = main(["node", str(sample), "--weights", str(reference_dir / "random_official.tar"), "--frames", "2",
                 "--deadline-ms", "0", "1000", "--load", "0", "1", "--json", str(report_path)])
    assert code == 0
    report = json.loads(report_path.read_text())
    assert report["size"] == [240, 320] and report["frames"] == 2 and report["max_disparity"] == "node default"
    assert [(run["load"], run["deadline_ms"]) for run in report["runs"]] == [(0, 0.0), (0, 1000.0), (1, 0.0),
                                                                             (1, 1000.0)]
    node = report["runs"][0]
    assert node["lateness_ms"] is None and report["runs"][1]["lateness_ms"]["p99"] < 0, "1 s is plenty here"
    assert report["runs"][1]["miss_share"] == 0.0
    # The node's timeline adds up to what the subscriber measured for `disparity`.
    timeline = sum(node["timeline_ms"][step]["p50"] for step in node["timeline_ms"])
    assert all(node["timeline_ms"][step]["p50"] >= 0 for step in node["timeline_ms"])
    assert 0.5 * timeline < node["stages"]["3"]["p50"] * 1e3 < 2 * timeline
    assert node["frames_answered"] == 4 and node["frames_lost"] == 0  # 2 frames after 2 warm-up frames
    for stage in ("1", "2", "3"):
        matcher, through_dds = node["matcher"][stage]["p50"], node["stages"][stage]["p50"]
        assert 0 < matcher < 60 and 0 < through_dds < 60
    stage_times = [node["stages"][stage]["p50"] for stage in ("1", "2", "3")]
    assert stage_times == sorted(stage_times), "stages out of order"
    assert node["final_stage_share"]["3"] == 1.0
    # Random weights: the scores exist for every topic and are poor, not perfect.
    assert set(node["accuracy"]) == {"stage 1", "stage 2", "stage 3", "disparity"}
    assert node["accuracy"]["disparity"] == node["accuracy"]["stage 3"]
    assert all(10 < values["bad4"] <= 100 for values in node["accuracy"].values())
    output = capsys.readouterr().out
    assert "| 0 | 0 | 3 |" in output and "| 0 | 0 | disparity |" in output and "| 1 | 1000 |" in output


def test_bad_size_is_an_argument_error(capsys):
    with pytest.raises(SystemExit) as exit:
        main(["node", "--weights", "x", "--size", "big"])
    assert exit.value.code == 2
    assert "size must look like 640x480" in capsys.readouterr().err


def test_model_benchmark_table_and_json(tmp_path, capsys):
    report_path = tmp_path / "model.json"
    code = main(["model", "--sizes", "192x128", "--baseline", "--backend", "eager", "fast", "--repeats", "1",
                 "--warmup", "0", "--threads", "1", "--precision", "fp32", "--json", str(report_path)])
    assert code == 0
    report = json.loads(report_path.read_text())
    assert report["machine"]["threads"] == 1 and report["matmul_gflops"]["fp32"] > 0
    rows = report["rows"]
    assert [(row["backend"], row["stage"]) for row in rows] == [
        (backend, stage) for backend in ("baseline", "eager", "fast") for stage in (1, 2, 3)]
    for backend in ("baseline", "eager", "fast"):
        stages = [row for row in rows if row["backend"] == backend]
        latencies = [row["latency_ms"] for row in stages]
        assert latencies == sorted(latencies) and latencies[0] > 0
        assert all(row["gflop"] > 0 and row["gflops_per_s"] > 0 and row["max_abs_difference_px"] < 5e-3
                   for row in stages)
    # The 1/8 decoder (stage 3) holds most of the arithmetic.
    assert rows[2]["gflop"] > rows[1]["gflop"] and rows[2]["gflop"] > rows[0]["gflop"] / 2
    assert all(row["speedup"] == 1.0 and row["max_abs_difference_px"] == 0.0 for row in rows[:3])
    assert "| 192x128 | fast | fp32 | 3 |" in capsys.readouterr().out


@requires_bf16
def test_model_benchmark_times_each_precision_and_records_the_cpu(tmp_path):
    report_path = tmp_path / "model.json"
    assert main(["model", "--sizes", "192x128", "--repeats", "1", "--warmup", "0", "--precision", "fp32", "bf16",
                 "fp32", "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert [(row["precision"], row["stage"]) for row in report["rows"]] == [
        (precision, stage) for precision in ("fp32", "bf16") for stage in (1, 2, 3)]
    assert set(report["matmul_gflops"]) == {"fp32", "bf16"}
    assert report["machine"]["processor"] and isinstance(report["machine"]["cpu_flags"], list)
    for row in report["rows"][3:]:
        assert 0 < row["max_abs_difference_px"] < 4.0, row  # bf16 differs from fp32, but not by much


@pytest.mark.parametrize(("arguments", "message"), [
    (["--sizes", "200x128"], "multiples of 64"),
    (["--precision", "fp16"], "fp16 needs a CUDA device"),
    (["--threads", "0"], "--threads must be at least 1"),
    (["--device", "tpu"], "not a torch device"),
])
def test_model_benchmark_bad_arguments(arguments, message, capsys):
    assert main(["model", "--repeats", "1", *arguments]) == 1  # precision: any (an error path)
    assert message in capsys.readouterr().err


def test_anytime_cells_count_a_late_frame_as_all_wrong():
    from hsm_ros.bench.anytime import summarise

    frames = [{"published": published, "lateness_ms": lateness, "bad4": error} for published, lateness, error in (
        ("H3", -10.0, 10.0), ("H3", 10.0, 20.0), ("Q2", -50.0, 30.0), ("F1", 0.0, 40.0))]
    cell = summarise(frames)
    assert cell["error_on_time"] == pytest.approx((10 + 100 + 30 + 40) / 4)  # on the dot is on time
    assert cell["error_received"] == pytest.approx(25.0) and cell["miss_share"] == 0.25
    assert cell["choices"] == {"H3": 2, "Q2": 1, "F1": 1}
    with pytest.raises(ValueError, match="need frames with published, lateness_ms and bad4"):
        summarise([{"published": "H3", "lateness_ms": 1.0}])


def test_pooled_anytime_runs_keep_their_frame_pairs_and_must_match():
    # Bugs caught: runs of other machines pooled (their timings are not one profile), or a cell's
    # numbers left at the first run's.
    from hsm_ros.bench.anytime import paired_difference, pool

    def report(fixed, auto, processor="AMD EPYC"):
        def cell(policy, errors):
            return {"policy": policy, "deadline_ms": 100, "frames_lost": 0,
                    "frames": [{"published": "H2", "lateness_ms": -1.0, "bad4": error} for error in errors]}
        return {"machine": {"processor": processor}, "size": [720, 1280], "max_disparity": "node default",
                "metric": "bad4", "warmup": 4, "frames": len(fixed), "cells": [cell("H", fixed), cell("auto", auto)]}

    pooled = pool([report([10.0, 30.0], [12.0, 30.0]), report([50.0, 20.0], [50.0, 18.0])])
    assert (pooled["runs"], pooled["frames"]) == (2, 4)
    assert [frame["bad4"] for frame in pooled["cells"][1]["frames"]] == [12.0, 30.0, 50.0, 18.0]
    assert pooled["cells"][0]["error_on_time"] == pytest.approx(27.5)
    assert paired_difference(pooled, 100)[:2] == ("H", pytest.approx(0.0))
    # Run 1's auto 3 points worse on every frame, run 2's 3 points better: the runs, not the frames,
    # say how far the mean can be off: a pool resamples the runs, then their frames (frames resampled
    # as if from one run would give about -1.5 .. +1.5 here).
    pooled = pool([report([10.0] * 8, [13.0] * 8), report([10.0] * 8, [7.0] * 8)])
    assert paired_difference(pooled, 100) == ("H", 0.0, -3.0, 3.0)
    with pytest.raises(ValueError, match="report 2 differs from report 1 in machine"):
        pool([report([1.0], [1.0]), report([1.0], [1.0], processor="Intel Xeon")])
    with pytest.raises(ValueError, match="report 2 is a pool already"):
        pool([report([1.0], [1.0]), pooled])
    other = report([1.0], [1.0])
    other["cells"][1]["deadline_ms"] = 250
    with pytest.raises(ValueError, match="other cells"):
        pool([report([1.0], [1.0]), other])


def test_the_anytime_verdict_compares_auto_with_the_best_fixed_policy_at_each_deadline():
    from hsm_ros.bench.anytime import auto_verdict

    cells = [{"policy": policy, "deadline_ms": deadline, "error_on_time": error} for policy, deadline, error in (
        ("F", 100, 90.0), ("H", 100, 30.0), ("auto", 100, 30.0),
        ("F", 500, 12.0), ("H", 500, 16.0), ("auto", 500, 14.0))]
    assert auto_verdict({"cells": cells}) == (False, ["500 ms: auto 14.0 vs best fixed 12.0"])
    cells[-1]["error_on_time"] = 12.0
    assert auto_verdict({"cells": cells}) == (True, [])
    assert auto_verdict({"cells": cells[:2]}) == (None, [])


def test_the_anytime_comparison_pairs_the_frames():
    # The difference is paired frame by frame (not cell mean against cell mean), and a late frame
    # counts as every pixel wrong whatever its error.
    from hsm_ros.bench.anytime import paired_difference

    def cell(policy, errors, late=()):
        frames = [{"bad4": error, "lateness_ms": 5.0 if index in late else -5.0} for index, error in enumerate(errors)]
        return {"policy": policy, "deadline_ms": 100, "frames": frames,
                "error_on_time": sum(100.0 if index in late else error for index, error in enumerate(errors)) / 4}

    # Auto is better than H by 1 point on every frame: the mean is -1, and no resample says otherwise.
    report = {"cells": [cell("H", [10.0, 40.0, 20.0, 30.0]), cell("Q", [50.0] * 4),
                        cell("auto", [9.0, 39.0, 19.0, 29.0])]}
    assert paired_difference(report, 100) == ("H", pytest.approx(-1.0), pytest.approx(-1.0), pytest.approx(-1.0))
    # A late frame counts 100 % however good.
    report["cells"][2] = cell("auto", [9.0, 39.0, 19.0, 29.0], late={0})
    best, mean, low, high = paired_difference(report, 100)
    assert (best, mean) == ("H", pytest.approx((90 - 1 - 1 - 1) / 4)) and low < mean < high
    assert paired_difference(report, 250) is None
    del report["cells"][0]["frames"][0]["bad4"]
    assert paired_difference(report, 100) is None, "a cell without per-frame errors"


def test_the_anytime_verdict_beyond_chance_tells_a_worse_auto_from_a_tie():
    # "Worse beyond chance" means the whole interval is above 0, not the mean: a tie whose noise
    # came out +0.5 is not worse.
    from hsm_ros.bench.anytime import worse_beyond_chance

    def cells(deadline_ms, fixed, auto):
        return [{"policy": policy, "deadline_ms": deadline_ms,
                 "error_on_time": sum(errors) / len(errors),
                 "frames": [{"bad4": error, "lateness_ms": -1.0} for error in errors]}
                for policy, errors in (("H", fixed), ("auto", auto))]

    # 100 ms: auto 1 point worse on every frame. 250 ms: 20 points better or worse frame by frame,
    # +0.5 on average (a tie).
    report = {"cells": cells(100, [10.0, 40.0] * 8, [11.0, 41.0] * 8)
              + cells(250, [30.0, 50.0] * 8, [50.0, 30.0] * 7 + [38.0, 50.0])}
    assert worse_beyond_chance(report) == ["100 ms: +1.0 (+1.0 .. +1.0) against H"]


def test_anytime_benchmark_runs_the_node_per_policy_and_deadline(tmp_path, capsys):
    report_path = tmp_path / "anytime.json"
    assert main(["anytime", "--size", "256x128", "--scenes", "1", "--frames", "2", "--warmup", "6",
                 "--deadline-ms", "2000", "--policies", "Q", "auto", "--json", str(report_path),
                 "--figure", str(tmp_path / "anytime.png")]) == 0
    report = json.loads(report_path.read_text())
    assert [(cell["policy"], cell["deadline_ms"]) for cell in report["cells"]] == [("Q", 2000.0), ("auto", 2000.0)]
    quarter, auto = report["cells"]
    assert set(quarter["choices"]) == {"Q3"}, "fixed Q runs every stage at input scale 0.25 within 2 s"
    assert auto["choices"] == {"F3": 2}, "2 s is plenty: auto publishes the lowest-error pair"
    # The report keeps the node's plan for every frame.
    assert [frame["plan"].split(":")[0] for frame in auto["frames"]] == ["input scale 1 to stage 3"] * 2
    assert [frame["plan"] for frame in quarter["frames"]] == ["", ""]  # fixed: nothing planned
    # ... and every frame's timeline (where a late frame's time went).
    from hsm_ros.bench.node import TIMELINE
    assert all(set(frame["timeline_ms"]) == set(TIMELINE) for cell in report["cells"] for frame in cell["frames"])
    for cell in report["cells"]:
        assert cell["miss_share"] == 0 and cell["error_on_time"] == cell["error_received"]
    assert auto["error_on_time"] < quarter["error_on_time"]
    assert (tmp_path / "anytime.png").stat().st_size > 1000
    output = capsys.readouterr().out
    assert "| 2000 | " in output and "| 2000 | Q | " in output, "the paired comparison's row"
    assert "| 2000 | auto | " in output.split("Where a frame's time went")[1], "the timeline's row"
    # The report pools with others of its kind; a file that is not a report is named.
    assert main(["anytime", "--pool", str(report_path), str(report_path)]) == 0
    assert "2 runs pooled, 4 frames per cell" in capsys.readouterr().out
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    assert main(["anytime", "--pool", str(report_path), str(broken)]) == 1
    assert "broken.json: not a readable hsm_bench anytime --json report" in capsys.readouterr().err


def test_the_prior_arithmetic_is_the_networks_own():
    # The node predicts never-measured stages from hsm_ros.inference.matcher.stage_flops; its coefficients
    # match the network's counted FLOPs at another size, scale and range than they were counted at,
    # padding included.
    import torch

    from hsm_ros.bench.model import stage_flops as counted_flops
    from hsm_ros.inference.geometry import network_max_disparity, padded_size, stage_flops
    from hsm_ros.model import HSMNet

    height, width, max_disparity, scale = 150, 260, 384, 0.5  # network input 128x192, range 192
    image = torch.zeros(1, 3, padded_size(round(height * scale)), padded_size(round(width * scale)))
    with torch.no_grad():
        counted = counted_flops(HSMNet().eval(), image, image,
                                max_disparity=network_max_disparity(max_disparity, scale))
    predicted = stage_flops(height, width, max_disparity=max_disparity, scale=scale)
    # Stage 1's pooled 1/32 and 1/64 volumes are not quite linear in the range (3 bins at 1/64 here).
    assert predicted == pytest.approx(counted, rel=1e-3)


def test_cold_starts_count_every_frame_from_a_fresh_node(tmp_path, reference_dir, capsys):
    # Deadline 1 ms from a cold node gives stage 1 only, the first frame
    # included. Bugs caught: warm-up frames left out of a cold start, a stage past the budget.
    report_path = tmp_path / "cold.json"
    sample = Path(__file__).resolve().parents[1] / "bags" / "sample"
    code = main(["node", str(sample), "--weights", str(reference_dir / "random_official.tar"), "--frames", "2",
                 "--cold-starts", "2", "--deadline-ms", "1", "--json", str(report_path)])
    assert code == 0
    report = json.loads(report_path.read_text())
    assert report["mode"] == "cold start" and report["frames"] == 2 and "cpu_flags" in report["machine"]
    assert [(run["run"], len(run["lateness_ms"]), run["answers"]) for run in report["runs"]] == [
        (1, 2, ["1/1", "1/1"]), (2, 2, ["1/1", "1/1"])]
    assert "| 1 | all |" in capsys.readouterr().out
    assert main(["node", str(sample), "--cold-starts", "1"]) == 1, "a cold start needs a deadline"


def test_the_matcher_beside_the_node_runs_the_nodes_backend(exported_stages):
    """The overhead column compares like with like: backend, exported and precision go to both."""
    beside = matcher_alone(weights=str(DEFAULT_WEIGHTS), max_disparity=None,
                           parameters={"backend": "onnxruntime", "exported": str(exported_stages), "precision": "fp32"})
    assert (beside.backend, beside.precision) == ("onnxruntime", "fp32")
    # As in the node, the torch backends do not read exported.
    assert matcher_alone(weights=str(DEFAULT_WEIGHTS), max_disparity=None,
                         parameters={"backend": "fast", "exported": str(exported_stages)}).backend == "fast"
