"""The disparities a depth bag records (``hsm_process`` output, or any bag with hsm_node's
``/disparity`` topics), as predictions to score: ``hsm_eval BAG --recorded``."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..datasets import Frame
from ..messages import BagError, BagReader, disparity_array, header_stamp_ns, stereo_geometry
from ..messages.fields import CameraInfoMessage
from ..topics import BAG_TOPICS, DEPTH_BAG_TOPICS, stage_disparity

#: The recorded topics scored, each under the method name a network run gets in a report.
RECORDED_METHODS = {stage_disparity(stage): f"stage {stage}" for stage in (1, 2, 3)}
DISPARITY_TOPIC = DEPTH_BAG_TOPICS["disparity"]


class RecordedStages:
    """Every recorded disparity of the bag at ``path`` by stamp: the stage topics
    ``/disparity/stage_<k>`` where the bag has them (named ``stage <k>``, as a network run's
    methods), else ``/disparity`` (named ``recorded /disparity``). Values are the raw
    disparities (the principal-point offset of the latest camera infos before each stamp
    undone), NaN where invalid. BagError for a bag without them or without camera infos."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.by_stamp: dict[int, dict[str, np.ndarray]] = {}
        infos: dict[str, CameraInfoMessage] = {}
        info_sides = {BAG_TOPICS["left_info"]: "left", BAG_TOPICS["right_info"]: "right"}
        names = {**RECORDED_METHODS, DISPARITY_TOPIC: f"recorded {DISPARITY_TOPIC}"}
        #: The largest disparity any recorded message says its stage evaluated (px).
        self.max_disparity = 0.0
        with BagReader(self.path) as reader:
            for message in reader.messages([*names, *info_sides]):
                decoded = message.decode()
                if message.topic in info_sides:
                    infos[info_sides[message.topic]] = decoded
                    continue
                if len(infos) < 2:
                    raise BagError(f"{self.path}: {message.topic} at {message.log_time_ns} ns comes before both camera "
                                   "infos (copy the inputs into the depth bag: hsm_process --copy-inputs)")
                offset = stereo_geometry(infos["left"], infos["right"]).principal_point_offset
                self.by_stamp.setdefault(header_stamp_ns(decoded.header), {})[names[message.topic]] = disparity_array(
                    decoded, principal_point_offset=offset)
                self.max_disparity = max(self.max_disparity, float(decoded.max_disparity))
            if reader.stopped_early:
                raise BagError(reader.stopped_early)
        if not self.by_stamp:
            raise BagError(f"{self.path}: no recorded disparity ({', '.join(names)})")
        stages = any(name.startswith("stage") for methods in self.by_stamp.values() for name in methods)
        for methods in self.by_stamp.values():
            if stages:
                methods.pop(names[DISPARITY_TOPIC], None)

    def __call__(self, frame: Frame) -> list[tuple[str, np.ndarray, float]]:
        """``(method, disparity, latency)`` for ``frame`` (named by its stamp in ns, as bag
        frames are), latency NaN (not recorded); ValueError for a stamp with nothing recorded."""
        recorded = self.by_stamp.get(int(frame.name)) if frame.name.isdigit() else None
        if recorded is None:
            raise ValueError(f"{self.path}: nothing recorded for the frame of stamp {frame.name}")
        return [(name, disparity, math.nan) for name, disparity in sorted(recorded.items())]
