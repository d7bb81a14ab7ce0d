"""Dataset readers on small fixtures written in each format's exact layout, and hsm_eval on them."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from hsm_ros.cli.evaluate import main
from hsm_ros.datasets import (
    Bag,
    DatasetError,
    Folder,
    Kitti,
    Middlebury2003,
    Middlebury2014,
    Motorcycle,
    PfmError,
    open_dataset,
    parse_calibration,
    read_pfm,
    write_pfm,
)
from hsm_ros.evaluation.metrics import middlebury_metrics
from hsm_ros.evaluation.sgbm import sgbm_disparity

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"
CALIBRATION = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
isint=0
vmin=31
vmax=257
dyavg=0.918
dymax=1.516
"""


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]))


def _pair(height: int = 12, width: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    generator = np.random.default_rng(seed)
    return tuple(generator.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(2))


# PFM ---------------------------------------------------------------------------------------------

def test_pfm_hand_made_little_and_big_endian(tmp_path):
    rows = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, np.inf]], dtype=np.float32)  # top row first
    for scale_line, order, scale in ((b"-1.0", "<", 1.0), (b"2.5", ">", 2.5)):
        bottom_up = struct.pack(f"{order}6f", *rows[::-1].ravel())
        path = tmp_path / f"{scale}.pfm"
        path.write_bytes(b"Pf\n3 2\n" + scale_line + b"\n" + bottom_up)
        image, read_scale = read_pfm(path)
        np.testing.assert_array_equal(image, rows)
        assert image.dtype == np.float32 and read_scale == scale


def test_pfm_round_trip_both_endiannesses_and_channels(tmp_path):
    generator = np.random.default_rng(1)
    for shape in ((5, 7), (4, 6, 3)):
        image = generator.normal(size=shape).astype(np.float32)
        image.flat[0] = np.inf
        for little in (True, False):
            path = write_pfm(tmp_path / f"x{len(shape)}{little}.pfm", image, scale=4.0, little_endian=little)
            header = path.read_bytes().split(b"\n", 3)
            assert header[0] == (b"PF" if len(shape) == 3 else b"Pf")
            assert header[2] == (b"-4" if little else b"4")
            back, scale = read_pfm(path)
            np.testing.assert_array_equal(back, image)
            assert scale == 4.0


def test_pfm_errors(tmp_path):
    (tmp_path / "bad.pfm").write_bytes(b"P6\n2 2\n255\n")
    with pytest.raises(PfmError, match="not a PFM"):
        read_pfm(tmp_path / "bad.pfm")
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 4\n-1\n" + b"\x00" * 12)
    with pytest.raises(PfmError, match="12 bytes.*needs 64"):
        read_pfm(tmp_path / "short.pfm")
    with pytest.raises(PfmError, match="scale must be positive"):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 2)), scale=-1)


# Middlebury 2014 / v3 -------------------------------------------------------------------------

def test_calibration_parse():
    calibration = parse_calibration(CALIBRATION)
    assert calibration.cam0[0, 0] == 3997.684 and calibration.cam1[0, 2] == 1307.839
    assert calibration.cam0.shape == (3, 3) and calibration.cam0[2, 2] == 1
    assert calibration.doffs == 131.111 and calibration.baseline == 193.001
    assert (calibration.width, calibration.height, calibration.ndisp) == (2964, 1988, 280)
    assert calibration.extra == {"isint": 0, "vmin": 31, "vmax": 257, "dyavg": 0.918, "dymax": 1.516}
    with pytest.raises(DatasetError, match="missing ndisp"):
        parse_calibration(CALIBRATION.replace("ndisp=280\n", ""))
    with pytest.raises(DatasetError, match="3x3"):
        parse_calibration(CALIBRATION.replace("0 0 1]", "0 1]", 1))


