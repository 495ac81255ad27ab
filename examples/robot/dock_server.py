"""Dock server: the docking station's /dock action (test_msgs/action/Fibonacci as carrier).

A goal's ``order`` is the docking attempt's number. Docking takes 0.5 s: five feedback
messages (``sequence=[i]``, the progress in fifths) 100 ms apart, then the goal succeeds
with ``sequence=[order]``. Cancels are accepted. Plain rclpy: knows nothing of
faultplane.
"""

import sys
import time

import rclpy
import rclpy.executors
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from test_msgs.action import Fibonacci

STEPS = 5
STEP_S = 0.1


def execute(goal_handle):  # type: ignore[no-untyped-def]
    for i in range(1, STEPS + 1):
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
            return Fibonacci.Result()
        if not goal_handle.is_active:
            return Fibonacci.Result()
        goal_handle.publish_feedback(Fibonacci.Feedback(sequence=[i]))
        time.sleep(STEP_S)
    goal_handle.succeed()
    return Fibonacci.Result(sequence=[goal_handle.request.order])


def main() -> None:
    rclpy.init(args=sys.argv)
    node = Node("dock_server")
    ActionServer(node, Fibonacci, "/dock", execute,
                 cancel_callback=lambda _request: CancelResponse.ACCEPT,
                 callback_group=ReentrantCallbackGroup())
    executor = rclpy.executors.MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
