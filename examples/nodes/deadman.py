"""A dead-man switch with a known reaction: its output goes to zero exactly ``--hold``
seconds after its input stops.

Usage: deadman.py [--input /deadman/input] [--output /deadman/output] [--hold 0.2]
                  [--rate 500] [--name deadman] [--ros-args ...]

Subscribes to std_msgs/String on --input (any content) and publishes
geometry_msgs/PointStamped on --output at --rate Hz: ``point.x`` is 1.0 while the last
input arrived less than --hold seconds ago, 0.0 from then on (also before any input);
``header.stamp`` is the arrival time (unix) of that last input. The first zero after an
input stops is published at ``last input + hold`` (the loop wakes for it), so a
measurement of its reaction has a truth to be checked against. Plain rclpy: knows
nothing of faultplane.
"""

import argparse
import sys
import threading
import time

import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--input", default="/deadman/input")
    parser.add_argument("--output", default="/deadman/output")
    parser.add_argument("--hold", type=float, default=0.2)
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--name", default="deadman")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    publisher = node.create_publisher(PointStamped, args.output, 100)
    lock = threading.Lock()
    last_input = [0.0]

    def on_input(_msg: String) -> None:
        now = time.time()
        with lock:
            last_input[0] = now

    node.create_subscription(String, args.input, on_input, 100)
    stop = threading.Event()

    def publish_loop() -> None:
        period = 1.0 / args.rate
        next_tick = time.time()
        while not stop.is_set():
            with lock:
                last = last_input[0]
            now = time.time()
            msg = PointStamped()
            msg.header.stamp.sec = int(last)
            msg.header.stamp.nanosec = int((last - int(last)) * 1e9)
            msg.point.x = 1.0 if last and now < last + args.hold else 0.0
            publisher.publish(msg)
            next_tick += period
            wake = next_tick
            if last and now < last + args.hold:
                wake = min(wake, last + args.hold)  # the zero goes out on time
            stop.wait(max(0.0, wake - time.time()))

    thread = threading.Thread(target=publish_loop, daemon=True)
    thread.start()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        stop.set()
        thread.join(2)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