def _middlebury_scene(directory: Path, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    left, right = _pair(seed=seed)
    truth = np.linspace(1, 30, 12 * 16, dtype=np.float32).reshape(12, 16)
    truth[0, :4] = np.inf
    mask = np.full((12, 16), 255, np.uint8)
    mask[5:, 10:] = 128
    mask[0, :4] = 0
    _write_rgb(directory / "im0.png", left)
    _write_rgb(directory / "im1.png", right)
    write_pfm(directory / "disp0GT.pfm", truth)
    cv2.imwrite(str(directory / "mask0nocc.png"), mask)
    (directory / "calib.txt").write_text(CALIBRATION)
    return left, right, truth, mask


def test_middlebury2014_scene_and_collection(tmp_path):
    left, right, truth, mask = _middlebury_scene(tmp_path / "trainingQ" / "Motorcycle")
    _middlebury_scene(tmp_path / "trainingQ" / "Adirondack", seed=1)
    scene = open_dataset(tmp_path / "trainingQ" / "Motorcycle")
    assert isinstance(scene, Middlebury2014)
    frame, = scene.frames()
    np.testing.assert_array_equal(frame.left, left)  # RGB, not OpenCV's BGR
    np.testing.assert_array_equal(frame.right, right)
    assert np.isnan(frame.ground_truth[0, :4]).all() and not np.isnan(frame.ground_truth[1:]).any()
    np.testing.assert_array_equal(frame.ground_truth[1:], truth[1:])
    np.testing.assert_array_equal(frame.nonoccluded, mask == 255)
    assert frame.max_disparity == 280 and frame.name == "Motorcycle"
    collection = open_dataset(tmp_path / "trainingQ")
    assert [f.name for f in collection.frames()] == ["Adirondack", "Motorcycle"]
    assert [f.name for f in collection.frames(max_frames=1)] == ["Adirondack"]


def test_middlebury2014_without_ground_truth(tmp_path):
    _middlebury_scene(tmp_path)
    (tmp_path / "disp0GT.pfm").unlink()
    with pytest.raises(DatasetError, match="disp0GT.pfm or disp0.pfm"):
        next(open_dataset(tmp_path).frames())


# Middlebury 2001 / 2003 --------------------------------------------------------------------------

def test_middlebury2003_scale_factor_and_unknown(tmp_path):
    left, right = _pair()
    stored = np.zeros((12, 16), np.uint8)
    stored[2:, :] = 4 * 13 + 1  # 13.25 px at Teddy's factor 4
    for name in ("teddy", "mine"):
        _write_rgb(tmp_path / name / "im2.png", left)
        _write_rgb(tmp_path / name / "im6.png", right)
        cv2.imwrite(str(tmp_path / name / "disp2.png"), stored)
    dataset = open_dataset(tmp_path / "teddy")
    assert isinstance(dataset, Middlebury2003)
    frame, = dataset.frames()
    assert np.isnan(frame.ground_truth[:2]).all() and np.all(frame.ground_truth[2:] == 13.25)
    np.testing.assert_array_equal(frame.left, left)
    with pytest.raises(DatasetError, match="'mine'.*gt-scale"):
        next(open_dataset(tmp_path / "mine").frames())
    frame, = open_dataset(tmp_path / "mine", gt_scale=8).frames()
    assert np.all(frame.ground_truth[2:] == 53 / 8)


# KITTI -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("year", [2015, 2012])
def test_kitti_zero_is_unknown_and_divided_by_256(tmp_path, year):
    folders = {2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"), 2012: ("colored_0", "colored_1", "disp_occ",
                                                                             "disp_noc")}[year]
    root = tmp_path / "training"
    left, right = _pair()
    occ = np.full((12, 16), 3200, np.uint16)  # 12.5 px
    occ[:, 0] = 0
    occ[0, 5] = 65535
    noc = occ.copy()
    noc[:, 12:] = 0
    for index in range(2):
        _write_rgb(root / folders[0] / f"00000{index}_10.png", left)
        _write_rgb(root / folders[1] / f"00000{index}_10.png", right)
        _write_rgb(root / folders[0] / f"00000{index}_11.png", right)  # next frame: no ground truth
        for folder, values in ((folders[2], occ), (folders[3], noc)):
            (root / folder).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / folder / f"00000{index}_10.png"), values)
    if year == 2015:
        objects = np.zeros((12, 16), np.uint8)
        objects[6:, 4:9] = 2
        (root / "obj_map").mkdir()
        cv2.imwrite(str(root / "obj_map" / "000000_10.png"), objects)
    for path in (tmp_path, root):
        assert isinstance(open_dataset(path), Kitti)
    frames = list(open_dataset(tmp_path).frames())
    assert [frame.name for frame in frames] == ["000000_10", "000001_10"]
    frame = frames[0]
    assert np.isnan(frame.ground_truth[:, 0]).all()
    assert frame.ground_truth[3, 3] == 12.5 and frame.ground_truth[0, 5] == pytest.approx(65535 / 256)
    np.testing.assert_array_equal(frame.nonoccluded, noc > 0)
    np.testing.assert_array_equal(frame.left, left)
    if year == 2015:
        assert frame.foreground.sum() == 6 * 5 and frames[1].foreground is None
    else:
        assert frame.foreground is None


