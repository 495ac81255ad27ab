"""Safety watchdog: forces zero velocity when /scan is stale or holds NaN ranges.

Passes /cmd_vel_nav through to /cmd_vel, except when /scan is stale — no scan arrived
for 300 ms, or the last one was stamped more than 300 ms ago (a lagging stream) — or the
last scan holds a NaN range: then it publishes zero velocity. Publishes its verdict
as std_msgs/String on /safety/state ("ok", "stale", "nan"). Checks at 50 Hz.
Plain rclpy: knows nothing of faultplane.
"""

import math
import sys
import time

import rclpy
from geometry_msgs.msg import Twist
from rclpy.node import Node
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

STALE_S = 0.300


class SafetyWatchdog(Node):
    def __init__(self) -> None:
        super().__init__("safety_watchdog")
        self.last_scan = 0.0
        self.last_stamp = 0.0
        self.scan_has_nan = False
        self.requested = Twist()
        self.cmd_pub = self.create_publisher(Twist, "/cmd_vel", 10)
        self.state_pub = self.create_publisher(String, "/safety/state", 10)
        self.create_subscription(LaserScan, "/scan", self.on_scan, 10)
        self.create_subscription(Twist, "/cmd_vel_nav", self.on_cmd, 10)
        self.create_timer(0.02, self.tick)

    def on_scan(self, scan: LaserScan) -> None:
        self.last_scan = time.monotonic()
        self.last_stamp = scan.header.stamp.sec + scan.header.stamp.nanosec * 1e-9
        self.scan_has_nan = any(math.isnan(r) for r in scan.ranges)

    def on_cmd(self, cmd: Twist) -> None:
        self.requested = cmd

    def tick(self) -> None:
        if (time.monotonic() - self.last_scan > STALE_S
                or time.time() - self.last_stamp > STALE_S):
            state = "stale"
        elif self.scan_has_nan:
            state = "nan"
        else:
            state = "ok"
        self.cmd_pub.publish(self.requested if state == "ok" else Twist())
        self.state_pub.publish(String(data=state))


def main() -> None:
    rclpy.init(args=sys.argv)
    node = SafetyWatchdog()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
