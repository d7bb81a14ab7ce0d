"""``backend: auto`` on the CPU: its candidates follow the CPU flags and what is given, the pick
is the candidate measured fastest (fake timings injected, whatever this machine's speed), the
measurement is recorded and reused under the same key and taken again under another (weights,
exported graphs), and an unwritable cache still picks."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest
from conftest import EXPORTED_IMAGE_SIZE
from test_server import Log, Stages

from hsm_ros.inference.backend_auto import (
    Candidate,
    Candidates,
    cpu_candidates,
    median_times,
    pick_backend,
    record_key,
)
from hsm_ros.inference.matcher import MatcherSettings, StereoMatcher, auto_pick
from hsm_ros.serving.server import StereoServer
from hsm_ros.serving.settings import NodeSettings

AVX2 = frozenset({"avx", "avx2", "fma"})
BF16 = AVX2 | {"avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_bf16"}
WANTED = ((128, 192), 256)
EVERYTHING = {"has_torch": True, "runtimes": frozenset({"onnxruntime", "openvino"}),
              "export_sets": frozenset({WANTED}), "wanted": WANTED}
FAST32, FAST16, ORT, OV = (Candidate("fast", "fp32"), Candidate("fast", "bf16"), Candidate("onnxruntime", "fp32"),
                           Candidate("openvino", "fp32"))


def names(candidates: Candidates) -> list[str]:
    return [candidate.name for candidate in candidates.usable]


def test_candidates_follow_the_flags_and_what_is_given():
    """Bugs caught: fast bf16 offered by this CPU's flags instead of the ones given (or on an AVX2
    CPU), an explicit precision not restricting the candidates, an exported runtime offered
    without the export's set for the camera size, or without the runtime installed."""
    assert names(cpu_candidates(precision="auto", flags=AVX2, **EVERYTHING)) == [
        "fast fp32", "onnxruntime fp32", "openvino fp32"]
    on_avx2 = cpu_candidates(precision="auto", flags=AVX2, **EVERYTHING)
    assert on_avx2.refused == {"fast bf16": "no native bf16 on this CPU (needs amx_bf16 or avx512_bf16)"}
    assert names(cpu_candidates(precision="auto", flags=BF16, **EVERYTHING)) == [
        "fast fp32", "fast bf16", "onnxruntime fp32", "openvino fp32"]
    assert names(cpu_candidates(precision="fp32", flags=BF16, **EVERYTHING)) == [
        "fast fp32", "onnxruntime fp32", "openvino fp32"]
    only_bf16 = cpu_candidates(precision="bf16", flags=BF16, **EVERYTHING)
    assert names(only_bf16) == ["fast bf16"]
    assert only_bf16.refused["openvino fp32"] == "precision bf16 asked for"
    other_size = cpu_candidates(precision="auto", flags=AVX2, **{**EVERYTHING, "wanted": ((384, 640), 128)})
    assert names(other_size) == ["fast fp32"]
    assert other_size.refused["openvino fp32"] == ("the export has no set for 640x384 network inputs at 128 px (it "
                                                   "has 192x128 at 256 px)")
    without = cpu_candidates(precision="auto", flags=AVX2, **{**EVERYTHING, "runtimes": frozenset({"openvino"}),
                                                              "has_torch": False})
    assert names(without) == ["openvino fp32"]
    assert without.refused["onnxruntime fp32"] == "onnxruntime is not installed"
    assert without.refused["fast fp32"] == "torch is not installed"
    assert cpu_candidates(precision="auto", flags=AVX2, **{**EVERYTHING, "export_sets": None}).refused[
        "openvino fp32"] == "no exported stages given"


def fake_measure(times: dict[str, float], measured: list[str]):
    """A measure that answers ``times`` and lists what it measured (nothing runs)."""
    def measure(runs) -> dict[str, float]:
        measured.extend(runs)
        return {name: times[name] for name in runs}
    return measure


