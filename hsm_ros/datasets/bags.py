"""Our rosbag2 MCAP bags (``hsm_make_bag``, recordings with ``/ground_truth/disparity``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .frame import Dataset, Frame


def _rgb(image: np.ndarray, channel_order: str) -> np.ndarray:
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, ::-1]) if channel_order == "bgr" else image


class Bag(Dataset):
    """Frames of a bag that has both images, both camera infos and ground truth for a stamp
    (see :func:`hsm_ros.bag.evaluate.evaluation_frames`); named by their stamp in ns."""

    format = "rosbag2-mcap"
    layout = "a rosbag2 MCAP bag: a .mcap file, or a folder with metadata.yaml or *.mcap"

    @classmethod
    def recognises(cls, path: Path) -> bool:
        if path.is_file():
            return path.suffix == ".mcap"
        return path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        from ..bag.evaluate import evaluation_frames

        for frame in evaluation_frames(self.path, max_frames=max_frames):
            yield Frame(name=str(frame.stamp_ns), left=_rgb(frame.left, frame.channel_order),
                        right=_rgb(frame.right, frame.channel_order), ground_truth=frame.ground_truth,
                        focal_length=frame.focal_length, baseline=frame.baseline)
