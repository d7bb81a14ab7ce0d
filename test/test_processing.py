"""hsm_process: bags -> depth bags (content, headers, every output), the same bytes in one process,
in worker processes and on a local Ray instance, resume after an interruption, and damage that
is reported while the other bags go on."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import awkward_bag
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hsm_ros.datasets import open_dataset
from hsm_ros.datasets.synthetic_bag import make_bag
from hsm_ros.evaluation.recorded import RecordedStages
from hsm_ros.evaluation.report import evaluate
from hsm_ros.inference.matcher import MatcherSettings, StereoMatcher
from hsm_ros.messages import BagReader, BagWriter, disparity_array, point_cloud_array, rosbags_messages
from hsm_ros.processing import MANIFEST_NAME, ProcessSettings, build_matcher, run
from hsm_ros.topics import BAG_TOPICS, DEPTH_BAG_TOPICS, stage_disparity

WIDTH, HEIGHT, RANGE = 192, 128, 64
#: One thread per worker: the bytes depend on torch's thread count (see hsm_ros.processing.run).
SETTINGS = ProcessSettings(matcher=MatcherSettings(max_disparity=RANGE, precision="fp32"), stage_topics=True,
                           points=True, copy_inputs=True, threads=1)


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    """Three small synthetic drives of 2, 3 and 2 frames."""
    root = tmp_path_factory.mktemp("inputs")
    return [make_bag(root / name, frames=frames, width=WIDTH, height=HEIGHT, max_disparity=48, seed=seed,
                     progress=False) for name, frames, seed in (("first", 2, 1), ("second", 3, 2), ("third", 2, 3))]


@pytest.fixture(scope="module")
def one_process(bags, tmp_path_factory) -> Path:
    """The depth bags of one in-process run: the reference the others are held to."""
    out = tmp_path_factory.mktemp("one_process")
    summary = run(bags, out, SETTINGS, progress=False)
    assert [outcome.frames for outcome in summary.outcomes] == [2, 3, 2] and not summary.failed_bags
    return out


def _image_data(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Per topic, each message's log time and CDR bytes, in order."""
    found = defaultdict(list)
    with BagReader(bag) as reader:
        for message in reader.messages():
            found[message.topic].append((message.log_time_ns, message.data))
    return dict(found)


def test_a_depth_bag_holds_every_output_under_the_left_images_header(bags, one_process):
    """Readable by mcap's own ROS 2 reader; per input pair: /disparity (= the matcher's last stage),
    the stage topics, depth (f * B / d) with the left camera info, confidence and points, every
    one stamped and framed as the left image; the inputs copied unchanged."""
    by_topic = defaultdict(list)
    with open(next((one_process / "second").glob("*.mcap")), "rb") as stream:
        for _, channel, _, message in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            by_topic[channel.topic].append(message)
    left_images = by_topic[BAG_TOPICS["left_image"]]
    assert len(left_images) == 3
    outputs = [*DEPTH_BAG_TOPICS.values(), *(stage_disparity(stage) for stage in (1, 2, 3))]
    for topic in outputs:
        headers = [(message.header.stamp.sec, message.header.stamp.nanosec, message.header.frame_id)
                   for message in by_topic[topic]]
        assert headers == [(image.header.stamp.sec, image.header.stamp.nanosec, image.header.frame_id)
                           for image in left_images], topic
    frame = next(iter(open_dataset(bags[1]).frames()))
    matcher = build_matcher(SETTINGS)
    expected = list(matcher.stages(frame.left, frame.right))
    recorded = disparity_array(by_topic["/disparity"][0])
    np.testing.assert_array_equal(recorded, expected[-1].disparity)
    np.testing.assert_array_equal(disparity_array(by_topic[stage_disparity(1)][0]), expected[0].disparity)
    depth = np.frombuffer(bytes(by_topic["/depth"][0].data), np.float32).reshape(HEIGHT, WIDTH)
    disparity = expected[-1].disparity
    metres = np.where(disparity >= SETTINGS.depth_min_disparity, frame.focal_length * frame.baseline / disparity, np.nan)
    np.testing.assert_allclose(depth, metres, rtol=1e-5)
    assert list(by_topic["/depth/camera_info"][0].p) == list(by_topic[BAG_TOPICS["left_info"]][0].p)
    xyz, rgb = point_cloud_array(by_topic["/points2"][0])
    np.testing.assert_allclose(xyz[..., 2], depth, rtol=1e-5)
    np.testing.assert_array_equal(rgb, frame.left)
    with BagReader(bags[1]) as original:
        inputs = {message.topic: message.data for message in original.messages()}
    copied = _image_data(one_process / "second")
    assert all(copied[topic][-1][1] == data for topic, data in inputs.items())


