"""What precision and backend auto pick and where bf16 runs: the rules on the flag sets of the
three kinds of machines (and edge cases), whatever CPU runs the tests; and a tool asked for bf16
on this CPU where it cannot."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from conftest import textured_pair

from hsm_ros.inference.backends import backend_to_run
from hsm_ros.inference.precision import bf16_refusal, machine_report, resolve_precision

# /proc/cpuinfo flags (the ones that matter here) of the three kinds of machines the suite runs on.
AVX2_EPYC = frozenset({"sse4_2", "avx", "avx2", "fma", "f16c"})
AVX512_EPYC = AVX2_EPYC | {"avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16"}
AMX_XEON = AVX512_EPYC | {"avx512_fp16", "amx_tile", "amx_bf16", "amx_int8"}
MODEL = "AMD EPYC 7B13 64-Core Processor"


@pytest.mark.parametrize(("flags", "precision", "backend"), [
    (AVX2_EPYC, "fp32", "openvino"), (AVX512_EPYC, "bf16", "fast"), (AMX_XEON, "bf16", "fast"),
], ids=["AVX2 EPYC", "AVX-512 BF16 EPYC", "AMX Xeon"])
def test_auto_resolves_by_the_cpus_flags_alone(flags, precision, backend):
    """Precision auto on each kind of CPU, and backend auto with exported stages there (OpenVINO
    runs fp32 graphs: it is the pick only where the network would run in fp32), from the flags
    given, whatever CPU runs the test; CUDA is fp16 on every one."""
    # Bugs caught: auto resolved by this CPU's flags instead of the ones given, auto fixed to one
    # precision on every CPU, backend auto picking OpenVINO's fp32 graphs where torch runs bf16.
    assert resolve_precision("auto", "cpu", flags=flags) == precision
    assert resolve_precision("auto", "cuda", flags=flags) == "fp16"
    assert backend_to_run("auto", exported=True, device="cpu", precision="auto", flags=flags) == backend
    assert backend_to_run("auto", exported=True, device="cpu", precision="fp32", flags=flags) == "openvino"
    assert backend_to_run("auto", exported=False, device="cpu", precision="auto", flags=flags) == "fast"


def test_bf16_runs_where_onednn_has_bf16_convolutions_and_is_refused_in_one_sentence_elsewhere():
    # Bugs caught: any one flag of a set taken for the set (partial AVX-512 accepted), the
    # avx_ne_convert alternative forgotten, auto picking bf16 without the convolution flags, a
    # message without the flags or the CPU, the rule applied to CUDA.
    refusal = bf16_refusal(AVX2_EPYC, MODEL)
    assert refusal == ("precision bf16 needs a CPU with avx512bw + avx512vl + avx512dq or avx_ne_convert (oneDNN's "
                       f"bf16 convolutions); this one ({MODEL}) has neither set: use fp32, or auto, which picks fp32 "
                       "here")
    with pytest.raises(ValueError) as raised:
        resolve_precision("bf16", "cpu", flags=AVX2_EPYC, model=MODEL)
    assert str(raised.value) == refusal
    assert resolve_precision("auto", "cpu", flags=AVX2_EPYC) == "fp32"
    for flags in (AVX512_EPYC, AMX_XEON):
        assert bf16_refusal(flags, MODEL) is None
        assert resolve_precision("bf16", "cpu", flags=flags) == resolve_precision("auto", "cpu", flags=flags) == "bf16"
    assert bf16_refusal(AVX2_EPYC | {"avx512f", "avx512bw", "avx512vl"}, MODEL) is not None  # no avx512dq
    # avx_ne_convert without AVX-512: bf16 runs when asked for, but auto keeps fp32 (no native bf16 dot products).
    assert resolve_precision("bf16", "cpu", flags=AVX2_EPYC | {"avx_ne_convert"}) == "bf16"
    assert resolve_precision("auto", "cpu", flags=AVX2_EPYC | {"avx_ne_convert"}) == "fp32"
    # A native bf16 flag without the convolution flags (no such CPU known): auto stays fp32.
    assert resolve_precision("auto", "cpu", flags=AVX2_EPYC | {"avx512_bf16"}) == "fp32"
    assert resolve_precision("auto", "cpu", flags=AMX_XEON - {"avx512_bf16"}) == "bf16"  # AMX alone is native bf16
    assert bf16_refusal(frozenset(), MODEL) is None  # flags unknown (macOS, ARM): torch decides
    assert resolve_precision("bf16", "cpu", flags=frozenset()) == "bf16"
    assert resolve_precision("auto", "cpu", flags=frozenset()) == "fp32"
    assert resolve_precision("bf16", "cuda", flags=AVX2_EPYC) == "bf16"
    assert "(model unknown)" in bf16_refusal(AVX2_EPYC, "")


THIS_CPU_REFUSAL = bf16_refusal()
refuses_bf16 = pytest.mark.skipif(THIS_CPU_REFUSAL is None, reason="this CPU runs bf16 (it has avx512bw + avx512vl + "
                                  "avx512dq or avx_ne_convert): nothing to refuse")


def _executable(tool: str) -> str:
    executable = shutil.which(tool, path=str(Path(sys.executable).parent))
    assert executable, f"{tool} is not installed next to this Python"
    return executable


@refuses_bf16
def test_tools_refuse_bf16_at_start_up_in_one_sentence(tmp_path):
    # The refusal comes at start-up, before the network is loaded, as one sentence (not a
    # RuntimeError traceback from the first mkldnn_convolution).
    left, right = textured_pair(64, 128, shift=4)
    cv2.imwrite(str(tmp_path / "left.png"), left)
    cv2.imwrite(str(tmp_path / "right.png"), right)
    commands = [
        ([_executable("hsm_disparity"), str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--out",
          str(tmp_path / "out"), "--random-weights", "--precision", "bf16"], 2),
        ([_executable("hsm_eval"), "skimage:motorcycle", "--random-weights", "--precision", "bf16"], 2),
        ([_executable("hsm_node"), "--ros-args", "-p", "precision:=bf16"], 1),
    ]
    for command, status in commands:
        done = subprocess.run(command, capture_output=True, text=True, timeout=120,
                              env={**os.environ, "ROS_DOMAIN_ID": str(os.getpid() % 100 + 1)})
        output = done.stdout + done.stderr
        assert done.returncode == status and THIS_CPU_REFUSAL in output, f"{command[0]}: {done.returncode} {output}"
        assert "Traceback" not in output, output
    assert not (tmp_path / "out").exists()


def test_the_machine_report_names_the_cpu_and_only_its_notable_flags(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: 0\nmodel name\t: {MODEL}\nflags\t\t: {' '.join(sorted(AMX_XEON))}\n")
    report = machine_report(cpuinfo)
    assert report["processor"] == MODEL and report["cpus"] == os.cpu_count() and report["platform"]
    assert report["cpu_flags"] == ["amx_bf16", "amx_int8", "amx_tile", "avx2", "avx512_bf16", "avx512_fp16",
                                   "avx512_vnni", "avx512f", "fma"]  # not sse4_2, avx512bw, ...
    (tmp_path / "none").write_text("")
    assert machine_report(tmp_path / "none")["processor"] and machine_report(tmp_path / "none")["cpu_flags"] == []
