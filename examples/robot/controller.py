"""Controller: drives forward and stops before obstacles.

Publishes geometry_msgs/Twist on /cmd_vel_nav at 20 Hz: 0.5 m/s forward while the
nearest range ahead (±30°) is over 1 m, zero otherwise. The safety watchdog turns it into
/cmd_vel. Docks on request through the /dock action (docking.py). Plain rclpy: knows
nothing of faultplane.
"""

import math
import sys

import rclpy
from docking import Docking  # next to this script
from geometry_msgs.msg import Twist
from rclpy.node import Node
from sensor_msgs.msg import LaserScan

CRUISE_MPS = 0.5
STOP_DISTANCE_M = 1.0


class Controller(Node):
    def __init__(self) -> None:
        super().__init__("controller")
        self.nearest = math.inf
        self.pub = self.create_publisher(Twist, "/cmd_vel_nav", 10)
        self.create_subscription(LaserScan, "/scan", self.on_scan, 10)
        self.create_timer(0.05, self.tick)
        self.docking = Docking(self)

    def on_scan(self, scan: LaserScan) -> None:
        ahead = []
        for i, r in enumerate(scan.ranges):
            angle = scan.angle_min + i * scan.angle_increment
            if abs(angle) <= math.radians(30) and math.isfinite(r):
                ahead.append(r)
        self.nearest = min(ahead) if ahead else math.inf

    def tick(self) -> None:
        cmd = Twist()
        cmd.linear.x = CRUISE_MPS if self.nearest > STOP_DISTANCE_M else 0.0
        self.pub.publish(cmd)


def main() -> None:
    rclpy.init(args=sys.argv)
    node = Controller()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
