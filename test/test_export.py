"""hsm_export and the backends onnxruntime and openvino: each exported stage answers as the torch
fast backend does, on motorcycle and a synthetic pair; the graphs are checked and carry their
metadata; graphs that do not fit the matcher (range, size, weights) or are not ours are refused
by name."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
from conftest import EXPORTED_TOLERANCE_PX

from hsm_ros.bench.accuracy import motorcycle
from hsm_ros.cli.disparity import main as hsm_disparity
from hsm_ros.cli.evaluate import main as hsm_eval
from hsm_ros.cli.export import main as hsm_export
from hsm_ros.datasets.synthetic import drive
from hsm_ros.datasets.write import write_kitti
from hsm_ros.inference.backends import resolve_backend
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, Weights
from hsm_ros.inference.exported import ExportedNetwork, ExportedStages, ExportError
from hsm_ros.inference.exported_layout import METADATA_KEYS, stage_file, stage_inputs, stage_outputs, variant_directory
from hsm_ros.inference.matcher import StereoMatcher

#: Motorcycle (741x500) at input scale 0.5 and a synthetic pair of the same size: one export
#: (384x256 network inputs, a 128 px network range) serves both.
SIZE, RANGE, SCALE = (370, 250), 256, 0.5
#: The targets (conftest's): stage 1 within 1e-2 px of torch, stage 3 within 1e-3 px.
TOLERANCE_PX = EXPORTED_TOLERANCE_PX


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """The shipped weights' stages for 370x250 images at 128 px, written by hsm_export."""
    directory = tmp_path_factory.mktemp("exported")
    assert hsm_export(["--out", str(directory), "--size", "x".join(map(str, SIZE)), "--max-disparity",
                       str(RANGE * SCALE), "--scale", "1"]) == 0
    return directory


#: The one set of stages in :func:`exported`.
def _variant(directory: Path) -> Path:
    return variant_directory(directory, input_size=(256, 384), max_disparity=int(RANGE * SCALE))


def _pairs() -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """name -> (left, right, scale): motorcycle at half size, a synthetic drive frame at 370x250."""
    frame = next(drive(width=SIZE[0], height=SIZE[1], max_disparity=100, frames=1, seed=4))
    pair = motorcycle()
    return {"motorcycle": (pair.left, pair.right, SCALE), "synthetic": (frame.left, frame.right, 1.0)}


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("name", ["motorcycle", "synthetic"])
def test_every_exported_stage_answers_as_the_torch_fast_backend(exported, name, backend):
    left, right, scale = _pairs()[name]
    max_disparity = RANGE if scale != 1 else RANGE * SCALE
    torch_stages = list(StereoMatcher(max_disparity=max_disparity, scale=scale, precision="fp32",
                                       warn=False).stages(left, right))
    onnx_matcher = StereoMatcher(max_disparity=max_disparity, scale=scale, backend=backend, exported=exported,
                                 precision="fp32", warn=False)
    assert onnx_matcher.network.runtime == backend
    onnx_stages = list(onnx_matcher.stages(left, right))
    assert [result.stage for result in onnx_stages] == [1, 2, 3]
    for expected, found in zip(torch_stages, onnx_stages):
        error = np.abs(found.disparity - expected.disparity).max()
        assert error <= TOLERANCE_PX[found.stage], (name, found.stage, error)
        np.testing.assert_allclose(found.entropy, expected.entropy, atol=1e-3)
        assert (found.bin_spacing, found.max_disparity) == (expected.bin_spacing, expected.max_disparity)
    assert [result.stage for result in onnx_matcher.stages(left, right, max_stage=1)] == [1]