def test_the_pick_is_the_fastest_candidate_measured_and_one_candidate_is_not_measured(tmp_path, monkeypatch):
    """Bugs caught: the pick being the first (or the slowest) candidate instead of the fastest,
    a lone candidate measured, the note not naming the pick, the times and the refusals, a GPU
    measured (CUDA keeps the rule)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    candidates = Candidates((FAST32, ORT, OV), {"fast bf16": "no native bf16 on this CPU"})
    for times in ({"fast fp32": 0.3, "onnxruntime fp32": 0.1, "openvino fp32": 0.2},
                  {"fast fp32": 0.1, "onnxruntime fp32": 0.3, "openvino fp32": 0.2}):
        measured: list[str] = []
        pick = pick_backend(candidates, key=None, build=lambda candidate: lambda: 0.0,
                            measure=fake_measure(times, measured), size=(480, 640), network_range=128)
        assert pick.candidate.name == min(times, key=times.__getitem__)
        assert measured == ["fast fp32", "onnxruntime fp32", "openvino fp32"]
    assert pick.note == ("backend auto: fast fp32 (measured 100 ms to stage 3 at 640x480, network range 128 px, vs "
                         "onnxruntime fp32 300 ms, openvino fp32 200 ms; fast bf16: no native bf16 on this CPU; not "
                         "recorded: weights without a file)")
    measured = []
    lone = pick_backend(Candidates((FAST32,)), key=None, build=lambda candidate: lambda: 0.0,
                        measure=fake_measure({}, measured), size=(480, 640), network_range=128)
    assert (lone.candidate, measured) == (FAST32, [])
    assert lone.note == "backend auto: fast fp32 (the only candidate)"
    assert auto_pick(weights=None, network=None, metadata=None, device="cuda", max_disparity=128, scale=1.0,
                     precision="auto", exported=None, image_size=None, measure=median_times) is None


def test_the_record_is_reused_under_its_key_and_measured_again_when_weights_or_graphs_change(
        exported_stages, tmp_path, monkeypatch):
    """Bugs caught: no record (every start measures), a record read under another key (the
    weights' or the exported graphs' checksum left out of the key), a broken record read (or
    raising) instead of measured again."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    candidates = Candidates((FAST32, OV))
    times = {"fast fp32": 0.2, "openvino fp32": 0.1}
    copy = tmp_path / "copy"
    shutil.copytree(exported_stages, copy)

    def pick(weights_sha256: str, exported: Path) -> tuple[str, list[str]]:
        measured: list[str] = []
        key = record_key(candidates=candidates, weights_sha256=weights_sha256, exported=exported,
                         image_size=EXPORTED_IMAGE_SIZE, max_disparity=256, scale=1.0)
        chosen = pick_backend(candidates, key=key, build=lambda candidate: lambda: 0.0,
                              measure=fake_measure(times, measured), size=EXPORTED_IMAGE_SIZE, network_range=256)
        return chosen.note, measured

    note, measured = pick("a" * 64, copy)
    assert measured == ["fast fp32", "openvino fp32"] and "; recorded in " in note
    note_again, measured = pick("a" * 64, copy)
    assert measured == [] and note_again == note.replace("(measured ", "(measured earlier ")
    record = Path(note.split("; recorded in ")[1][:-1])
    record.write_text(record.read_text().replace('"times_s"', '"times"'))  # broken: measured again
    assert pick("a" * 64, copy)[1] == ["fast fp32", "openvino fp32"]
    assert pick("b" * 64, copy)[1] == ["fast fp32", "openvino fp32"]
    graph = next(copy.glob("*/stage_3.onnx"))
    graph.write_bytes(graph.read_bytes() + b"\0")
    assert pick("a" * 64, copy)[1] == ["fast fp32", "openvino fp32"]


def test_stereo_matcher_auto_runs_the_pick_and_reuses_its_record(exported_stages, tmp_path, monkeypatch):
    """Bugs caught: the matcher running another backend than the pick, its weights' checksum not
    reaching the key (nothing recorded: every construction measures), backend_choice unset."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    times = {"fast fp32": 0.3, "onnxruntime fp32": 0.1, "openvino fp32": 0.2}
    measured: list[str] = []

    def build() -> StereoMatcher:
        return StereoMatcher(backend="auto", exported=exported_stages, precision="fp32", warn=False,
                             image_size=EXPORTED_IMAGE_SIZE, measure=fake_measure(times, measured))

    first = build()
    assert (first.backend, first.precision) == ("onnxruntime", "fp32")
    assert sorted(measured) == sorted(times) and first.backend_choice is not None
    assert first.backend_choice.startswith("backend auto: onnxruntime fp32 (measured 100 ms to stage 3 at 160x96")
    measured.clear()
    second = build()
    assert (second.backend, measured) == ("onnxruntime", [])
    assert StereoMatcher(backend="fast", precision="fp32", warn=False).backend_choice is None


@pytest.mark.parametrize(("fastest", "runs_torch"), [("openvino fp32", False), ("fast fp32", True)])
def test_a_recorded_exported_pick_starts_without_torch(exported_stages, tmp_path, monkeypatch, fastest, runs_torch):
    """Bug caught: backend auto importing torch at every start although its record names an
    exported backend (hsm_node's second start 2 s slower than with backend openvino)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    settings = MatcherSettings(backend="auto", exported=str(exported_stages), precision="fp32",
                               image_size=EXPORTED_IMAGE_SIZE)
    assert settings.runs_torch(), "without a record auto measures the torch candidates too"
    times = {"fast fp32": 0.3, "onnxruntime fp32": 0.2, "openvino fp32": 0.2, fastest: 0.1}
    StereoMatcher(backend="auto", exported=exported_stages, precision="fp32", warn=False,
                  image_size=EXPORTED_IMAGE_SIZE, measure=fake_measure(times, []))
    assert settings.runs_torch() is runs_torch
    assert MatcherSettings(backend="openvino", exported=str(exported_stages)).runs_torch() is False
    assert MatcherSettings(backend="fast").runs_torch() is True


