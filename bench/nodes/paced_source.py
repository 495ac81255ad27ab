"""A publisher paced by the clock, not by an rclpy timer, for rate-accuracy benchmarks.

Usage: paced_source.py --topic T --rate HZ --seconds S --start-file F --done-file D
                       [--prefix P] [--name paced_source]
Once F exists and a subscription is matched, publishes std_msgs/String
``[P:]<n>:<publish time ns>`` at HZ for S seconds, each due at start + n / HZ (sleeping
until shortly before and spinning the rest, so the pace holds at several kHz), then
writes D (the count) and idles until SIGINT/SIGTERM.
"""

import argparse
import os
import sys
import time

import rclpy
from rclpy.node import Node
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--topic", required=True)
    parser.add_argument("--rate", type=float, required=True)
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--start-file", required=True)
    parser.add_argument("--done-file", required=True)
    parser.add_argument("--prefix", default="")
    parser.add_argument("--name", default="paced_source")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    pub = node.create_publisher(String, args.topic, 1000)
    try:
        while not (os.path.exists(args.start_file) and pub.get_subscription_count() > 0):
            time.sleep(0.01)
        msg = String()
        period = 1.0 / args.rate
        start = time.perf_counter()
        total = int(args.rate * args.seconds)
        for n in range(1, total + 1):
            due = start + (n - 1) * period
            while (left := due - time.perf_counter()) > 0:
                if left > 0.002:
                    time.sleep(left - 0.001)
            data = f"{n}:{time.time_ns()}"
            msg.data = f"{args.prefix}:{data}" if args.prefix else data
            pub.publish(msg)
        with open(args.done_file, "w") as fh:
            fh.write(str(total))
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
