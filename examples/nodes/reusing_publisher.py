"""A publisher that builds its message once and publishes that same object every tick.

Usage: reusing_publisher.py --state-file F [--type scan|cloud] [--topic /reused]
                            [--rate 50] [--name reusing_publisher] [--ros-args ...]

Drivers often do this: the message is allocated once and only its stamp changes. With
``--type scan`` it is a sensor_msgs/LaserScan whose 16 ``ranges`` are all 5.0; with
``--type cloud`` a sensor_msgs/PointCloud2 with one field named ``x``. Each tick sets
``header.stamp.sec`` to the publish count (from 1) and publishes the object. After every
publish the node writes what its own object holds to --state-file, JSON
``{"published": n, "ranges0": ..., "field0": ...}`` (atomically replaced), so a test
can check that nothing changed the node's object behind its back.
"""

import argparse
import json
import os
import sys

import rclpy
from rclpy.node import Node
from sensor_msgs.msg import LaserScan, PointCloud2, PointField


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--type", choices=("scan", "cloud"), default="scan")
    parser.add_argument("--topic", default="/reused")
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--name", default="reusing_publisher")
    parser.add_argument("--state-file", required=True)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    msg: LaserScan | PointCloud2
    if args.type == "scan":
        msg = LaserScan(range_min=0.1, range_max=30.0, ranges=[5.0] * 16)
        msg.header.frame_id = "laser"
    else:
        msg = PointCloud2(height=1, width=4, point_step=4, row_step=16, is_dense=True,
                          fields=[PointField(name="x", offset=0, datatype=PointField.FLOAT32,
                                             count=1)], data=bytes(16))
        msg.header.frame_id = "cloud"
    pub = node.create_publisher(type(msg), args.topic, 1000)
    published = 0

    def tick() -> None:
        nonlocal published
        published += 1
        msg.header.stamp.sec = published
        pub.publish(msg)
        state = {"published": published,
                 "ranges0": float(msg.ranges[0]) if isinstance(msg, LaserScan) else None,
                 "field0": msg.fields[0].name if isinstance(msg, PointCloud2) else None}
        tmp = args.state_file + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(state, fh)
        os.replace(tmp, args.state_file)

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
