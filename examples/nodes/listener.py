"""A plain rclpy subscriber that records what it receives, for tests.

Usage: listener.py --out FILE [--topic /chatter] [--name listener] [--ros-args ...]
Appends one line per message to FILE: "<data> <receive time ns>" (flushed at once), so a
test can synchronise on the file's content.
"""

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--topic", default="/chatter")
    parser.add_argument("--name", default="listener")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    with open(args.out, "a", buffering=1) as out:

        def on_message(msg: String) -> None:
            out.write(f"{msg.data} {time.time_ns()}\n")

        node.create_subscription(String, args.topic, on_message, 1000)
        try:
            rclpy.spin(node)
        except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
            pass
        finally:
            node.destroy_node()
            rclpy.try_shutdown()


if __name__ == "__main__":
    main()
