"""A plain rclpy publisher that knows nothing of faultplane.

Usage: talker.py [--topic /chatter] [--rate 50] [--count 0] [--ros-args ...]
Publishes std_msgs/String "<n>" messages (n from 1) and exits on SIGINT/SIGTERM.
"""

import argparse
import signal
import sys

import rclpy
from rclpy.node import Node
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--topic", default="/chatter")
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--count", type=int, default=0)
    parser.add_argument("--name", default="talker")
    parser.add_argument("--ignore-sigterm", action="store_true")
    parser.add_argument("--ignore-sigint", action="store_true")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    if args.ignore_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if args.ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    node = Node(args.name)
    pub = node.create_publisher(String, args.topic, 100)
    sent = 0

    def tick() -> None:
        nonlocal sent
        if args.count and sent >= args.count:
            return
        sent += 1
        pub.publish(String(data=str(sent)))

    node.create_timer(1.0 / args.rate, tick)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
