"""A plain rclpy node that reads its ROS clock, and knows nothing of faultplane.

Usage: clock_node.py [--name clock_node] [--second NAME] --out FILE [--rate 20]
                     [--threshold-s 0.5] [--ros-args ...]

Every 1/--rate s each node appends ``now <node> <time.time_ns()> <get_clock().now() ns>``
to --out. The first node registers a clock jump callback (``create_jump_callback``,
``min_forward`` --threshold-s, ``min_backward`` -threshold-s) appending ``pre <node>
<time ns>`` and ``post <node> <time ns> <delta ns> <clock change>``. ``--second`` adds
a second node in the same process (same lines, no jump callback). Exits on
SIGINT/SIGTERM.
"""

import argparse
import sys
import time

import rclpy
from rclpy.clock import JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", default="clock_node")
    parser.add_argument("--second")
    parser.add_argument("--out", required=True)
    parser.add_argument("--rate", type=float, default=20.0)
    parser.add_argument("--threshold-s", type=float, default=0.5)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    out = open(args.out, "a", buffering=1)  # noqa: SIM115
    nodes = [Node(args.name)] + ([Node(args.second)] if args.second else [])
    first = nodes[0]
    name = first.get_fully_qualified_name()
    threshold_ns = int(args.threshold_s * 1e9)

    def pre() -> None:
        out.write(f"pre {name} {time.time_ns()}\n")

    def post(jump: TimeJump) -> None:
        out.write(f"post {name} {time.time_ns()} {jump.delta.nanoseconds} "
                  f"{jump.clock_change.name}\n")

    jump_handle = first.get_clock().create_jump_callback(  # kept for unregister() at the end
        JumpThreshold(min_forward=Duration(nanoseconds=threshold_ns),
                      min_backward=Duration(nanoseconds=-threshold_ns)),
        pre_callback=pre, post_callback=post)
    executor = SingleThreadedExecutor()
    for node in nodes:
        def read(node: Node = node) -> None:
            out.write(f"now {node.get_fully_qualified_name()} {time.time_ns()} "
                      f"{node.get_clock().now().nanoseconds}\n")
        node.create_timer(1.0 / args.rate, read)
        executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        jump_handle.unregister()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