def test_the_graphs_pass_the_checker_and_say_what_they_are(exported):
    weights = Weights.load(DEFAULT_WEIGHTS)
    for stage in (1, 2, 3):
        model = onnx.load(stage_file(_variant(exported), stage))
        onnx.checker.check_model(model, full_check=True)
        metadata = {entry.key: json.loads(entry.value) for entry in model.metadata_props}
        assert tuple(key for key in metadata if key.startswith("hsm_ros.")) == METADATA_KEYS
        assert metadata["hsm_ros.stage"] == stage and metadata["hsm_ros.max_disparity"] == RANGE * SCALE
        assert metadata["hsm_ros.input_size"] == [256, 384] and metadata["hsm_ros.image_size"] == [SIZE[1], SIZE[0]]
        assert metadata["hsm_ros.weights_sha256"] == weights.sha256
        assert metadata["hsm_ros.normalisation"] == {"mean": list(weights.normalisation.mean),
                                                     "std": list(weights.normalisation.std)}
        assert [node.name for node in model.graph.input] == list(stage_inputs(stage))
        assert [node.name for node in model.graph.output] == list(stage_outputs(stage))


def test_the_export_carries_what_the_exported_backends_need_of_the_weights(exported, reference_dir):
    """The exported backends read no weights file: the checksum, normalisation, validated ranges,
    checkpoint metadata and accuracy table (what scale_policy auto chooses by) come from the
    graphs. A weights file given beside them is compared by its checksum."""
    shipped = Weights.load(DEFAULT_WEIGHTS)
    matcher = StereoMatcher(max_disparity=128, backend="onnxruntime", exported=exported, precision="fp32", warn=False)
    assert matcher.weights.sha256 == shipped.sha256 and matcher.weights.normalisation == shipped.normalisation
    assert matcher.weights.validated_ranges == shipped.validated_ranges
    assert matcher.weights.accuracy_table == shipped.accuracy_table is not None
    assert matcher.metadata == json.loads(json.dumps(dict(shipped.metadata)))
    assert StereoMatcher(weights=DEFAULT_WEIGHTS, max_disparity=128, backend="onnxruntime", exported=exported,
                         precision="fp32", warn=False).weights.sha256 == shipped.sha256
    with pytest.raises(ValueError, match="exported from other weights .* than .*random_official.tar"):
        StereoMatcher(weights=reference_dir / "random_official.tar", max_disparity=128, backend="onnxruntime",
                      exported=exported)


def test_hsm_disparity_on_the_exported_stages_writes_torchs_answers(exported, tmp_path, capsys):
    """The command-line path: hsm_export -> hsm_disparity --backend onnxruntime."""
    left, right, _ = _pairs()["synthetic"]
    import cv2

    for side, image in (("left", left), ("right", right)):
        cv2.imwrite(str(tmp_path / f"{side}.png"), image[:, :, ::-1])
    common = [str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--max-disparity", str(RANGE * SCALE),
              "--precision", "fp32"]
    assert hsm_disparity([*common, "--out", str(tmp_path / "torch")]) == 0
    assert hsm_disparity([*common, "--out", str(tmp_path / "onnx"), "--backend", "onnxruntime", "--exported",
                          str(exported)]) == 0
    assert "backend onnxruntime" in capsys.readouterr().out
    for stage in (1, 2, 3):
        found, expected = (np.load(tmp_path / run / f"stage_{stage}.npy") for run in ("onnx", "torch"))
        assert np.abs(found - expected).max() <= TOLERANCE_PX[stage]


def test_hsm_eval_on_the_exported_stages_scores_as_on_torch(exported, tmp_path):
    """hsm_eval --backend onnxruntime: the report of the torch backend, to 0.01 points."""
    frame = next(drive(width=SIZE[0], height=SIZE[1], max_disparity=100, frames=2, seed=4))
    dataset = write_kitti([frame], tmp_path / "kitti")
    common = [str(dataset), "--max-disparity", str(RANGE * SCALE), "--precision", "fp32"]
    assert hsm_eval([*common, "--out", str(tmp_path / "torch")]) == 0
    assert hsm_eval([*common, "--out", str(tmp_path / "onnx"), "--backend", "onnxruntime", "--exported",
                     str(exported)]) == 0
    torch_report, onnx_report = (json.loads((tmp_path / run / "report.json").read_text()) for run in ("torch", "onnx"))
    assert (torch_report["backend"], onnx_report["backend"]) == ("fast", "onnxruntime")
    torch_report, onnx_report = torch_report["methods"], onnx_report["methods"]
    for stage in ("stage 1", "stage 2", "stage 3"):
        assert onnx_report[stage]["all"] == pytest.approx(torch_report[stage]["all"], abs=0.01, nan_ok=True), stage


