"""rclpy LaserScan nodes for the field-edit tests, the twins of native/nodes/scan_talker.c
and scan_listener.c (the same content and the same output format).

    scan_nodes.py talker NODE TOPIC PERIOD_MS
    scan_nodes.py listener NODE TOPIC OUT

The talker publishes forever: header.frame_id its sequence number ("1", "2", ...), 360
ranges of 0.5 + n / 1000 m (float32). The listener appends "<header.frame_id>
<range_max> <ranges...>" per scan to OUT.
"""

from __future__ import annotations

import sys

import rclpy
from rclpy.qos import QoSProfile
from sensor_msgs.msg import LaserScan

BEAMS = 360


def talker(node_name: str, topic: str, period_ms: int) -> None:
    node = rclpy.create_node(node_name)
    publisher = node.create_publisher(LaserScan, topic, QoSProfile(depth=1000))
    count = 0

    def publish() -> None:
        nonlocal count
        count += 1
        scan = LaserScan()
        scan.header.frame_id = str(count)
        scan.range_min, scan.range_max = 0.1, 30.0
        scan.ranges = [0.5 + count / 1000] * BEAMS
        publisher.publish(scan)

    node.create_timer(period_ms / 1000, publish)
    rclpy.spin(node)


def listener(node_name: str, topic: str, out_path: str) -> None:
    node = rclpy.create_node(node_name)
    out = open(out_path, "a", buffering=1)  # noqa: SIM115 (open for the node's life)

    def heard(scan: LaserScan) -> None:
        values = " ".join(repr(float(r)) for r in scan.ranges)
        out.write(f"{scan.header.frame_id} {float(scan.range_max)!r} {values}\n")

    node.create_subscription(LaserScan, topic, heard, QoSProfile(depth=1000))
    rclpy.spin(node)


if __name__ == "__main__":
    rclpy.init()
    role, name, topic, arg = sys.argv[1:5]
    if role == "talker":
        talker(name, topic, int(arg))
    else:
        listener(name, topic, arg)
