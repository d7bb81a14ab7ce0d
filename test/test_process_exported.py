"""hsm_process on exported stages (--backend onnxruntime|openvino|tensorrt|auto --exported DIR): the
disparities of the torch backend within the exported backends' tolerances, in one process, in
worker processes and in Ray tasks; the refusals of hsm_process and hsm_bench for a backend and an
export that do not go together."""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPORTED_IMAGE_SIZE, EXPORTED_TOLERANCE_PX

from hsm_ros.cli.bench import main as hsm_bench
from hsm_ros.cli.process import main as hsm_process
from hsm_ros.datasets.synthetic_bag import make_bag
from hsm_ros.inference.matcher import MatcherSettings
from hsm_ros.messages import BagReader, disparity_array
from hsm_ros.processing import MANIFEST_NAME, ProcessSettings, run
from hsm_ros.topics import stage_disparity


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    """Two small synthetic drives (2 and 1 frames) of the export's image size."""
    root = tmp_path_factory.mktemp("inputs")
    height, width = EXPORTED_IMAGE_SIZE
    return [make_bag(root / name, frames=frames, width=width, height=height, max_disparity=40, seed=seed,
                     progress=False) for name, frames, seed in (("first", 2, 1), ("second", 1, 2))]


def _stage_disparities(bag: Path) -> dict[int, list[np.ndarray]]:
    """Per stage, each frame's raw disparities as the depth bag holds them."""
    topics = {stage_disparity(stage): stage for stage in (1, 2, 3)}
    found: dict[int, list[np.ndarray]] = defaultdict(list)
    with BagReader(bag) as reader:
        for message in reader.messages(list(topics)):
            found[topics[message.topic]].append(disparity_array(message.decode()))
    return dict(found)


def _backends(out: Path) -> dict[str, str]:
    """The backend the manifest says made each depth bag."""
    return {name: entry["backend"] for name, entry in json.loads((out / MANIFEST_NAME).read_text())["bags"].items()}


def test_hsm_process_on_the_exported_stages_writes_the_torch_backends_disparities(bags, exported_stages, tmp_path):
    """Every stage of every frame within the exported backends' tolerance of torch fast in fp32,
    and the manifest names onnxruntime as what made the bags. Bug caught: hsm_process running
    the torch network whatever --backend and --exported say."""
    common = [*map(str, bags), "--stage-topics", "--precision", "fp32", "--threads", "1"]
    assert hsm_process([*common, "--out", str(tmp_path / "torch")]) == 0
    assert hsm_process([*common, "--out", str(tmp_path / "onnx"), "--backend", "onnxruntime",
                        "--exported", str(exported_stages)]) == 0
    assert _backends(tmp_path / "torch") == {"first": "fast", "second": "fast"}
    assert _backends(tmp_path / "onnx") == {"first": "onnxruntime", "second": "onnxruntime"}
    for bag in bags:
        expected, found = (_stage_disparities(tmp_path / run / bag.name) for run in ("torch", "onnx"))
        assert {stage: len(frames) for stage, frames in found.items()} == {1: len(expected[1]), 2: len(expected[2]),
                                                                          3: len(expected[3])}
        for stage, frames in expected.items():
            for want, got in zip(frames, found[stage]):
                error = np.nanmax(np.abs(got - want))
                assert error <= EXPORTED_TOLERANCE_PX[stage], (bag.name, stage, error)


def _image_bytes(bag: Path) -> dict[str, list[bytes]]:
    found: dict[str, list[bytes]] = defaultdict(list)
    with BagReader(bag) as reader:
        for message in reader.messages():
            found[message.topic].append(message.data)
    return dict(found)


def test_workers_and_ray_tasks_run_the_export_they_are_given(bags, exported_stages, tmp_path, monkeypatch):
    """2 worker processes and 2 Ray tasks on onnxruntime, given the export by a relative path:
    every bag made by onnxruntime, byte for byte as in one process. Ray is started before this
    process changes directory, so its tasks work in another directory than the relative path
    means, as on a cluster's other nodes. Bug caught: the export's path handed to the Ray tasks
    as given (every bag failing with no such directory)."""
    ray = pytest.importorskip("ray", reason="Ray is the cluster extra (pip install 'hsm_ros[cluster]')")
    settings = ProcessSettings(matcher=MatcherSettings(precision="fp32", backend="onnxruntime",
                                                       exported=str(exported_stages)), stage_topics=True, threads=1)
    one_process = run(bags, tmp_path / "one", settings, progress=False)
    assert not one_process.failed_bags
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        monkeypatch.chdir(exported_stages.parent)
        relative = dataclasses.replace(settings, matcher=dataclasses.replace(settings.matcher,
                                                                             exported=exported_stages.name))
        summaries = {"workers": run(bags, tmp_path / "workers", relative, workers=2, progress=False),
                     "ray": run(bags, tmp_path / "ray", relative, ray_address="local", progress=False)}
    finally:
        ray.shutdown()
    for name, summary in summaries.items():
        assert [(outcome.error, outcome.backend) for outcome in summary.outcomes] == [(None, "onnxruntime")] * 2, name
        for bag in bags:
            assert _image_bytes(tmp_path / name / bag.name) == _image_bytes(tmp_path / "one" / bag.name), (name, bag)


def test_a_backend_and_an_export_that_do_not_go_together_are_refused_in_one_line(bags, exported_stages, tmp_path,
                                                                              capsys):
    """As hsm_disparity and hsm_eval: exit 2 with one line naming the options, before any work
    (nothing written). Bug caught: hsm_process leaving the check to the matcher (exit 1, after
    the output directory and manifest are made)."""
    out = tmp_path / "out"
    refused = [
        (hsm_process, [str(bags[0]), "--out", str(out), "--backend", "openvino"],
         "--backend openvino runs the stages of --exported DIR"),
        (hsm_process, [str(bags[0]), "--out", str(out), "--exported", str(exported_stages)],
         "--exported goes with --backend onnxruntime, openvino, tensorrt or auto, not fast"),
        (hsm_bench, ["node", "--backend", "onnxruntime"], "--backend onnxruntime runs the stages of --exported DIR"),
        (hsm_bench, ["anytime", "--backend", "tensorrt"], "--backend tensorrt runs the stages of --exported DIR"),
        (hsm_bench, ["node", "--exported", str(exported_stages), "--param", "backend:=openvino"],
         "--exported goes with --backend"),
        (hsm_bench, ["node", "--backend", "openvino", "--exported", str(exported_stages), "--param",
                     "exported:=elsewhere"], "--param exported:=: give --backend and --exported instead"),
    ]
    for tool, arguments, message in refused:
        with pytest.raises(SystemExit) as stopped:
            tool(arguments)
        error = capsys.readouterr().err.strip().splitlines()
        assert stopped.value.code == 2 and message in error[-1], (arguments, error)
    assert not out.exists()
    with pytest.raises(ValueError, match="backend openvino runs exported stages: give the hsm_export directory"):
        ProcessSettings(matcher=MatcherSettings(backend="openvino"))
