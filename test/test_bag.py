"""Bags hsm_make_bag writes (raw and compressed images), read back by rosbags AND by mcap's ROS 2 decoder;
split bags read whole and in order; reader errors."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from hsm_ros.datasets.bags import evaluation_frames
from hsm_ros.datasets.synthetic_bag import FIRST_STAMP_NS, make_bag
from hsm_ros.messages import (
    BagError,
    BagMessage,
    BagReader,
    BagWriter,
    as_rgb,
    decode_compressed,
    image_to_array,
    serialize,
)
from hsm_ros.topics import BAG_COMPRESSED_TOPICS as COMPRESSED_TOPICS
from hsm_ros.topics import BAG_TOPICS as TOPICS

FRAMES, WIDTH, HEIGHT, FPS = 3, 96, 64, 5.0
TYPES = {
    TOPICS["left_image"]: "sensor_msgs/msg/Image", TOPICS["right_image"]: "sensor_msgs/msg/Image",
    TOPICS["left_info"]: "sensor_msgs/msg/CameraInfo", TOPICS["right_info"]: "sensor_msgs/msg/CameraInfo",
    TOPICS["ground_truth"]: "stereo_msgs/msg/DisparityImage",
}


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return make_bag(tmp_path_factory.mktemp("bags") / "drive", frames=FRAMES, width=WIDTH, height=HEIGHT,
                    max_disparity=48, fps=FPS, seed=2, progress=False)


def test_rosbags_reads_topics_types_counts_stamps_and_geometry(bag):
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TYPES
        assert {c.topic: c.msgcount for c in reader.connections} == {topic: FRAMES for topic in TYPES}
        decoded = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    for topic in TYPES:
        times = [t for name, t, _ in decoded if name == topic]
        assert times == [FIRST_STAMP_NS + round(i * 1e9 / FPS) for i in range(FRAMES)]
    for name, t, message in decoded:
        assert message.header.stamp.sec * 10**9 + message.header.stamp.nanosec == t
        if name == TOPICS["right_info"]:
            assert message.p[3] == pytest.approx(-message.p[0] * 0.54)  # stereo_rig's baseline for this size
        if name == TOPICS["left_info"]:
            assert message.p[3] == 0 and (message.width, message.height) == (WIDTH, HEIGHT)
        if name == TOPICS["ground_truth"]:
            assert message.image.encoding == "32FC1" and message.f > 0 and message.t > 0


def test_mcap_ros2_decoder_reads_the_same(bag):
    with open(next(bag.glob("*.mcap")), "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {schema.encoding for schema in summary.schemas.values()} == {"ros2msg"}
        assert {channel.message_encoding for channel in summary.channels.values()} == {"cdr"}
        counts: dict[str, int] = {}
        for _, channel, _, message in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == TOPICS["left_image"]:
                assert (message.width, message.height, message.encoding) == (WIDTH, HEIGHT, "rgb8")
    assert counts == {topic: FRAMES for topic in TYPES}


def test_ground_truth_in_the_bag_warps_right_onto_left(bag):
    messages = {m.topic: m.decode() for m in BagReader(bag).messages() if m.log_time_ns == FIRST_STAMP_NS}
    left = np.frombuffer(bytes(messages[TOPICS["left_image"]].data), np.uint8).reshape(HEIGHT, WIDTH, 3)
    right = np.frombuffer(bytes(messages[TOPICS["right_image"]].data), np.uint8).reshape(HEIGHT, WIDTH, 3)
    truth = np.frombuffer(bytes(messages[TOPICS["ground_truth"]].image.data), np.float32).reshape(HEIGHT, WIDTH)
    columns = np.arange(WIDTH, dtype=np.float32)[None, :] - truth
    rows = np.repeat(np.arange(HEIGHT, dtype=np.float32)[:, None], WIDTH, axis=1)
    warped = cv2.remap(right.astype(np.float32), columns, rows, cv2.INTER_LINEAR)
    inside = columns >= 0
    error = np.abs(warped - left.astype(np.float32)).mean(axis=-1)[inside]
    assert np.median(error) < 4.0  # sensor noise (sigma 1 per view) and occlusions included


def test_reader_round_trip_and_raw_bytes(bag, tmp_path):
    messages = list(BagReader(bag).messages([TOPICS["left_info"]]))
    assert len(messages) == FRAMES and all(m.topic == TOPICS["left_info"] for m in messages)
    with BagWriter(tmp_path / "copy") as copy:
        for message in messages:
            copy.write(message.topic, message.decode(), message.log_time_ns)
    copied = list(BagReader(tmp_path / "copy").messages())
    assert [(m.topic, m.msgtype, m.log_time_ns, m.data) for m in copied] == [
        (m.topic, m.msgtype, m.log_time_ns, m.data) for m in messages]


SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"


def test_committed_sample_is_complete():
    reader = BagReader(SAMPLE)
    assert len(list(reader.messages())) == 6 * len(TYPES) and reader.stopped_early is None
    assert reader.topics() == TYPES


def test_truncated_bag_reads_what_it_can(tmp_path):
    data = next(SAMPLE.glob("*.mcap")).read_bytes()  # 1 MB chunks: a cut loses only the last ones
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.7)])
    reader = BagReader(tmp_path / "cut.mcap")
    read = list(reader.messages())
    assert 0 < len(read) < 6 * len(TYPES)
    assert reader.stopped_early and f"stopped after {len(read)} messages" in reader.stopped_early


@pytest.mark.parametrize("case", ["missing", "empty directory", "not mcap"])
def test_reader_errors(tmp_path, case):
    path = tmp_path / "bag"
    if case == "empty directory":
        path.mkdir()
    elif case == "not mcap":
        path.write_text("hello")
    with pytest.raises(BagError, match={"missing": "no such bag", "empty directory": "no .mcap",
                                        "not mcap": "not an MCAP file"}[case]):
        BagReader(path)


def test_writer_refuses_to_overwrite(bag):
    with pytest.raises(BagError, match=r"already exists \(replace it with --overwrite, overwrite=True in Python\)"):
        BagWriter(bag)


def test_a_failed_write_leaves_the_existing_bag_as_it_was(bag, tmp_path):
    copy = tmp_path / "copy"
    with BagReader(bag) as reader, BagWriter(copy) as writer:
        for message in reader.messages():
            writer.write(message.topic, message.decode(), message.log_time_ns)
    before = sorted((path.name, path.stat().st_size) for path in copy.iterdir())
    with pytest.raises(RuntimeError, match="interrupted"), BagWriter(copy, overwrite=True) as writer:
        writer.write("/only", next(BagReader(bag).messages()).decode(), 1)
        raise RuntimeError("interrupted")
    assert sorted((path.name, path.stat().st_size) for path in copy.iterdir()) == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["copy"]  # no staging directory left
    with BagWriter(copy, overwrite=True) as writer:  # a complete write replaces it
        writer.write("/only", next(BagReader(bag).messages()).decode(), 1)
    with BagReader(copy) as reader:
        assert [message.topic for message in reader.messages()] == ["/only"]


def test_messages_come_in_time_order_across_topics(bag):
    with BagReader(bag) as reader:
        messages = list(reader.messages())
    times = [message.log_time_ns for message in messages]
    assert times == sorted(times)
    # Each stamp's five messages come together, not each topic's messages one after the other.
    assert len({message.topic for message in messages[: len(TYPES)]}) == len(TYPES)


def test_unknown_message_type():
    """A message of a type ROS 2 Jazzy does not define is a BagError naming the type and topic."""
    message = BagMessage("/foo", "nonexistent_msgs/msg/Foo", 7, b"\x00\x01\x00\x00")
    with pytest.raises(BagError, match="/foo at 7 ns: cannot decode message type 'nonexistent_msgs/msg/Foo'"):
        message.decode()


def _make_bag_cli(*arguments: str) -> subprocess.CompletedProcess:
    executable = shutil.which("hsm_make_bag", path=str(Path(sys.executable).parent))
    assert executable, "hsm_make_bag is not installed next to this Python"
    return subprocess.run([executable, *arguments], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_compressed_bag_holds_image_transports_streams(bag, tmp_path, codec):
    out = tmp_path / f"drive_{codec}"
    done = _make_bag_cli(str(out), "--frames", str(FRAMES), "--size", f"{WIDTH}x{HEIGHT}", "--max-disparity", "48",
                         "--fps", str(FPS), "--seed", "2", "--compressed", codec)
    assert done.returncode == 0, done.stderr
    assert f"{codec} compressed" in done.stdout
    types = {**{topic: kind for topic, kind in TYPES.items() if kind != "sensor_msgs/msg/Image"},
             **{topic: "sensor_msgs/msg/CompressedImage" for topic in COMPRESSED_TOPICS.values()}}
    assert set(COMPRESSED_TOPICS.values()) == {"/left/image_rect/compressed", "/right/image_rect/compressed"}
    with AnyReader([out]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == types
        assert {c.topic: c.msgcount for c in reader.connections} == {topic: FRAMES for topic in types}
    with open(next(out.glob("*.mcap")), "rb") as stream:
        formats = {message.format for _, channel, _, message in
                   make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
                   if channel.topic in COMPRESSED_TOPICS.values()}
    assert formats == {f"rgb8; {codec} compressed bgr8"}
    raw = {(m.topic, m.log_time_ns): m.decode() for m in BagReader(bag).messages()}
    compressed = list(BagReader(out).messages())
    assert [(m.topic, m.log_time_ns) for m in compressed if m.topic not in COMPRESSED_TOPICS.values()] == [
        key for key in raw if key[0] not in (TOPICS["left_image"], TOPICS["right_image"])]
    for message in compressed:
        side = next((key for key, topic in COMPRESSED_TOPICS.items() if topic == message.topic), None)
        if side is None:
            assert serialize(message.decode()) == serialize(raw[message.topic, message.log_time_ns])  # unchanged
            continue
        decoded = message.decode()
        original = raw[TOPICS[side], message.log_time_ns]
        assert decoded.header == original.header
        pixels = as_rgb(*decode_compressed(decoded))
        expected = as_rgb(*image_to_array(original))
        if codec == "png":
            np.testing.assert_array_equal(pixels, expected)
        else:
            assert np.abs(pixels.astype(np.float32) - expected).mean() < 8.0  # see test_compressed
    done = _make_bag_cli(str(tmp_path / "bad"), "--compressed", "gif")
    assert done.returncode == 2 and "invalid choice: 'gif'" in done.stderr
    with pytest.raises(ValueError, match="compressed must be one of jpeg, png, got 'gif'"):
        make_bag(tmp_path / "bad", frames=1, width=WIDTH, height=HEIGHT, max_disparity=48, compressed="gif")


def test_hsm_eval_reads_a_compressed_bag_as_the_raw_one(bag, tmp_path):
    out = make_bag(tmp_path / "png", frames=FRAMES, width=WIDTH, height=HEIGHT, max_disparity=48, fps=FPS, seed=2,
                   progress=False, compressed="png")
    raw, compressed = list(evaluation_frames(bag)), list(evaluation_frames(out))
    assert len(compressed) == len(raw) == FRAMES, "frames of the compressed bag were not found"
    for a, b in zip(raw, compressed):
        np.testing.assert_array_equal(a.left, b.left)  # png is lossless
        np.testing.assert_array_equal(a.right, b.right)
        np.testing.assert_array_equal(a.ground_truth, b.ground_truth)


def test_the_default_bag_is_the_committed_sample(tmp_path):
    """hsm_make_bag's defaults (rig, noise) still write bags/sample exactly (bags/README.md's command)."""
    fresh = make_bag(tmp_path / "sample", frames=6, width=320, height=240, max_disparity=96, seed=1, progress=False)
    with BagReader(SAMPLE) as committed, BagReader(fresh) as written:
        # Content, not stored bytes: the sample was written through rclpy, whose CDR padding is uninitialised.
        assert [(m.topic, m.log_time_ns, serialize(m.decode())) for m in written.messages()] == [
            (m.topic, m.log_time_ns, serialize(m.decode())) for m in committed.messages()]


def test_rig_options_reach_the_camera_infos_ground_truth_and_images(tmp_path):
    done = _make_bag_cli(str(tmp_path / "rig"), "--frames", "1", "--size", f"{WIDTH}x{HEIGHT}", "--max-disparity",
                         "48", "--focal-length", "150", "--baseline", "0.3", "--noise", "0")
    assert done.returncode == 0, done.stderr
    noisy = make_bag(tmp_path / "noisy", frames=1, width=WIDTH, height=HEIGHT, max_disparity=48, focal_length=150,
                     baseline=0.3, noise=8.0, progress=False)
    clean, = evaluation_frames(tmp_path / "rig")
    frame, = evaluation_frames(noisy)
    assert (clean.focal_length, clean.baseline) == pytest.approx((150.0, 0.3))
    np.testing.assert_array_equal(frame.ground_truth, clean.ground_truth)
    assert np.nanmax(clean.ground_truth) <= 0.95 * 48 + 1e-3
    assert 6.0 < np.std(frame.left.astype(np.float32) - clean.left) < 10.0  # sigma 8, clipped at 0 and 255
    done = _make_bag_cli(str(tmp_path / "bad"), "--baseline", "3", "--max-disparity", "48")
    assert done.returncode == 1 and "baseline 3 m puts the road" in done.stderr and not (tmp_path / "bad").exists()


def _split(bag: Path, out: Path, *, at_ns: int) -> Path:
    """``bag`` as rosbag2 writes it with ``--max-bag-size``: the messages before ``at_ns`` in
    ``<name>_0.mcap``, the rest in ``<name>_1.mcap``, both listed in one metadata.yaml."""
    with BagReader(bag) as reader:
        messages = list(reader.messages())
    out.mkdir()
    parts = []
    for index, part in enumerate(([m for m in messages if m.log_time_ns < at_ns],
                                  [m for m in messages if m.log_time_ns >= at_ns])):
        with BagWriter(out.parent / f"part_{index}") as writer:
            for message in part:
                writer.write(message.topic, message.decode(), message.log_time_ns)
        name = f"{out.name}_{index}.mcap"
        shutil.move(next((out.parent / f"part_{index}").glob("*.mcap")), out / name)
        parts.append((name, part))
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())
    information = metadata["rosbag2_bagfile_information"]
    information["relative_file_paths"] = [name for name, _ in parts]
    information["files"] = [{"path": name, "message_count": len(part),
                             "starting_time": {"nanoseconds_since_epoch": part[0].log_time_ns},
                             "duration": {"nanoseconds": part[-1].log_time_ns - part[0].log_time_ns}}
                            for name, part in parts]
    (out / "metadata.yaml").write_text(yaml.safe_dump(metadata))
    return out


def test_a_split_bag_is_read_whole_in_time_order(tmp_path):
    """Every file a split bag's metadata.yaml lists is read, and the messages of all of them come in
    log-time order: the reader, the dataset and rosbags' own reader see the same messages."""
    stamps = [FIRST_STAMP_NS + round(i * 1e9 / FPS) for i in range(4)]
    whole = make_bag(tmp_path / "whole", frames=4, width=WIDTH, height=HEIGHT, max_disparity=48, fps=FPS, seed=3,
                     progress=False)
    split = _split(whole, tmp_path / "split", at_ns=stamps[2])
    assert sorted(path.name for path in split.glob("*.mcap")) == ["split_0.mcap", "split_1.mcap"]
    with AnyReader([split]) as reader:  # a valid rosbag2 split bag
        assert sum(c.msgcount for c in reader.connections) == 4 * len(TYPES)
    with BagReader(whole) as original, BagReader(split) as reader:
        expected = [(m.topic, m.log_time_ns, m.data) for m in original.messages()]
        assert [(m.topic, m.log_time_ns, m.data) for m in reader.messages()] == expected
        assert reader.topics() == TYPES and reader.stopped_early is None
    assert [frame.name for frame in evaluation_frames(split)] == [str(stamp) for stamp in stamps]


