"""``hsm_replay BAG``: play a rosbag2 MCAP bag onto ROS topics, like ``ros2 bag play``."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from .signals import tool_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_replay", description=__doc__)
    parser.add_argument("bag", type=Path, help="bag directory or .mcap file")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C (which exits 0)")
    parser.add_argument("--topics", nargs="+", help="play only these topics")
    parser.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                        help="skip the first S seconds of the bag")
    parser.add_argument("--clock", action="store_true", help="publish /clock from the bag's time (use_sim_time)")
    parser.add_argument("--restamp", action="store_true",
                        help="rewrite header stamps to the current time (messages that share a stamp keep sharing "
                             "one; stamps keep increasing across --loop passes)")
    parser.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO", help="publish topic FROM as TO")
    parser.add_argument("--wait-for-subscribers", type=float, default=3.0, metavar="SECONDS",
                        help="before the first message, wait up to SECONDS until every played topic has a "
                             "subscriber, so that a running consumer gets the first frame; topics nobody "
                             "subscribes to hold the start for the whole bound (narrow them with --topics); "
                             "0 = no wait (default 3)")
    parser.add_argument("--delay", type=float, default=0.0, metavar="S",
                        help="wait S more seconds before playing, after --wait-for-subscribers (default 0)")
    parser.add_argument("--wait-for-all-acked", type=float, default=3000.0, metavar="TIMEOUT_MS",
                        help="at the end, wait up to TIMEOUT_MS for reliable subscribers to acknowledge every "
                             "message before exiting (0 = forever; default 3000; ros2 bag play's option of "
                             "the same name is off by default, which can drop the last large messages)")
    return parser


@tool_main(interrupted_exit=0)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from tqdm import tqdm

    from ..messages import BagError, BagReader
    from ..ros.replay import Replayer, ReplayOptions, parse_remap
    from ..ros.transport import use_large_data_transport

    try:
        remaps = dict(parse_remap(text) for text in args.remap)
        options = ReplayOptions(rate=args.rate, loop=args.loop, topics=args.topics, start_offset_s=args.start_offset,
                                clock=args.clock, restamp=args.restamp, remaps=remaps,
                                wait_for_all_acked_ms=args.wait_for_all_acked,
                                wait_for_subscribers_s=args.wait_for_subscribers)
        reader = BagReader(args.bag)
    except (BagError, ValueError) as error:
        print(f"hsm_replay: error: {error}", file=sys.stderr)
        return 1
    use_large_data_transport()
    # Ctrl-C and SIGTERM raise KeyboardInterrupt (tool_main), handled below; rclpy's own handler
    # would shut the context down under the next publish instead.
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("hsm_replay")
    bar = tqdm(desc=f"replaying {args.bag.name}", unit="msg")
    try:
        replayer = Replayer(node, reader, options, progress=bar.update)
        for topic, why in replayer.result.skipped_topics.items():
            print(f"hsm_replay: warning: skipping {topic}: {why}", file=sys.stderr)
        unmatched = replayer.wait_for_subscribers()
        if options.wait_for_subscribers_s > 0 and unmatched and len(unmatched) == len(replayer.topics()):
            print(f"hsm_replay: warning: no subscriber on {', '.join(unmatched)} within "
                  f"{options.wait_for_subscribers_s:g} s; playing anyway", file=sys.stderr)
        time.sleep(args.delay)
        result = replayer.run()
        bar.close()
        for topic in replayer.wait_for_all_acked():
            print(f"hsm_replay: warning: {topic}: not every message was acknowledged within "
                  f"{args.wait_for_all_acked:g} ms", file=sys.stderr)
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not break the clean-up
        bar.close()
        print(f"interrupted: published {bar.n} messages")
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"published {result.published} messages")
    if result.stopped_early:
        print(f"hsm_replay: error: {result.stopped_early}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