def test_graphs_that_do_not_fit_the_matcher_are_refused_by_name(exported, tmp_path):
    left, right, _ = _pairs()["synthetic"]
    other_range = StereoMatcher(max_disparity=256, backend="onnxruntime", exported=exported, precision="fp32",
                                warn=False)
    with pytest.raises(ValueError, match="no stages for 384x256 network inputs at a 256 px network range "
                                         r"\(it has 384x256 at 128 px\)"):
        next(other_range.stages(left, right))
    other_size = StereoMatcher(max_disparity=128, backend="onnxruntime", exported=exported, precision="fp32",
                               warn=False)
    with pytest.raises(ValueError, match="no stages for 320x256 network inputs"):
        next(other_size.stages(left[:, :300], right[:, :300]))
    with pytest.raises(ValueError, match="exported from other weights"):
        StereoMatcher(weights=Weights.random(), max_disparity=128, backend="onnxruntime", exported=exported)
    with pytest.raises(ValueError, match="go with backend onnxruntime, openvino, tensorrt or auto"):
        StereoMatcher(max_disparity=128, exported=exported)
    common = ["left.png", "right.png", "--out", str(tmp_path / "run")]
    for wrong in (["--backend", "onnxruntime"], ["--backend", "fast", "--exported", str(exported)]):
        with pytest.raises(SystemExit) as exit_status:
            hsm_disparity([*common, *wrong])
        assert exit_status.value.code == 2, wrong


def test_backend_auto_runs_a_candidate_it_measured_and_says_so(exported):
    """On the CPU with exported stages in fp32, one of the three fp32 candidates, measured at the
    export's camera size and named in backend_choice (which one is this machine's measurement:
    test_backend_auto checks the pick on injected timings); without them, at most the fast
    backend's precisions; TensorRT on CUDA where ONNX Runtime has it (the rule: GPUs are not measured)."""
    auto = StereoMatcher(max_disparity=128, backend="auto", exported=exported, precision="fp32", warn=False)
    assert (auto.backend, auto.precision) in {("fast", "fp32"), ("onnxruntime", "fp32"), ("openvino", "fp32")}
    assert auto.backend_choice is not None
    assert auto.backend_choice.startswith(f"backend auto: {auto.backend} fp32 (measured ")
    assert f"at {SIZE[0]}x{SIZE[1]}, network range 128 px, vs " in auto.backend_choice
    alone = StereoMatcher(max_disparity=128, backend="auto", precision="fp32", warn=False)
    assert alone.backend == "fast" and alone.backend_choice is not None
    assert alone.backend_choice.startswith("backend auto: fast fp32 (the only candidate; fast bf16: ")
    with_tensorrt = "TensorrtExecutionProvider" in onnxruntime.get_available_providers()
    assert resolve_backend(exported=True, device_type="cuda", precision="fp16") == ("tensorrt" if with_tensorrt
                                                                                   else "fast")
    assert resolve_backend(exported=True, device_type="cpu", precision="bf16") == "fast"
    assert resolve_backend(exported=False, device_type="cuda", precision="fp16") == "fast"


@pytest.mark.skipif("TensorrtExecutionProvider" in onnxruntime.get_available_providers(),
                    reason="this ONNX Runtime has TensorRT: test_tensorrt_engines_answer_as_torch runs instead")