def test_a_bag_cut_into_a_folder_is_read_back_frame_for_frame(tmp_path, capsys):
    """hsm_bag_to_folder: the plain folder hsm_eval and hsm_train read, each pair's views and
    ground truth as the bag has them; the stamps the pairing gave up named; a second run into
    the same folder refused without --overwrite."""
    from conftest import awkward_bag

    from hsm_ros.cli.bag_to_folder import main
    from hsm_ros.datasets import open_dataset
    from hsm_ros.datasets.bags import evaluation_frames
    from hsm_ros.datasets.folder import Folder
    from hsm_ros.datasets.synthetic_bag import make_bag

    drive = make_bag(tmp_path / "drive", frames=6, width=96, height=64, max_disparity=32, progress=False)
    kept, given_up = awkward_bag(drive, tmp_path / "awkward")
    assert main([str(tmp_path / "awkward"), "--out", str(tmp_path / "pairs"), "--ground-truth"]) == 0
    printed = capsys.readouterr()
    assert f"wrote {len(kept)} pair(s)" in printed.out
    assert all(f"skipped {what} {stamp}: " in printed.err for stamp, what in given_up.items()), printed.err
    folder = open_dataset(tmp_path / "pairs")
    assert isinstance(folder, Folder)
    expected = {frame.name: frame for frame in evaluation_frames(tmp_path / "awkward")}
    read = list(folder.frames())
    assert sorted(frame.name for frame in read) == sorted(map(str, kept))
    for frame in read:
        np.testing.assert_array_equal(frame.left, expected[frame.name].left)
        np.testing.assert_array_equal(frame.right, expected[frame.name].right)
        np.testing.assert_array_equal(frame.ground_truth, expected[frame.name].ground_truth)
    assert main([str(tmp_path / "awkward"), "--out", str(tmp_path / "pairs")]) == 1
    assert "already holds pairs (replace them with --overwrite)" in capsys.readouterr().err


def test_a_bag_with_regions_carries_each_frames_far_vehicles_stamped_as_the_frame(tmp_path):
    """Bug caught: the boxes of the scene's first frame written for every frame (the camera drives:
    a far vehicle's box moves from frame to frame)."""
    from hsm_ros.datasets.synthetic import drive, driving_route, far_vehicle_boxes
    from hsm_ros.messages.regions import regions_from_polygon
    from hsm_ros.regions import Region
    from hsm_ros.topics import BAG_REGIONS_TOPIC

    options = dict(width=640, height=360, max_disparity=128, frames=3, seed=2)
    path = make_bag(tmp_path / "regions", progress=False, regions=True, **options)
    written = [regions_from_polygon(message.decode()) for message in BagReader(path).messages([BAG_REGIONS_TOPIC])]
    route = driving_route(**options)
    expected = [[Region(x=x, y=y, width=w, height=h) for x, y, w, h in far_vehicle_boxes(route.scene, frame, z=route.z(index))]
                for index, frame in enumerate(drive(**options))]
    assert [stamp for stamp, _ in written] == [FIRST_STAMP_NS + index * 100_000_000 for index in range(3)]
    assert [regions for _, regions in written] == expected and expected[0] and expected[0] != expected[2]
