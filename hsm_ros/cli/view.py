"""``hsm_view``: watch and steer a running hsm_node from the Foxglove app (web or desktop, or
Lichtblick, its open-source fork), no ROS installation needed on the watching side. It serves the
node's stage disparities, disparity, depth, points, the left image, the deadline's account
(``disparity/info``) and ``/diagnostics`` on a Foxglove WebSocket, and its parameters for the
app's Parameters panel. It joins the environment's ROS_DOMAIN_ID, as every ROS tool does, and
subscribes to a topic only while the app shows it. Ctrl-C ends it (exit status 0)."""

from __future__ import annotations

import argparse
import sys
import threading

from .signals import tool_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_view", description=__doc__)
    parser.add_argument("--node", default="hsm_node",
                        help="the node whose parameters the app shows (default hsm_node, under --namespace)")
    parser.add_argument("--namespace", default="/", help="the node's namespace (default /)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to serve on (default 127.0.0.1, this machine only; 0.0.0.0 lets other "
                             "machines watch and set parameters: the protocol has no authentication)")
    parser.add_argument("--port", type=int, default=8765, help="port (default 8765, where the app looks; 0: any free)")
    return parser


@tool_main(interrupted_exit=0)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        print(f"hsm_view: error: --port {args.port} is not a port (0-65535)", file=sys.stderr)
        return 2
    from ..ros.inspect import Inspector
    from ..ros.viewer import ViewerBridge

    with Inspector(name="hsm_view") as inspector:
        try:
            bridge = ViewerBridge(inspector, node_name=args.node, namespace=args.namespace, host=args.host,
                                  port=args.port)
        except RuntimeError as error:  # the address is taken or cannot be bound
            print(f"hsm_view: error: cannot serve on {args.host}:{args.port}: {error}", file=sys.stderr)
            return 1
        try:
            print(f"hsm_view: serving {bridge.node_name} on ws://{args.host}:{bridge.port} : in Foxglove, "
                  f"Open connection > Foxglove WebSocket > ws://{args.host}:{bridge.port} (Ctrl-C ends)", flush=True)
            threading.Event().wait()
        finally:
            bridge.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
