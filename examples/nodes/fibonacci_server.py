"""An action server of test_msgs/action/Fibonacci, with a parameter.

Usage: fibonacci_server.py [--action /fibonacci] [--name fibonacci] [--ros-args ...]

Each goal of ``order`` n gets n feedback messages (the sequence so far, 20 ms apart) and the result
``sequence`` (n + 1 numbers: 0, 1, 1, 2, ...). A goal whose order exceeds the parameter
``max_order`` (declared, default 20) is rejected; a negative order is aborted. Plain rclpy:
knows nothing of faultplane.
"""

import sys
import time

import rclpy
from rclpy.action import ActionServer, GoalResponse
from rclpy.node import Node
from test_msgs.action import Fibonacci


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    action = argv[argv.index("--action") + 1] if "--action" in argv else "/fibonacci"
    name = argv[argv.index("--name") + 1] if "--name" in argv else "fibonacci"
    rclpy.init(args=sys.argv)
    node = Node(name)
    node.declare_parameter("max_order", 20)

    def accept(goal: Fibonacci.Goal) -> GoalResponse:
        limit = node.get_parameter("max_order").value
        return GoalResponse.REJECT if goal.order > limit else GoalResponse.ACCEPT

    def execute(handle):  # type: ignore[no-untyped-def]
        order = handle.request.order
        if order < 0:
            handle.abort()
            return Fibonacci.Result()
        sequence = [0, 1][:order + 1]
        while len(sequence) < order + 1:
            sequence.append(sequence[-1] + sequence[-2])
        for n in range(1, order + 1):
            handle.publish_feedback(Fibonacci.Feedback(sequence=sequence[:n]))
            time.sleep(0.02)  # a goal that takes a while, as real ones do
        handle.succeed()
        return Fibonacci.Result(sequence=sequence)

    ActionServer(node, Fibonacci, action, execute, goal_callback=accept)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