# Plain folder, bags, motorcycle, detection -----------------------------------------------------------

def test_folder_layout_every_ground_truth_encoding(tmp_path):
    left, right = _pair()
    truth = np.full((12, 16), 7.75, np.float32)
    truth[0] = np.nan
    for stem in ("a", "b", "c"):
        _write_rgb(tmp_path / "left" / f"{stem}.png", left)
        _write_rgb(tmp_path / "right" / f"{stem}.jpg" if stem == "c" else tmp_path / "right" / f"{stem}.png", right)
    (tmp_path / "disparity").mkdir()
    np.save(tmp_path / "disparity" / "a.npy", truth)
    write_pfm(tmp_path / "disparity" / "b.pfm", np.where(np.isnan(truth), np.inf, truth))
    cv2.imwrite(str(tmp_path / "disparity" / "c.png"), np.where(np.isnan(truth), 0, truth * 256).astype(np.uint16))
    dataset = open_dataset(tmp_path)
    assert isinstance(dataset, Folder)
    frames = list(dataset.frames())
    assert [frame.name for frame in frames] == ["a", "b", "c"]
    for frame in frames:
        np.testing.assert_array_equal(frame.ground_truth, truth)
    np.testing.assert_array_equal(frames[0].right, right)
    (tmp_path / "disparity" / "d.txt").write_text("1 2 3")
    with pytest.raises(DatasetError, match="no image named d"):
        list(dataset.frames())


def test_bag_frames_are_rgb_with_geometry(tmp_path):
    from hsm_ros.messages import BagReader, BagWriter, image_to_array, rosbags_messages

    dataset = open_dataset(SAMPLE)
    assert isinstance(dataset, Bag)
    frame = next(dataset.frames())
    assert frame.focal_length > 0 and frame.baseline > 0 and len(list(dataset.frames(max_frames=2))) == 2
    # The same bag with its left images stored as bgr8: the frames come out the same, in RGB.
    with BagReader(SAMPLE) as reader, BagWriter(tmp_path / "bgr") as writer:
        for message in reader.messages():
            decoded = message.decode()
            if message.topic == "/left/image_rect":
                rgb, order = image_to_array(decoded)
                assert order == "rgb"
                decoded = rosbags_messages().image(np.ascontiguousarray(rgb[:, :, ::-1]), encoding="bgr8",
                                                   header=decoded.header)
            writer.write(message.topic, decoded, message.log_time_ns)
    converted = next(open_dataset(tmp_path / "bgr").frames())
    assert frame.name == converted.name
    np.testing.assert_array_equal(converted.left, frame.left)
    np.testing.assert_array_equal(converted.right, frame.right)


def test_motorcycle_by_name():
    dataset = open_dataset("skimage:motorcycle")
    assert isinstance(dataset, Motorcycle)
    frame, = dataset.frames()
    assert frame.left.shape == (500, 741, 3) and frame.max_disparity == 70
    assert np.nanmax(frame.ground_truth) < frame.max_disparity and np.isnan(frame.ground_truth).any()


def test_detection_errors(tmp_path):
    with pytest.raises(DatasetError, match="no such bag or dataset"):
        open_dataset(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError) as error:
        open_dataset(tmp_path / "empty")
    message = str(error.value)
    for looked_for in ("empty: not a dataset", "im0.png", "image_2", "colored_0", "disp2", "left/NAME.png", ".mcap"):
        assert looked_for in message


# hsm_eval on the formats ---------------------------------------------------------------------------

