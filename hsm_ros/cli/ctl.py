"""``hsm_ctl``: look at and steer a running hsm_node without the ros2 command line (a pip install
has none): ``topics`` (types, publishers, rates, stamp ages), ``echo`` (a line per answered frame:
stage, size, disparity range, the deadline's account), ``param get|set|dump``. It joins the
environment's ROS_DOMAIN_ID, as every ROS tool does."""

from __future__ import annotations

import argparse
import math
import sys

from .signals import tool_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_ctl", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    topics = commands.add_parser("topics", help="every topic with its type, publishers, rate and stamp age")
    topics.add_argument("--seconds", type=float, default=3.0, help="how long rates are measured (default 3)")
    echo = commands.add_parser("echo", help="a line per frame the node answers (disparity with disparity/info)")
    echo.add_argument("--namespace", default="/", help="the node's namespace (default /)")
    echo.add_argument("--count", type=int, default=10, help="frames to show (default 10)")
    echo.add_argument("--timeout", type=float, default=30.0, help="give up after this many seconds (default 30)")
    param = commands.add_parser("param", help="a running node's parameters")
    actions = param.add_subparsers(dest="action", required=True)
    get = actions.add_parser("get", help="print parameters' values")
    get.add_argument("node", help="node name, e.g. hsm_node or /stereo/hsm_node")
    get.add_argument("names", nargs="+")
    set_ = actions.add_parser("set", help="change a parameter at runtime")
    set_.add_argument("node")
    set_.add_argument("name")
    set_.add_argument("value")
    dump = actions.add_parser("dump", help="every parameter as a --params-file YAML")
    dump.add_argument("node")
    return parser


@tool_main(interrupted_exit=0)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ..ros.inspect import Inspector, Parameters, frame_lines, parse_value, topic_table

    with Inspector() as inspector:
        try:
            if args.command == "topics":
                rows = topic_table(inspector, seconds=args.seconds)
                width = max((len(row["topic"]) for row in rows), default=5)
                print(f"{'topic':<{width}}  {'type':<34} {'pubs':>4} {'Hz':>7} {'age ms':>8}")
                for row in rows:
                    age = "" if math.isnan(row["age_ms"]) else f"{row['age_ms']:.0f}"
                    print(f"{row['topic']:<{width}}  {row['type']:<34} {row['publishers']:>4} "
                          f"{row['rate_hz']:>7.2f} {age:>8}")
            elif args.command == "echo":
                shown = 0
                for line in frame_lines(inspector, namespace=args.namespace, count=args.count, timeout_s=args.timeout):
                    print(line, flush=True)
                    shown += 1
                if shown < args.count:
                    print(f"hsm_ctl: error: {shown} of {args.count} frames in {args.timeout:g} s (is the node running "
                          "and fed? hsm_ctl topics lists what is there)", file=sys.stderr)
                    return 1
            else:
                parameters = Parameters(inspector, args.node)
                if args.action == "get":
                    for name, value in parameters.get(args.names).items():
                        print(f"{name}: {value!r}")
                elif args.action == "set":
                    print(parameters.set(args.name, parse_value(args.name, args.value)))
                else:
                    print(parameters.dump())
        except (TimeoutError, KeyError, ValueError) as error:
            print(f"hsm_ctl: error: {str(error).strip(chr(39))}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