def test_local_workers_and_ray_write_the_bytes_of_one_process(bags, one_process, tmp_path):
    """Every message of every depth bag, byte for byte and in order, from 2 worker processes and
    from a local Ray instance of 2 CPUs, as from one process."""
    pytest.importorskip("ray", reason="Ray is the cluster extra (pip install 'hsm_ros[cluster]')")
    workers = run(bags, tmp_path / "workers", SETTINGS, workers=2, progress=False)
    on_ray = run(bags, tmp_path / "ray", SETTINGS, ray_address="local", progress=False)
    for summary in (workers, on_ray):
        assert sorted(outcome.frames for outcome in summary.outcomes) == [2, 2, 3] and not summary.failed_bags
    for bag in bags:
        reference = _image_data(one_process / bag.name)
        assert _image_data(tmp_path / "workers" / bag.name) == reference, bag.name
        assert _image_data(tmp_path / "ray" / bag.name) == reference, bag.name


def test_hsm_eval_scores_a_depth_bag_as_it_scores_its_input(bags, one_process, tmp_path):
    """The recorded stages of a depth bag score exactly what the network gives on its input."""
    dataset = open_dataset(one_process / "second")
    recorded = evaluate(dataset, recorded=RecordedStages(one_process / "second"), out=tmp_path / "recorded")
    live = evaluate(open_dataset(bags[1]), matcher=StereoMatcher(max_disparity=RANGE, precision="fp32", warn=False),
                    out=tmp_path / "live")
    assert recorded["frames"] == live["frames"] == 3
    for stage in ("stage 1", "stage 2", "stage 3"):
        assert recorded["methods"][stage]["all"] == pytest.approx(live["methods"][stage]["all"]), stage


def _process(arguments: list[str], **options) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "from hsm_ros.cli.process import main; raise SystemExit(main())",
                             *arguments], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **options)


def _arguments(bags: list[Path], out: Path, *extra: str) -> list[str]:
    """The command line of hsm_process for :data:`SETTINGS`."""
    return [*map(str, bags), "--out", str(out), "--max-disparity", str(RANGE), "--precision", SETTINGS.matcher.precision,
            "--stage-topics", "--points", "--copy-inputs", "--threads", "1", *extra]


def test_an_interrupted_run_resumes_to_the_same_bags(bags, one_process, tmp_path):
    """SIGINT once the first bag is in the manifest: no partial bag under a final name, no
    temporary directory left; a bag whose writer was killed (its temporary directory) and one
    finished but never entered are done again on --resume, the finished one is kept as it is,
    and the result is one process's, byte for byte."""
    out = tmp_path / "out"
    process = _process(_arguments(bags, out), env={**os.environ, "PYTHONUNBUFFERED": "1"})
    manifest = out / MANIFEST_NAME
    assert process.stdout is not None
    for line in process.stdout:  # a line per bag, printed once it is in the manifest
        if line.startswith("first: "):
            break
    else:
        pytest.fail(f"hsm_process ended before its first bag: {process.communicate()}")
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=120) == 130, process.communicate()
    finished = json.loads(manifest.read_text())["bags"]
    names = {path.name for path in out.iterdir()}
    assert set(finished) <= {"first", "second"} and "first" in finished
    assert names - {MANIFEST_NAME} == set(finished), names  # nothing half-written, nothing temporary
    kept = (out / "first").stat().st_mtime_ns
    # What a killed run (SIGKILL, power loss) leaves: a writer's temporary directory, and a bag
    # moved into place before its manifest entry was written.
    (out / ".third.abc123").mkdir()
    shutil.copytree(one_process / "second", out / "second", dirs_exist_ok=True)
    if "second" in finished:
        del finished["second"]
        manifest.write_text(json.dumps({"version": 1, "bags": finished}))
    resumed = _process(_arguments(bags, out, "--resume"))
    stdout, stderr = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, stderr
    assert "2 bag(s) processed, 1 kept from before" in stdout
    assert (out / "first").stat().st_mtime_ns == kept
    assert sorted(path.name for path in out.iterdir()) == sorted([MANIFEST_NAME, "first", "second", "third"])
    for bag in bags:
        assert _image_data(out / bag.name) == _image_data(one_process / bag.name), bag.name


