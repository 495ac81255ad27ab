"""A plain rclpy subscriber that records what it receives, for tests.

Usage: listener.py --out FILE [--topic /chatter] [--name listener] [--depth N]
                   [--transient-local] [--start-file F] [--ros-args ...]
Appends one line per message to FILE: "<data> <receive time ns>" (flushed at once), so a
test can synchronise on the file's content. ``--depth`` is the subscription's KEEP_LAST
depth (1000; a stock node uses 10); ``--transient-local`` asks for latched messages; with
``--start-file`` the subscription is created only once that file exists.
"""

import argparse
import os
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--topic", default="/chatter")
    parser.add_argument("--name", default="listener")
    parser.add_argument("--out", required=True)
    parser.add_argument("--depth", type=int, default=1000)
    parser.add_argument("--transient-local", action="store_true")
    parser.add_argument("--start-file")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    with open(args.out, "a", buffering=1) as out:

        def on_message(msg: String) -> None:
            out.write(f"{msg.data} {time.time_ns()}\n")

        qos = QoSProfile(depth=args.depth)
        if args.transient_local:
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        subscribed = False

        def subscribe() -> None:
            nonlocal subscribed
            if not subscribed and (not args.start_file or os.path.exists(args.start_file)):
                subscribed = True
                node.create_subscription(String, args.topic, on_message, qos)

        subscribe()
        if not subscribed:
            node.create_timer(0.02, subscribe)
        try:
            rclpy.spin(node)
        except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
            pass
        finally:
            node.destroy_node()
            rclpy.try_shutdown()


if __name__ == "__main__":
    main()
