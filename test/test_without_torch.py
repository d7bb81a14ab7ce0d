"""An installation without the torch extra (``pip install 'hsm_ros[runtime]'``): hsm_disparity and
hsm_node run the exported stages and give the torch answers, backend auto picks a runtime that is
there, and the torch backends and the tools that need the extra say in one line what is missing.

The child processes run with the extra's modules unimportable (``sys.modules["torch"] = None``:
every ``import torch`` raises ModuleNotFoundError, as where it is not installed), so that any
import of them on these paths fails the test; CI also installs the runtime extra into a virtual
environment without torch and runs the same commands there."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import EXPORTED_IMAGE_SIZE, textured_pair
from ros_harness import camera_infos

from hsm_ros.bench.node_driver import NodeProcess, RosSession, StereoClient
from hsm_ros.cli.signals import TORCH_EXTRA_MODULES
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.messages import disparity_array

#: Run before the code of every child: nothing of the torch extra (torch, scikit-image, scipy,
#: trimesh, embreex, matplotlib) can be imported from here on.
WITHOUT_TORCH = f"import sys; sys.modules.update(dict.fromkeys({TORCH_EXTRA_MODULES!r})); "
HEIGHT, WIDTH = EXPORTED_IMAGE_SIZE
#: The targets of the exported stages against torch (test_export).
TOLERANCE_PX = {1: 1e-2, 2: 1e-2, 3: 1e-3}


def _without_torch(code: str) -> list[str]:
    """The command line of a Python that runs ``code`` with torch unimportable."""
    return [sys.executable, "-c", WITHOUT_TORCH + code]


def _hsm_disparity(*arguments: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*_without_torch("from hsm_ros.cli.disparity import main; sys.exit(main())"), *arguments],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    """A textured 160x96 pair (the export's camera size) as PNG files and as arrays (RGB)."""
    directory = tmp_path_factory.mktemp("pair")
    left, right = textured_pair(HEIGHT, WIDTH, shift=6)
    paths = directory / "left.png", directory / "right.png"
    for path, image in zip(paths, (left, right)):
        cv2.imwrite(str(path), image[:, :, ::-1])
    return paths[0], paths[1], left, right


@pytest.mark.parametrize("module", ["hsm_ros.ros.node", "hsm_ros.cli.disparity", "hsm_ros.inference.matcher",
                                    "hsm_ros.inference.backends", "hsm_ros.inference.checkpoint", "hsm_ros.inference.exported", "hsm_ros.model"])
def test_the_modules_of_the_exported_path_import_without_torch(module):
    done = subprocess.run(_without_torch(f"import {module}"), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_hsm_disparity_runs_the_exported_stages_without_torch(exported_stages, pair, tmp_path):
    left_path, right_path, left, right = pair
    done = _hsm_disparity(str(left_path), str(right_path), "--out", str(tmp_path / "run"), "--backend", "onnxruntime",
                          "--exported", str(exported_stages), "--precision", "fp32")
    assert done.returncode == 0, done.stderr
    assert "backend onnxruntime" in done.stdout
    for expected in StereoMatcher(precision="fp32").stages(left, right):  # torch, in this process
        found = np.load(tmp_path / "run" / f"stage_{expected.stage}.npy")
        assert np.abs(found - expected.disparity).max() <= TOLERANCE_PX[expected.stage], expected.stage


def test_without_torch_auto_runs_an_installed_runtime_and_the_torch_backends_say_what_is_missing(
        exported_stages, pair, tmp_path):
    left_path, right_path, _, _ = pair
    common = [str(left_path), str(right_path), "--out", str(tmp_path / "run")]
    # precision: any (only the runtime auto picks is compared)
    auto = _hsm_disparity(*common, "--backend", "auto", "--exported", str(exported_stages))
    assert auto.returncode == 0, auto.stderr
    # The two runtimes measured (the faster one runs, test_backend_auto checks the pick); torch refused.
    picked = "openvino" if "backend openvino" in auto.stdout else "onnxruntime"
    assert f"backend {picked}" in auto.stdout
    assert f"hsm_disparity: backend auto: {picked} fp32 (measured" in auto.stderr
    assert "fast fp32: torch is not installed" in auto.stderr
    default = _hsm_disparity(*common)  # precision: any (an error path)
    assert default.returncode == 1
    assert default.stderr.strip().splitlines() == [
        "hsm_disparity: error: backend 'fast' runs the torch network, and torch is not installed here (import of "
        "torch halted; None in sys.modules): pip install 'hsm_ros[torch]', or run exported stages (hsm_export) with "
        "backend onnxruntime, openvino, tensorrt or auto"]


def test_hsm_node_runs_the_exported_stages_without_torch(exported_stages, pair):
    """Every stage topic from a node in its own process with torch unimportable, as the torch
    backend's answers less the principal-point offset."""
    _, _, left, right = pair
    session = RosSession()
    node = NodeProcess(session, ["-p", "backend:=onnxruntime", "-p", f"exported:={exported_stages}"],
                       command=_without_torch("from hsm_ros.cli.node import main; sys.exit(main())"))
    try:
        client = StereoClient(session)
        client.wait_for_subscribers(timeout_s=120, node=node)
        infos = camera_infos(WIDTH, HEIGHT)
        offset = infos[0].k[2] - infos[1].k[2]
        for attempt in range(5):  # best-effort subscriptions: a stream, as a camera sends one
            client.publish_pair(left, right, stamp_ns=1_000_000_000 + attempt, infos=infos)
            try:
                client.wait_for("disparity/stage_3", 1, timeout_s=20)
                break
            except TimeoutError:
                continue
        received = {stage: client.wait_for(f"disparity/stage_{stage}", 1, timeout_s=20)[0] for stage in (1, 2, 3)}
    finally:
        code = node.stop()
        session.close()
    assert code == 0, node.log
    assert "ready: backend onnxruntime" in node.log, node.log
    for expected in StereoMatcher(precision="fp32").stages(left, right):
        found = disparity_array(received[expected.stage], principal_point_offset=offset)
        error = np.abs(found - expected.disparity)
        assert np.nanmax(error) <= TOLERANCE_PX[expected.stage] + 1e-4, expected.stage


def test_a_tool_that_needs_torch_says_so_in_one_line_where_it_is_missing(tmp_path):
    done = subprocess.run([*_without_torch("sys.argv[0] = 'hsm_export'; from hsm_ros.cli.export import main; "
                                           "sys.exit(main())"), "--size", "160x96", "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120)
    assert (done.returncode, done.stderr.strip().splitlines()) == (1, [
        "hsm_export: error: this needs the torch extra, and torch is not installed here: pip install "
        "'hsm_ros[torch]' (without it, hsm_node and hsm_disparity run exported stages: backend onnxruntime, "
        "openvino or auto)"])
