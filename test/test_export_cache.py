"""The exported backends' start-up cache (hsm_ros.inference.startup_cache): the first start of a set of stages
writes what ONNX Runtime and OpenVINO made of each graph, the second loads it and answers the same;
an entry is never served to a changed graph, another runtime version or another CPU; a cache that
cannot be written is said once and the stages run without it."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import openvino
import pytest
from conftest import EXPORTED_IMAGE_SIZE
from onnx import numpy_helper

from hsm_ros.choices import DEFAULT_MAX_DISPARITY
from hsm_ros.inference import startup_cache as cache
from hsm_ros.inference.exported import OPTIMISED_GRAPH, ExportedStages
from hsm_ros.inference.exported_layout import stage_file, variant_directory
from hsm_ros.inference.geometry import network_input_size, network_max_disparity

RUNTIMES = ("onnxruntime", "openvino")


@pytest.fixture()
def full_scale_set(exported_stages) -> Path:
    """The set of :func:`exported_stages` for 160x96 images at input scale 1."""
    return variant_directory(exported_stages, input_size=network_input_size(*EXPORTED_IMAGE_SIZE, 1.0),
                             max_disparity=network_max_disparity(DEFAULT_MAX_DISPARITY, 1.0))


@pytest.fixture()
def cache_root(tmp_path, monkeypatch) -> Path:
    """A cache of this test's own, empty at its start."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "hsm_ros"


def _answers(stages: ExportedStages) -> list[np.ndarray]:
    """Every stage's disparity for one fixed pair of normalised views."""
    views = np.random.default_rng(5).standard_normal((2, 1, 3, *stages.input_size)).astype(np.float32)
    return [result.disparity for result in stages.stages(views[0], views[1], max_disparity=stages.max_disparity)]


def _from_cache(stages: ExportedStages) -> list[bool]:
    return [stages.loaded[stage].from_cache for stage in (1, 2, 3)]


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_the_second_start_loads_what_the_first_made_and_answers_the_same(full_scale_set, cache_root, runtime):
    """Bug caught: an entry written but never read (every start compiles again), or read into a
    session that answers otherwise than the one that wrote it."""
    first = ExportedStages(full_scale_set, runtime=runtime)
    assert _from_cache(first) == [False, False, False]
    entries = sorted(cache_root.glob(f"{runtime}-*/*/*"))
    assert len(entries) == 3 and all(any(entry.iterdir()) for entry in entries), entries
    if runtime == "onnxruntime":
        assert all((entry / OPTIMISED_GRAPH).is_file() for entry in entries)
    second = ExportedStages(full_scale_set, runtime=runtime)
    assert _from_cache(second) == [True, True, True]
    for cold, warm in zip(_answers(first), _answers(second)):
        np.testing.assert_array_equal(warm, cold)


def _change_a_weight(graph: Path) -> None:
    """Stage graph ``graph`` with its largest initialiser scaled by 1.5: the same inputs, outputs
    and metadata, other answers."""
    model = onnx.load(str(graph))
    largest = max(model.graph.initializer, key=lambda tensor: int(np.prod(tensor.dims)))
    largest.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(largest) * np.float32(1.5), largest.name))
    onnx.save(model, str(graph))


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_a_changed_graph_is_compiled_again_never_served_the_old_entry(full_scale_set, cache_root, tmp_path,
                                                                      monkeypatch, runtime):
    """Stage 3's graph changed in place (same path, name and metadata): stages 1 and 2 come from
    the cache, stage 3 is made again and answers as the changed graph does without any cache.
    Bug caught: entries keyed by the graph's path, its set or its weights' checksum instead of
    the graph file's bytes (the changed graph served the old one's compiled form)."""
    graphs = tmp_path / "set"
    shutil.copytree(full_scale_set, graphs)
    before = _answers(ExportedStages(graphs, runtime=runtime))
    _change_a_weight(stage_file(graphs, 3))
    changed = ExportedStages(graphs, runtime=runtime)
    assert _from_cache(changed) == [True, True, False]
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "no-cache"))  # cold: what the changed graph answers
    expected = _answers(ExportedStages(graphs, runtime=runtime))
    found = _answers(changed)
    np.testing.assert_array_equal(found[2], expected[2])
    assert not np.array_equal(found[2], before[2]), "the change must show in stage 3's answer"


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_another_runtime_version_or_cpu_does_not_meet_the_entry(full_scale_set, cache_root, monkeypatch, runtime):
    """Bug caught: entries keyed without the runtime's version or the CPU (an optimised graph
    holds memory layouts for this CPU's vector width)."""
    ExportedStages(full_scale_set, runtime=runtime)
    with monkeypatch.context() as patch:
        if runtime == "onnxruntime":
            patch.setattr(onnxruntime, "__version__", "0.0.0-other")
        else:
            patch.setattr(openvino, "get_version", lambda: "0.0.0-other")
        assert _from_cache(ExportedStages(full_scale_set, runtime=runtime)) == [False, False, False]
    with monkeypatch.context() as patch:
        patch.setattr(cache, "cpu_key", lambda: "another-cpu")
        assert _from_cache(ExportedStages(full_scale_set, runtime=runtime)) == [False, False, False]
    assert _from_cache(ExportedStages(full_scale_set, runtime=runtime)) == [True, True, True]


def test_a_cache_that_cannot_be_written_is_said_once_and_the_stages_run_without_it(full_scale_set, tmp_path,
                                                                                   monkeypatch, caplog):
    """``$XDG_CACHE_HOME`` a file (no directory can be made under it, even as root): both
    runtimes load and answer, one line is logged for all six graphs. Bug caught: the cache's
    OSError ending the start, or a line per graph."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    with caplog.at_level(logging.WARNING, logger=cache.__name__):
        loaded = [ExportedStages(full_scale_set, runtime=runtime) for runtime in RUNTIMES]
    assert [_from_cache(stages) for stages in loaded] == [[False, False, False]] * 2
    lines = [record.getMessage() for record in caplog.records]
    assert len(lines) == 1 and str(blocker) in lines[0] and "without a start-up cache" in lines[0], lines
    for stages in loaded:
        assert len(_answers(stages)) == 3


# A start that reads an export's sets and prints whether it imported onnx to do so.
READ_SETS = """
import sys
from hsm_ros.inference.exported import export_sets
sets = export_sets(sys.argv[1])
print(len(sets), "onnx" in sys.modules)
"""


def test_a_second_start_reads_the_graphs_headers_without_onnx(exported_stages, cache_root, tmp_path):
    """Bug caught: every start importing onnx (1.5 s on 2 cores) to read metadata an earlier one
    kept. A graph whose bytes change is read again (its header is keyed by the bytes)."""
    def start(directory: Path) -> str:
        return subprocess.run([sys.executable, "-c", READ_SETS, str(directory)], check=True, capture_output=True,
                              text=True, env={**os.environ, "XDG_CACHE_HOME": str(cache_root.parent)}).stdout.split()

    sets = str(len(list(exported_stages.glob("*/stage_1.onnx"))))
    assert start(exported_stages) == [sets, "True"]
    assert start(exported_stages) == [sets, "False"]
    copy = tmp_path / "copy"
    shutil.copytree(exported_stages, copy)
    graph = next(copy.glob("*/stage_1.onnx"))
    model = onnx.load(str(graph))
    model.doc_string = "changed"
    onnx.save(model, str(graph))
    assert start(copy) == [sets, "True"]