def test_an_unwritable_cache_still_picks_and_says_so_once(tmp_path, monkeypatch, caplog):
    """Bugs caught: an unwritable cache raising (the matcher not built), the pick changed by it,
    the failure unsaid."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    candidates = Candidates((FAST32, OV))
    key = record_key(candidates=candidates, weights_sha256="a" * 64, exported=None, image_size=(96, 160),
                     max_disparity=256, scale=1.0)
    with caplog.at_level(logging.WARNING, logger="hsm_ros.inference.backend_auto"):
        pick = pick_backend(candidates, key=key, build=lambda candidate: lambda: 0.0,
                            measure=fake_measure({"fast fp32": 0.1, "openvino fp32": 0.2}, []), size=(96, 160),
                            network_range=256)
    assert pick.candidate == FAST32
    assert "; not recorded: cannot write " in pick.note
    assert [record.getMessage() for record in caplog.records if "measures again" in record.getMessage()] == [
        f"hsm_ros: backend auto measures again at the next start: {pick.note.split('not recorded: ')[1][:-1]}"]


def test_median_times_warm_up_then_take_turns_and_the_median():
    """Bugs caught: the warm-up run timed (its first-call set-up counted), the mean taken, the
    candidates timed one after the other (a load change falling on one alone)."""
    order: list[str] = []

    def run(name: str, latencies):
        values = iter(latencies)
        return lambda: order.append(name) or next(values)

    times = median_times({"a": run("a", [5.0, 0.3, 0.1, 0.11]), "b": run("b", [4.0, 0.2, 0.2, 0.5])})
    assert times == pytest.approx({"a": 0.11, "b": 0.2})
    assert order == ["a", "b"] * 4


def test_the_node_measures_at_warmup_size_and_logs_the_pick():
    """Bugs caught: warmup_size handed on as (W, H) (auto measuring a transposed camera), the
    pick not logged at start-up."""
    assert NodeSettings.from_values({"backend": "auto", "warmup_size": "640x480"}).matcher_settings().image_size == (
        480, 640)
    assert NodeSettings.from_values({}).matcher_settings().image_size is None
    chosen = Stages()
    chosen.backend_choice = "backend auto: fast fp32 (the only candidate)"
    log = Log()
    server = StereoServer(NodeSettings.from_values({}), log=log, clock_ns=lambda: 0, matcher_factory=lambda _: chosen)
    server.configure()
    server.cleanup()
    assert ("info", chosen.backend_choice) in log.lines


def test_hsm_process_resolves_auto_once_for_its_workers(exported_stages, tmp_path, monkeypatch, capsys):
    """Bugs caught: parallel workers handed 'auto' (each measuring while they share the cores),
    the pick not said on stderr."""
    from hsm_ros.inference.matcher import MatcherSettings
    from hsm_ros.processing import ProcessSettings
    from hsm_ros.processing.run import _check_before_workers

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    settings = ProcessSettings(matcher=MatcherSettings(backend="auto", exported=str(exported_stages), precision="fp32"))
    resolved = _check_before_workers(settings).matcher
    assert resolved.backend in ("fast", "onnxruntime", "openvino") and resolved.precision == "fp32"
    assert (resolved.exported is None) == (resolved.backend == "fast")
    assert f"hsm_process: backend auto: {resolved.backend} fp32 (measured " in capsys.readouterr().err
