"""Shared fixtures: the published-implementation reference data and small networks."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from hsm_ros.datasets.synthetic import textured_pair
from hsm_ros.inference.checkpoint import load_network
from hsm_ros.inference.precision import bf16_refusal
from hsm_ros.model import HSMNet

__all__ = ["EXPORTED_IMAGE_SIZE", "EXPORTED_TOLERANCE_PX", "requires_bf16", "textured_pair"]  # imported from here

#: For a test that runs the network in bf16 on the CPU: skipped, with the flags it lacks, on a CPU
#: that cannot (e.g. an AVX2-only EPYC), run on one that can (AVX-512, AMX).
requires_bf16 = pytest.mark.skipif(bf16_refusal() is not None, reason=bf16_refusal() or "")

REPO = Path(__file__).resolve().parents[1]
REFERENCE_DIR = Path(os.environ.get("HSM_REFERENCE_DIR", REPO.parent / "shared" / "hsm_reference"))


@pytest.fixture(scope="session", autouse=True)
def startup_cache(tmp_path_factory) -> Iterator[Path]:
    """The exported backends' start-up cache (``$XDG_CACHE_HOME/hsm_ros``) in this session's
    temporary directory, for the tests and the processes they start: never the user's
    ~/.cache, and cold at the start of every session."""
    with pytest.MonkeyPatch.context() as patch:
        home = tmp_path_factory.mktemp("xdg_cache")
        patch.setenv("XDG_CACHE_HOME", str(home))
        yield home / "hsm_ros"


@pytest.fixture()
def session():
    """A :class:`~hsm_ros.bench.node_driver.RosSession` (a fresh rclpy context on a DDS domain of its
    own) for a ROS test, closed after it."""
    from hsm_ros.bench.node_driver import RosSession  # rclpy: only the ROS tests pay it

    ros = RosSession()
    yield ros
    ros.close()


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not (REFERENCE_DIR / "golden.npz").is_file():
        message = f"reference vectors not found in {REFERENCE_DIR} (set HSM_REFERENCE_DIR)"
        if os.environ.get("HSM_REQUIRE_REFERENCE"):
            pytest.fail(message)
        pytest.skip(message)
    return REFERENCE_DIR


@pytest.fixture(scope="session")
def golden(reference_dir: Path) -> dict[str, np.ndarray]:
    with np.load(reference_dir / "golden.npz") as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="session")
def reference_network(reference_dir: Path) -> HSMNet:
    """The published-format random checkpoint: random weights AND random batch-norm statistics."""
    network, _ = load_network(reference_dir / "random_official.tar")
    return network


#: The camera size of :func:`exported_stages` (the node tests' images).
EXPORTED_IMAGE_SIZE = (96, 160)
#: How close the exported stages answer to the torch fast backend in fp32, px per stage: stage 1
#: within 1e-2 px, stage 3 within 1e-3 px.
EXPORTED_TOLERANCE_PX = {1: 1e-2, 2: 1e-2, 3: 1e-3}


@pytest.fixture(scope="session")
def exported_stages(tmp_path_factory) -> Path:
    """``hsm_export`` as a user runs it (shipped weights, default range and scales) for 160x96 images."""
    from hsm_ros.cli.export import main as hsm_export

    directory = tmp_path_factory.mktemp("exported_160x96")
    height, width = EXPORTED_IMAGE_SIZE
    assert hsm_export(["--out", str(directory), "--size", f"{width}x{height}"]) == 0
    return directory


@pytest.fixture()
def random_network() -> HSMNet:
    torch.manual_seed(0)
    return HSMNet().eval()


def awkward_bag(source: Path, target: Path) -> tuple[list[int], dict[int, str]]:
    """``source`` (a bag of at least five ``hsm_make_bag`` frames) as a recording comes out
    awkward: the first two frames' images come before any camera info (their infos are left
    out), the fourth's right image is stamped 3 us after its left, and the fifth has no right
    image. Returns the stamps every tool must give a frame for, and, for each stamp it must give
    up, the image named first in the record ("left image": its right image never matched)."""
    from hsm_ros.messages import BagReader, BagWriter, header_stamp_ns
    from hsm_ros.topics import BAG_TOPICS

    infos = {BAG_TOPICS["left_info"], BAG_TOPICS["right_info"]}
    with BagReader(source) as reader, BagWriter(target) as writer:
        stamps = sorted({message.log_time_ns for message in reader.messages([BAG_TOPICS["left_image"]])})
        assert len(stamps) >= 5, f"{source} has {len(stamps)} frames, five are needed"
        for message in reader.messages():
            index = stamps.index(message.log_time_ns)
            if message.topic in infos and index < 2:
                continue
            if message.topic == BAG_TOPICS["right_image"] and index == 4:
                continue
            if message.topic == BAG_TOPICS["right_image"] and index == 3:
                decoded = message.decode()
                decoded.header.stamp.nanosec += 3_000
                assert header_stamp_ns(decoded.header) == stamps[3] + 3_000
                writer.write(message.topic, decoded, message.log_time_ns)
                continue
            writer.copy(message)
    return stamps[:3] + stamps[5:], {stamps[3]: "left image", stamps[4]: "left image"}
