"""Our rosbag2 MCAP bags (``hsm_make_bag``, recordings with ``/ground_truth/disparity``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from .frame import Dataset, Frame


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

        yield from evaluation_frames(self.path, max_frames=max_frames)