def test_a_damaged_bag_is_reported_and_the_others_are_processed(bags, tmp_path):
    """An input that is no bag and one cut off mid-file: both named in the summary with the
    reason, exit status 1; the cut one keeps the frames before the damage, the good one is whole."""
    not_a_bag = tmp_path / "notes.mcap"
    not_a_bag.write_bytes(b"not an mcap file")
    cut = tmp_path / "cut"
    cut.mkdir()
    # Frames of 640x384 span the writer's 1 MB chunks: a cut loses only the last ones.
    source = next(make_bag(tmp_path / "long", frames=4, width=640, height=384, max_disparity=48, progress=False)
                  .glob("*.mcap"))
    data = source.read_bytes()
    (cut / "cut.mcap").write_bytes(data[: len(data) * 7 // 10])
    process = _process([str(bags[0]), str(not_a_bag), str(cut), "--out", str(tmp_path / "out"), "--max-disparity",
                        str(RANGE), "--threads", "1"])  # precision: any (failures and message counts)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 1, stderr
    assert "failed bag" in stdout and "notes.mcap" in stdout and "bad magic" in stdout
    assert "bag ends early" in stdout
    assert not (tmp_path / "out" / "notes").exists()
    with BagReader(tmp_path / "out" / "first") as reader:
        assert sum(message.topic == "/disparity" for message in reader.messages()) == 2
    with BagReader(tmp_path / "out" / "cut") as reader:
        assert 1 <= sum(message.topic == "/disparity" for message in reader.messages()) < 4


def test_a_broken_frame_is_recorded_and_the_bag_goes_on(bags, tmp_path):
    """The second frame's right image a different size than its left: that stamp is a failure
    with the reason, the frames before and after are written."""
    broken = tmp_path / "broken"
    build = rosbags_messages()
    stamps = []
    with BagReader(bags[1]) as reader, BagWriter(broken) as writer:
        for message in reader.messages():
            if message.topic == BAG_TOPICS["left_image"]:
                stamps.append(message.log_time_ns)
            if message.topic == BAG_TOPICS["right_image"] and len(stamps) == 2:
                header = message.decode().header
                writer.write(message.topic, build.image(np.zeros((HEIGHT, WIDTH // 2, 3), np.uint8), encoding="rgb8",
                                                        header=header), message.log_time_ns)
                continue
            writer.copy(message)
    summary = run([broken], tmp_path / "out", dataclasses.replace(SETTINGS, copy_inputs=False), progress=False)
    outcome, = summary.outcomes
    assert outcome.ok and outcome.frames == 2
    failure, = outcome.failures
    assert failure.stamp == stamps[1] and "differ in size" in failure.reason
    assert f"at stamp {stamps[1]}" in summary.text()


def test_outputs_already_there_are_kept_only_when_asked(bags, one_process, tmp_path):
    """A second run into the same directory is refused without --resume or --overwrite; --resume
    under other output settings redoes every bag; two inputs of one name are refused."""
    out = tmp_path / "out"
    run(bags[:1], out, SETTINGS, progress=False)
    with pytest.raises(ValueError, match="already holds first: pass --resume to go on or --overwrite to redo"):
        run(bags[:1], out, SETTINGS, progress=False)
    assert run(bags[:1], out, SETTINGS, resume=True, progress=False).kept == ["first"]
    redone = run(bags[:1], out, dataclasses.replace(SETTINGS, points=False), resume=True, progress=False)
    assert redone.kept == [] and redone.outcomes[0].frames == 2
    with pytest.raises(ValueError, match="share an output name"):
        run([bags[0], tmp_path / "elsewhere" / "first"], tmp_path / "other", SETTINGS, progress=False)


def test_bad_settings_and_a_foreign_manifest_are_refused_by_name(bags, tmp_path):
    for values, message in (({"stage": 4}, "stage must be one of"),
                            ({"matcher": MatcherSettings(max_disparity=0)}, "max_disparity"),
                            ({"matcher": MatcherSettings(scale=-1)}, "scale must be positive"),
                            ({"matcher": MatcherSettings(precision="int8")}, "precision must be one of"),
                            ({"threads": 0}, "threads")):
        with pytest.raises(ValueError, match=message):
            ProcessSettings(**values)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / MANIFEST_NAME).write_text('{"version": 99}')
    with pytest.raises(ValueError, match="is not an hsm_process manifest: version 99"):
        run(bags[:1], tmp_path / "out", SETTINGS, progress=False)
    with pytest.raises(ValueError, match="workers must be >= 1"):
        run(bags[:1], tmp_path / "other", SETTINGS, workers=0, progress=False)


def test_every_stamp_of_an_awkward_recording_is_processed_or_named_with_its_reason(tmp_path):
    """Images before the camera infos, two cameras stamping 3 us apart, a right image missing:
    hsm_process and hsm_eval give the same frames, and name every other stamp with why."""
    drive = make_bag(tmp_path / "drive", frames=6, width=WIDTH, height=HEIGHT, max_disparity=48, progress=False)
    kept, given_up = awkward_bag(drive, tmp_path / "awkward")
    summary = run([tmp_path / "awkward"], tmp_path / "out", dataclasses.replace(SETTINGS, copy_inputs=False),
                  progress=False)
    outcome, = summary.outcomes
    with BagReader(tmp_path / "out" / "awkward") as reader:
        written = [message.decode().header for message in reader.messages([DEPTH_BAG_TOPICS["disparity"]])]
    assert [header.stamp.sec * 10**9 + header.stamp.nanosec for header in written] == kept
    assert outcome.frames == len(kept)
    named = {failure.stamp: failure.reason for failure in outcome.failures}
    assert set(named) >= set(given_up), named
    for stamp, what in given_up.items():
        assert named[stamp].startswith(f"{what} {stamp}: "), named[stamp]
    assert "approximate_sync pairs them" in named[min(given_up)], "the 3 us offset is named as the cause"
    manifest = json.loads((tmp_path / "out" / MANIFEST_NAME).read_text())
    assert {failure["stamp"] for failure in manifest["bags"]["awkward"]["failures"]} >= set(given_up)

    report = evaluate(open_dataset(tmp_path / "awkward"), out=tmp_path / "eval",
                      matcher=StereoMatcher(max_disparity=RANGE, precision="fp32", warn=False))
    assert report["frames"] == len(kept)
    skipped = "\n".join(report["skipped"])
    assert all(f"{what} {stamp}: " in skipped for stamp, what in given_up.items()), skipped
    assert "gave no frame" in (tmp_path / "eval" / "report.md").read_text()


@pytest.mark.parametrize("parallel", [["--workers", "2"], ["--ray", "local"]], ids=["workers", "ray"])
def test_ctrl_c_of_a_parallel_run_keeps_the_manifest_contract(bags, tmp_path, parallel):
    """Ctrl-C in a terminal (SIGINT to the whole process group) once a bag is in the manifest:
    the run ends with 130, nothing of it runs on, every depth bag in DIR is in the manifest and
    no half-written (staging) directory is left. Bugs caught: workers that take SIGINT
    themselves (one starts the next bag and finishes it unrecorded), staging left by a task
    killed mid-bag."""
    out = tmp_path / "out"
    process = _process(_arguments(bags, out, *parallel), env={**os.environ, "PYTHONUNBUFFERED": "1"},
                       start_new_session=True)
    assert process.stdout is not None
    names = {bag.name for bag in bags}
    for line in process.stdout:  # a line per bag, printed once it is in the manifest
        if line.split(":")[0] in names:
            break
    else:
        pytest.fail(f"hsm_process ended before its first bag: {process.communicate()}")
    os.killpg(process.pid, signal.SIGINT)
    assert process.wait(timeout=60) == 130, process.communicate()
    deadline = time.monotonic() + 20

    def group_alive() -> bool:
        try:
            os.killpg(process.pid, 0)
            return True
        except ProcessLookupError:
            return False

    while group_alive():  # the workers end with the run
        assert time.monotonic() < deadline, "a worker of the run lives on after it ended"
        time.sleep(0.1)
    finished = set(json.loads((out / MANIFEST_NAME).read_text())["bags"])
    written = {path.name for path in out.iterdir()} - {MANIFEST_NAME}
    assert finished and written == finished, (written, finished)  # no staging, nothing unrecorded
