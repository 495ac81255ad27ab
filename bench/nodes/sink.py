"""A subscriber that only counts what it receives (std_msgs/String or sensor_msgs/PointCloud2).

Usage: sink.py --name N --topic T --type string|cloud [--count-file F]
With --count-file it rewrites F with the count every second (and at exit).
"""

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", required=True)
    parser.add_argument("--topic", required=True)
    parser.add_argument("--type", choices=("string", "cloud"), default="string")
    parser.add_argument("--count-file")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    count = 0
    last_write = time.monotonic()

    def on_message(_msg: object) -> None:
        nonlocal count, last_write
        count += 1
        if args.count_file and time.monotonic() - last_write > 1.0:
            last_write = time.monotonic()
            with open(args.count_file, "w") as fh:
                fh.write(str(count))

    msg_type = String if args.type == "string" else PointCloud2
    node.create_subscription(msg_type, args.topic, on_message, QoSProfile(depth=100))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        if args.count_file:
            with open(args.count_file, "w") as fh:
                fh.write(str(count))
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
