"""Odometry source: nav_msgs/Odometry on /odom at 50 Hz, integrating /cmd_vel.

Plain rclpy: knows nothing of faultplane.
"""

import sys

import rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node

RATE_HZ = 50.0


class OdometrySource(Node):
    def __init__(self) -> None:
        super().__init__("odometry")
        self.x = 0.0
        self.v = 0.0
        self.pub = self.create_publisher(Odometry, "/odom", 10)
        self.create_subscription(Twist, "/cmd_vel", self.on_cmd, 10)
        self.create_timer(1.0 / RATE_HZ, self.tick)

    def on_cmd(self, msg: Twist) -> None:
        self.v = msg.linear.x

    def tick(self) -> None:
        self.x += self.v / RATE_HZ
        odom = Odometry()
        odom.header.stamp = self.get_clock().now().to_msg()
        odom.header.frame_id = "odom"
        odom.child_frame_id = "base_link"
        odom.pose.pose.position.x = self.x
        odom.pose.pose.orientation.w = 1.0
        odom.twist.twist.linear.x = self.v
        self.pub.publish(odom)


def main() -> None:
    rclpy.init(args=sys.argv)
    node = OdometrySource()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