def test_backend_tensorrt_says_what_it_needs_where_it_cannot_run(exported):
    with pytest.raises(ValueError, match=r"runs on a CUDA device \('cuda' or 'cuda:N'\) in fp16 \(auto\) or fp32, "
                                         "got device cpu"):
        StereoMatcher(max_disparity=128, backend="tensorrt", exported=exported)
    with pytest.raises(ExportError, match="needs ONNX Runtime's TensorRT execution provider .* this ONNX Runtime has .*"
                                          "CPUExecutionProvider"):
        ExportedStages(_variant(exported), runtime="tensorrt")


@pytest.mark.skipif("TensorrtExecutionProvider" not in onnxruntime.get_available_providers(),
                    reason="needs onnxruntime-gpu with TensorRT and a CUDA GPU")
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_tensorrt_engines_answer_as_torch(exported, precision):
    """fp32 engines to the CPU targets; fp16 engines to within 1 px where the torch answer is confident."""
    left, right, scale = _pairs()["motorcycle"]
    torch_stages = list(StereoMatcher(max_disparity=RANGE, scale=scale, precision="fp32",
                                      warn=False).stages(left, right))
    engines = StereoMatcher(max_disparity=RANGE, scale=scale, backend="tensorrt", device="cuda", precision=precision,
                            exported=exported, warn=False)
    for expected, found in zip(torch_stages, engines.stages(left, right)):
        error = np.abs(found.disparity - expected.disparity)
        assert error.max() <= TOLERANCE_PX[found.stage] if precision == "fp32" else np.median(error) <= 1.0


def test_directories_that_are_not_a_set_of_our_stages_are_refused(exported, tmp_path):
    variant = _variant(exported)
    missing = tmp_path / "missing"
    shutil.copytree(variant, missing)
    stage_file(missing, 3).unlink()
    with pytest.raises(ExportError, match="no stage_3.onnx"):
        ExportedStages(missing)
    swapped = tmp_path / "swapped"
    shutil.copytree(variant, swapped)
    shutil.copy(stage_file(variant, 2), stage_file(swapped, 1))
    with pytest.raises(ExportError, match="not hsm_ros stage 1"):
        ExportedStages(swapped)
    garbage = tmp_path / "garbage"
    shutil.copytree(variant, garbage)
    stage_file(garbage, 2).write_bytes(b"not a graph")
    with pytest.raises(ExportError, match="stage_2.onnx: not an ONNX graph"):
        ExportedStages(garbage)
    with pytest.raises(ExportError, match="no exported stages in it"):
        ExportedNetwork(tmp_path / "missing")  # a set's own directory is not an export directory
    with pytest.raises(ExportError, match="no such directory"):
        ExportedNetwork(tmp_path / "absent")


def test_the_default_export_serves_every_scale_the_node_policy_may_choose(exported_stages):
    """hsm_export without --scale: input scale 1 and the shipped table's 0.5 and 0.25, one set
    per network input size and range (0.5 and 0.25 of 160x96 images share 128x128 at 128 px)."""
    network = ExportedNetwork(exported_stages)
    assert sorted(network.variants) == [((128, 128), 128), ((128, 192), 256)]
    assert network.image_size == (96, 160)
    left, right, _ = _pairs()["synthetic"]
    small_left, small_right = (np.ascontiguousarray(view[:96, :160]) for view in (left, right))
    for scale in (1.0, 0.5, 0.25):
        torch_stages = StereoMatcher(scale=scale, precision="fp32", warn=False).stages(small_left, small_right)
        onnx_stages = StereoMatcher(scale=scale, backend="onnxruntime", exported=exported_stages, precision="fp32",
                                    warn=False).stages(small_left, small_right)
        for expected, found in zip(torch_stages, onnx_stages, strict=True):
            assert np.abs(found.disparity - expected.disparity).max() <= TOLERANCE_PX[found.stage], (scale, found.stage)
