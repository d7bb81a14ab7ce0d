"""The console scripts as a user starts and stops them: no torch where no network is built, and
SIGINT / SIGTERM end every tool quietly at any moment of its start-up and after it (real
processes, real rclpy and DDS; each moment is an event observed in the process, never a delay)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import pytest
import rclpy
from conftest import textured_pair
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "sample"
#: How soon a tool must be gone after the signal.
STOP_WITHIN_S = 1.0


def _run_python(code: str, *, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO,
                          env={**os.environ, **(env or {})})


TORCH_CHECK = """
import sys
heavy = sorted(name for name in sys.modules if name == "torch")
assert not heavy, "torch imported; hsm_ros modules loaded: " + ", ".join(
    sorted(name for name in sys.modules if name.startswith("hsm_ros")))
"""


def _argparse_help(module: str) -> str:
    """Code that runs ``hsm_ros.cli.<module>``'s ``main(["--help"])``, which exits 0 as argparse does."""
    return (f"from hsm_ros.cli.{module} import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit as done:\n    assert done.code == 0")


@pytest.mark.parametrize("tool", ["hsm_replay", "hsm_make_bag", "hsm_bag_to_folder", "hsm_eval --help",
                                  "hsm_node --help", "hsm_train --help"])
def test_tools_that_build_no_network_never_import_torch(tool, tmp_path):
    """Each tool's whole run (its imports inside main() included), then the check."""
    runs = {
        "hsm_replay": "from hsm_ros.cli.replay import main\n"
                      f"assert main([{str(SAMPLE)!r}, '--rate', '100', '--wait-for-subscribers', '0']) == 0",
        "hsm_make_bag": "from hsm_ros.cli.make_bag import main\n"
                        f"assert main([{str(tmp_path / 'bag')!r}, '--frames', '1', '--size', '64x48']) == 0",
        "hsm_bag_to_folder": "from hsm_ros.cli.bag_to_folder import main\n"
                             f"assert main([{str(SAMPLE)!r}, '--out', {str(tmp_path / 'pairs')!r}]) == 0",
        "hsm_eval --help": _argparse_help("evaluate"),
        "hsm_node --help": "from hsm_ros.cli.node import main\nassert main(['hsm_node', '--help']) == 0",
        "hsm_train --help": _argparse_help("train"),
    }
    done = _run_python(runs[tool] + TORCH_CHECK, env={"ROS_DOMAIN_ID": str(os.getpid() % 100 + 1)})
    assert done.returncode == 0, done.stderr


# Stopping ---------------------------------------------------------------------------------------

def _executable(tool: str) -> str:
    executable = shutil.which(tool, path=str(Path(sys.executable).parent))
    assert executable, f"{tool} is not installed next to this Python"
    return executable


def _wait_until(condition: Callable[[], bool], process: subprocess.Popen, what: str, timeout_s: float = 60) -> None:
    """Poll ``condition`` (a look at /proc or a received message) until it holds."""
    give_up = time.monotonic() + timeout_s
    while not condition():
        assert process.poll() is None, f"exited ({process.returncode}) before {what}: {process.communicate()}"
        assert time.monotonic() < give_up, f"no {what} within {timeout_s} s"
        time.sleep(0.001)


