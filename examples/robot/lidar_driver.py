"""Lidar driver: sensor_msgs/LaserScan on /scan at 20 Hz.

A simulated 2D lidar facing forward in a corridor with a wall ``--obstacle`` metres ahead
of the start position; the robot's position comes from /odom, so the wall gets closer as
the robot drives. Plain rclpy: knows nothing of faultplane.
"""

import argparse
import math
import sys

import rclpy
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import LaserScan

BEAMS = 181  # -90°..+90°, 1° apart


class LidarDriver(Node):
    def __init__(self, obstacle: float, rate: float) -> None:
        super().__init__("lidar_driver")
        self.obstacle = obstacle
        self.x = 0.0
        self.pub = self.create_publisher(LaserScan, "/scan", 10)
        self.create_subscription(Odometry, "/odom", self.on_odom, 10)
        self.create_timer(1.0 / rate, self.tick)

    def on_odom(self, msg: Odometry) -> None:
        self.x = msg.pose.pose.position.x

    def tick(self) -> None:
        scan = LaserScan()
        scan.header.stamp = self.get_clock().now().to_msg()
        scan.header.frame_id = "laser"
        scan.angle_min, scan.angle_max = -math.pi / 2, math.pi / 2
        scan.angle_increment = math.pi / (BEAMS - 1)
        scan.range_min, scan.range_max = 0.05, 30.0
        ahead = max(self.obstacle - self.x, 0.05)
        ranges = []
        for i in range(BEAMS):
            angle = scan.angle_min + i * scan.angle_increment
            # The wall is perpendicular to the heading; corridor walls 2 m to each side.
            to_wall = ahead / math.cos(angle) if abs(math.cos(angle)) > 1e-6 else 30.0
            to_side = 2.0 / abs(math.sin(angle)) if abs(math.sin(angle)) > 1e-6 else 30.0
            ranges.append(min(to_wall, to_side, scan.range_max))
        scan.ranges = ranges
        self.pub.publish(scan)


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--obstacle", type=float, default=1000.0, help="metres to the wall")
    parser.add_argument("--rate", type=float, default=20.0)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = LidarDriver(args.obstacle, args.rate)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
