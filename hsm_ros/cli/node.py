"""``hsm_node`` and ``hsm_lifecycle_node``: ``--help`` before any ROS arguments prints how to run
the node and every parameter without loading rclpy or torch; anything else runs the node
(:mod:`hsm_ros.ros.node`)."""

from __future__ import annotations

import sys

from ..allocator import limit_arenas
from ..serving.settings import PARAMETERS
from .signals import tool_main


def usage(program: str) -> str:
    """``hsm_node --help``: how to run it, its topics and every parameter with its default."""
    lines = [f"usage: {program} [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r FROM:=TO ...]]", "",
             "Anytime HSM stereo: subscribes to left/image_rect, right/image_rect (or their /compressed",
             "topics), left/camera_info and right/camera_info; publishes disparity/stage_1..3, disparity,",
             "disparity/info, disparity/image, disparity/image_color, confidence, depth, depth/camera_info,",
             "points2 and /diagnostics (see docs/ros.md).", "", "parameters:"]
    for spec in PARAMETERS:
        lines.append(f"  {spec.name} (default {spec.default!r}{', read-only' if spec.read_only else ''}): "
                     f"{spec.description}")
    lines.append("  qos_overrides.<topic>.<publisher|subscription>.<reliability|depth|history> (read-only)")
    return "\n".join(lines)


def _own_arguments(args: list[str] | None) -> list[str]:
    """The arguments before ``--ros-args`` (``args`` includes the program)."""
    own = sys.argv[1:] if args is None else args[1:]
    return own[: own.index("--ros-args")] if "--ros-args" in own else own


def _run(args: list[str] | None, program: str, entry: str) -> int:
    """``program``'s usage for ``--help`` (no rclpy, no torch), an error for anything else before
    ``--ros-args`` (rclpy would ignore ``-p deadline_ms:=50`` there without a word), else
    ``hsm_ros.ros.node``'s ``entry``, with glibc's malloc limited to a few arenas
    (:mod:`hsm_ros.allocator`)."""
    own = _own_arguments(args)
    if "-h" in own or "--help" in own:
        print(usage(program))
        return 0
    if own:
        print(f"{program}: error: {' '.join(own)}: ROS arguments go after --ros-args "
              f"({program} --ros-args {' '.join(own)}); {program} --help lists the parameters", file=sys.stderr)
        return 2
    # Before the imports below start threads (torch, DDS): an arena a thread already has stays.
    limit_arenas()
    from ..ros import node

    return getattr(node, entry)(args)


@tool_main(interrupted_exit=0)
def main(args: list[str] | None = None) -> int:
    """``hsm_node [--ros-args ...]``."""
    return _run(args, "hsm_node", "main")


@tool_main(interrupted_exit=0)
def lifecycle_main(args: list[str] | None = None) -> int:
    """``hsm_lifecycle_node [--ros-args ...]``: the managed node, driven by lifecycle_msgs services."""
    return _run(args, "hsm_lifecycle_node", "lifecycle_main")


if __name__ == "__main__":
    sys.exit(main())