def _handles_sigterm(pid: int) -> bool:
    """The tool's own handler exists: SIGTERM caught (Python itself leaves SIGTERM alone; the
    handler installs SIGINT's first)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) & 1 << (signal.SIGTERM - 1))
    raise AssertionError(f"/proc/{pid}/status has no SigCgt line")


def _has_loaded(pid: int, library: str) -> bool:
    """``library`` is mapped into the process: its import is under way."""
    return library in Path(f"/proc/{pid}/maps").read_text()


PARENTS = {
    # Ctrl-C in a terminal: SIGINT with its default disposition.
    "terminal": (signal.SIGINT, None),
    # kill -INT of a background job of a script, which starts with SIGINT ignored.
    "script": (signal.SIGINT, lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)),
    # a launch system's SIGTERM.
    "launch": (signal.SIGTERM, None),
}


def _start(command: list[str], parent: str, domain_id: int) -> subprocess.Popen:
    return subprocess.Popen([_executable(command[0]), *command[1:]], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=PARENTS[parent][1], cwd=REPO,
                            env={**os.environ, "ROS_DOMAIN_ID": str(domain_id)})


def _interrupt(process: subprocess.Popen, parent: str) -> tuple[float, str]:
    """Send the parent's signal; seconds to exit and the tool's stderr."""
    process.send_signal(PARENTS[parent][0])
    sent = time.monotonic()
    try:
        _, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    return time.monotonic() - sent, stderr


@pytest.mark.parametrize("moment", ["handler", "imports", "playing"])
@pytest.mark.parametrize("parent", list(PARENTS))
def test_replay_stops_within_a_second_at_any_moment(session, parent, moment):
    """The moments: as soon as the tool has its handler (the earliest any Python program can
    act); while rclpy loads; after the first message has arrived here."""
    received = []
    node = rclpy.create_node("listener", context=session.context)
    node.create_subscription(Image, "/left/image_rect", received.append,
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    session.add(node)
    process = _start(["hsm_replay", str(SAMPLE), "--loop", "--rate", "3"], parent, session.domain_id)
    if moment == "handler":
        _wait_until(lambda: _handles_sigterm(process.pid), process, "handler for SIGTERM")
    elif moment == "imports":
        _wait_until(lambda: _has_loaded(process.pid, "_rclpy_pybind11"), process, "rclpy loading")
    else:
        _wait_until(lambda: bool(received), process, "message on /left/image_rect")
    took, stderr = _interrupt(process, parent)
    assert process.returncode == 0, stderr
    assert took < STOP_WITHIN_S, f"took {took:.2f} s to exit"
    assert "Traceback" not in stderr, stderr


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> tuple[str, str]:
    folder = tmp_path_factory.mktemp("pair")
    left, right = textured_pair(96, 160, shift=8)
    cv2.imwrite(str(folder / "left.png"), left)
    cv2.imwrite(str(folder / "right.png"), right)
    return str(folder / "left.png"), str(folder / "right.png")


#: tool -> (its command after the executable, the library whose loading is mid-start-up, exit status on SIGINT)
TOOLS: dict[str, tuple[list[str], str, int]] = {
    "hsm_node": ([], "libtorch_cpu", 0),
    "hsm_disparity": (["{left}", "{right}", "--out", "{tmp}/out", "--random-weights"], "libtorch_cpu", 130),
    "hsm_bench": (["model", "--sizes", "192x128", "--repeats", "1"], "libtorch_cpu", 130),
    "hsm_eval": (["skimage:motorcycle", "--random-weights", "--out", "{tmp}/eval"], "libtorch_cpu", 130),
    "hsm_train": (["--out", "{tmp}/run", "--pool", "{tmp}/pool", "--render", "2"], "libtorch_cpu", 130),
    "hsm_make_bag": (["{tmp}/bag", "--frames", "50"], "cv2", 130),
}


@pytest.mark.parametrize("tool", list(TOOLS))
def test_every_tool_stops_quietly_during_its_imports(tool, pair, tmp_path):
    """SIGINT to a background job of a script, while the heaviest library of the tool's start-up loads."""
    arguments, library, status = TOOLS[tool]
    command = [tool, *(argument.format(left=pair[0], right=pair[1], tmp=tmp_path) for argument in arguments)]
    process = _start(command, "script", os.getpid() % 100 + 1)
    _wait_until(lambda: _has_loaded(process.pid, library), process, f"{library} loading")
    took, stderr = _interrupt(process, "script")
    assert process.returncode == status, stderr
    assert took < STOP_WITHIN_S, f"took {took:.2f} s to exit"
    assert "Traceback" not in stderr, stderr


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # it ended while we looked
            continue
        if int(fields[1]) == pid:
            children.append(int(stat.parent.name))
    return children


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("moment", ["node starting", "node loading torch", "measuring"])
def test_hsm_bench_node_stops_quietly_and_takes_its_node_with_it(moment, tmp_path):
    """SIGINT to ``hsm_bench node``'s PID alone, as to a script's background job (its hsm_node
    child gets nothing): the bench ends with 130, no abort ("terminate called without an active
    exception", exit 134, as reported once 3.4 s in) and no hsm_node left behind. Moments: its
    node process just started; the node loading torch; the node answering frames. Bugs caught: a
    bench that leaves its node running, or dies with the ROS context's threads still running."""
    process = _start(["hsm_bench", "node", str(SAMPLE), "--frames", "200", "--deadline-ms", "0",
                      "--json", str(tmp_path / "bench.json")], "script", os.getpid() % 100 + 1)
    children: list[int] = []

    def node_started() -> bool:
        children[:] = _children(process.pid)
        return bool(children)

    _wait_until(node_started, process, "hsm_bench starting its hsm_node")
    if moment == "node loading torch":
        _wait_until(lambda: _has_loaded(children[0], "libtorch_cpu"), process, "the node loading torch")
    elif moment == "measuring":
        progress: list[str] = []

        def measured_a_frame() -> bool:  # its progress bar (carriage returns, no newline) counts frames
            progress.append(os.read(process.stderr.fileno(), 4096).decode(errors="replace"))
            return " 1/" in "".join(progress)

        _wait_until(measured_a_frame, process, "the bench's first measured frame", 120)
    took, stderr = _interrupt(process, "script")
    assert process.returncode == 130, stderr
    assert "terminate called" not in stderr and "Traceback" not in stderr, stderr
    assert not [child for child in children if _alive(child)], f"hsm_node {children} still running"
