"""A node that records when it is up and when it goes, for the kill_node benchmark.

Usage: kill_target.py --name N --log F
Appends JSON lines to F: {"pid", "event": "up", "t"} once its node and publisher exist
(time.time()), and {"pid", "event": "exit", "t"} on SIGTERM, right before os._exit(0):
so the benchmark knows the process's own start and exit times. (rclpy's own signal
handlers are off; a 10 ms timer lets the Python handler run.)
"""

import argparse
import contextlib
import json
import os
import signal
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", required=True)
    parser.add_argument("--log", required=True)
    args = parser.parse_args(argv[1:])

    def record(event: str) -> None:
        with open(args.log, "a") as fh:
            fh.write(json.dumps({"pid": os.getpid(), "event": event, "t": time.time()}) + "\n")

    def on_term(_sig: int, _frame: object) -> None:
        record("exit")
        os._exit(0)

    rclpy.init(args=sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, on_term)
    node = Node(args.name)
    node.create_publisher(String, "/kill_bench", 10)
    node.create_timer(0.01, lambda: None)  # the handler runs when spin wakes up
    record("up")
    with contextlib.suppress(KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        rclpy.spin(node)


if __name__ == "__main__":
    main()
