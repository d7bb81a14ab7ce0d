"""Offline depth for recorded drives (``hsm_process``): input bags -> depth bags (MCAP, readable
by rosbags, ``ros2 bag`` and ``hsm_eval``), in one process, local worker processes or Ray tasks,
atomic per bag, with a manifest and resume. No ROS here: bags are read and written with rosbags."""

from .bag import BagOutcome, FrameFailure, build_matcher, process_bag, write_outputs
from .manifest import MANIFEST_NAME, Manifest
from .run import Job, Summary, plan, run
from .settings import ProcessSettings

__all__ = [
    "MANIFEST_NAME", "BagOutcome", "FrameFailure", "Job", "Manifest", "ProcessSettings", "Summary", "build_matcher",
    "plan", "process_bag", "run", "write_outputs",
]