def test_hsm_eval_on_a_middlebury_scene_scores_as_the_library(tmp_path, capsys):
    """A crop of the real Motorcycle pair in the 2014 layout: SGBM's numbers through the files and
    hsm_eval equal middlebury_metrics on the in-memory arrays."""
    frame = next(open_dataset("skimage:motorcycle").frames())
    rows, columns = slice(200, 296), slice(300, 460)
    left, right, truth = frame.left[rows, columns], frame.right[rows, columns], frame.ground_truth[rows, columns]
    scene = tmp_path / "Motorcycle"
    _write_rgb(scene / "im0.png", left)
    _write_rgb(scene / "im1.png", right)
    write_pfm(scene / "disp0GT.pfm", np.where(np.isnan(truth), np.inf, truth))
    mask = np.full(truth.shape, 255, np.uint8)
    mask[:, :40] = 128
    cv2.imwrite(str(scene / "mask0nocc.png"), mask)
    (scene / "calib.txt").write_text(CALIBRATION.replace("ndisp=280", "ndisp=64"))
    out = tmp_path / "eval"
    assert main([str(scene), "--random-weights", "--sgbm", "--out", str(out)]) == 0  # precision: any (SGBM's numbers)
    report = json.loads((out / "report.json").read_text())
    assert report["format"] == "middlebury2014" and report["max_disparity"] == 128  # ndisp 64 -> the network's 128
    sgbm = sgbm_disparity(left, right, max_disparity=128, channel_order="rgb")
    for region, region_mask in (("all", None), ("nonocc", mask == 255)):
        expected = middlebury_metrics(sgbm, truth, region_mask, max_disparity=64)
        got = report["methods"]["SGBM2"][region]
        assert got.keys() == {key for key in expected if key != "pixels"}
        assert got == pytest.approx({key: expected[key] for key in got})
    assert {p.name for p in out.iterdir()} == {"report.json", "report.md", "first_frame.png"}
    printed = capsys.readouterr().out
    assert "bad-0.5 %" in printed and "Over non-occluded pixels" in printed


def test_hsm_eval_on_kitti_reports_d1(tmp_path):
    frame = next(open_dataset("skimage:motorcycle").frames())
    rows, columns = slice(200, 296), slice(300, 460)
    root = tmp_path / "training"
    _write_rgb(root / "image_2" / "000000_10.png", frame.left[rows, columns])
    _write_rgb(root / "image_3" / "000000_10.png", frame.right[rows, columns])
    stored = np.where(np.isnan(frame.ground_truth[rows, columns]), 0, frame.ground_truth[rows, columns] * 256)
    (root / "disp_occ_0").mkdir()
    cv2.imwrite(str(root / "disp_occ_0" / "000000_10.png"), stored.astype(np.uint16))
    out = tmp_path / "eval"
    # precision: any (SGBM's numbers and the network's density are compared)
    assert main([str(tmp_path), "--random-weights", "--sgbm", "--max-disparity", "64", "--out", str(out)]) == 0
    methods = json.loads((out / "report.json").read_text())["methods"]
    sgbm = methods["SGBM2"]["all"]
    assert 0 <= sgbm["D1-all"] <= sgbm["Out-3"] <= 100 and sgbm["density"] < 100  # sparse, then interpolated
    assert np.isnan(sgbm["D1-fg"])  # no obj_map
    assert methods["stage 3"]["all"]["density"] == 100


# Writers -------------------------------------------------------------------------------------------

def test_kitti_and_middlebury_writers_round_trip_through_the_readers(tmp_path):
    from hsm_ros.datasets.synthetic import drive
    from hsm_ros.datasets.write import write_kitti, write_middlebury2014

    frames = list(drive(width=96, height=64, max_disparity=48, frames=2, seed=4))
    kitti = open_dataset(write_kitti(frames, tmp_path / "kitti", keep=0.2, seed=0))
    assert isinstance(kitti, Kitti)
    for written, read in zip(frames, kitti.frames()):
        known = np.isfinite(read.ground_truth)
        assert 0.15 < known.mean() < 0.25  # LiDAR-like: a fifth of the pixels
        np.testing.assert_allclose(read.ground_truth[known], written.ground_truth[known], atol=1 / 512)
        np.testing.assert_array_equal(read.nonoccluded, known & written.nonoccluded)
        np.testing.assert_array_equal(read.left, written.left)
    named = [type(frame)(**{**frame.__dict__, "name": f"s{index}"}) for index, frame in enumerate(frames)]
    middlebury = open_dataset(write_middlebury2014(named, tmp_path / "mb", ndisp=48))
    assert isinstance(middlebury, Middlebury2014)
    for written, read in zip(named, middlebury.frames()):
        np.testing.assert_array_equal(read.ground_truth, written.ground_truth)
        np.testing.assert_array_equal(read.nonoccluded, written.nonoccluded)
        assert read.max_disparity == 48 and read.name == written.name
