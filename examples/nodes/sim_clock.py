"""A simulator's clock: rosgraph_msgs/Clock on /clock, knowing nothing of faultplane.

Usage: sim_clock.py [--start-s 1000] [--rate 100] [--ros-args ...]

Publishes sim time ``--start-s`` plus the wall time elapsed since it started, --rate
times a second (what a use_sim_time node's clock reads). Exits on SIGINT/SIGTERM.
"""

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from rosgraph_msgs.msg import Clock


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--start-s", type=float, default=1000.0)
    parser.add_argument("--rate", type=float, default=100.0)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node("sim_clock")
    pub = node.create_publisher(Clock, "/clock", 10)
    started = time.monotonic()

    def tick() -> None:
        ns = int((args.start_s + time.monotonic() - started) * 1e9)
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(ns, 1_000_000_000)
        pub.publish(msg)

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
