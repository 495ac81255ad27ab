"""A plain rclpy publisher that knows nothing of faultplane.

Usage: talker.py [--topic /chatter] [--rate 50] [--count 0] [--name talker]
                 [--prefix P] [--stamp] [--start-file F] [--done-file F]
                 [--wait-subscribers N] [--depth N] [--transient-local] [--ros-args ...]

Publishes std_msgs/String messages whose data is ``[P:]<n>[:<publish time ns>]`` with n
counting from 1 (the publisher's sequence number). With --start-file it publishes only
once that file exists; with --count it stops after n messages and then writes
--done-file. ``--depth`` is the publisher's KEEP_LAST depth (1000; a stock node uses 10),
``--transient-local`` makes it latch its last ``--depth`` messages for late joiners.
Exits on SIGINT/SIGTERM (unless told to ignore them).
"""

import argparse
import os
import signal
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
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--count", type=int, default=0)
    parser.add_argument("--name", default="talker")
    parser.add_argument("--prefix", default="")
    parser.add_argument("--stamp", action="store_true")
    parser.add_argument("--start-file")
    parser.add_argument("--done-file")
    parser.add_argument("--wait-subscribers", type=int, default=0,
                        help="publish only once this many subscriptions are matched")
    parser.add_argument("--depth", type=int, default=1000)
    parser.add_argument("--transient-local", action="store_true")
    parser.add_argument("--ignore-sigterm", action="store_true")
    parser.add_argument("--ignore-sigint", action="store_true")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    if args.ignore_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if args.ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    node = Node(args.name)
    qos = QoSProfile(depth=args.depth)
    if args.transient_local:
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    pub = node.create_publisher(String, args.topic, qos)
    sent = 0
    msg = String()  # reused on purpose: publishers commonly do this

    def tick() -> None:
        nonlocal sent
        if args.start_file and not os.path.exists(args.start_file):
            return
        if sent == 0 and pub.get_subscription_count() < args.wait_subscribers:
            return
        if args.count and sent >= args.count:
            return
        sent += 1
        data = f"{args.prefix}:{sent}" if args.prefix else str(sent)
        if args.stamp:
            data = f"{data}:{time.time_ns()}"
        msg.data = data
        pub.publish(msg)
        if args.count and sent == args.count and args.done_file:
            with open(args.done_file, "w") as fh:
                fh.write(str(sent))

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
