"""A plain rclpy action server (test_msgs/action/Fibonacci) that knows nothing of faultplane.

Usage: action_server.py --action /fib [--name server] [--feedback K] [--step-ms S]
                        [--settle-ms W] [--never-execute] [--out FILE] [--ros-args ...]

Accepts every goal. Its execute callback publishes K feedback messages (the i-th carries
``sequence=[i]``), S ms apart, stopping early once ``goal_handle.is_active`` is False,
then, W ms later, succeeds with ``sequence=[order, K]`` (feedback and result travel
apart, and rclpy's client drops a goal's feedback that arrives after its result). With
--out it appends ``goal <order> <time ns>`` at the goal callback and
``ended <order> <active|inactive> <time ns>`` when the execute callback ends
(``inactive``: it found its goal ended by someone else). Goals run in parallel (a
multithreaded executor). With --never-execute accepted goals are never executed (its
handle-accepted callback keeps them ACCEPTED). Exits on SIGINT/SIGTERM.
"""

import argparse
import sys
import time

import rclpy
import rclpy.executors
from rclpy.action import ActionServer, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile
from test_msgs.action import Fibonacci


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--action", required=True)
    parser.add_argument("--name", default="server")
    parser.add_argument("--feedback", type=int, default=0)
    parser.add_argument("--step-ms", type=float, default=0.0)
    parser.add_argument("--settle-ms", type=float, default=0.0)
    parser.add_argument("--never-execute", action="store_true")
    parser.add_argument("--out")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    out = open(args.out, "a", buffering=1) if args.out else None  # noqa: SIM115

    def goal_callback(goal):  # type: ignore[no-untyped-def]
        if out is not None:
            out.write(f"goal {goal.order} {time.time_ns()}\n")
        return GoalResponse.ACCEPT

    def execute(goal_handle):  # type: ignore[no-untyped-def]
        order = goal_handle.request.order
        for i in range(1, args.feedback + 1):
            if not goal_handle.is_active:
                break
            goal_handle.publish_feedback(Fibonacci.Feedback(sequence=[i]))
            if args.step_ms:
                time.sleep(args.step_ms / 1000)
        if args.settle_ms:
            time.sleep(args.settle_ms / 1000)
        active = goal_handle.is_active
        if out is not None:
            out.write(f"ended {order} {'active' if active else 'inactive'} {time.time_ns()}\n")
        if active:
            goal_handle.succeed()
        return Fibonacci.Result(sequence=[order, args.feedback])

    # Deep queues: a test client sends hundreds of goals at once.
    deep = QoSProfile(depth=1000)
    accepted = {"handle_accepted_callback": lambda _goal_handle: None} \
        if args.never_execute else {}
    ActionServer(node, Fibonacci, args.action, execute, goal_callback=goal_callback, **accepted,
                 callback_group=ReentrantCallbackGroup(), goal_service_qos_profile=deep,
                 result_service_qos_profile=deep, feedback_pub_qos_profile=deep)
    executor = rclpy.executors.MultiThreadedExecutor(num_threads=8)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
