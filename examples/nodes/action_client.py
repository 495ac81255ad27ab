"""A plain rclpy action client (test_msgs/action/Fibonacci) that knows nothing of faultplane.

Usage: action_client.py --action /fib [--name client] --out FILE [--count N]
                        [--deadline-s D] [--start-file F]
                        [--continuous --timeout-s T] [--ros-args ...]

Waits for the server, then writes ``FILE.ready``. Batch mode (default): once
--start-file exists, sends goals with ``order`` 1..N (in that order, without waiting),
asks each accepted goal's result, waits until every goal has its answer and result or
--deadline-s passed, and writes one line per goal
``<n> <accepted|rejected|lost> <status|-> <accept ms|-> <result ms|-> <feedback i,j,..|->``
(status: the result's GoalStatus, ``-`` without one; result ms: from the goal's
acceptance to its result; feedback: the numbers of the feedback messages received),
then ``FILE.done``, and spins on until ended. Continuous mode: one goal at a time,
each given --timeout-s for its answer and result, appending
``<time ns> <n> <ok|rejected|lost|status<s>> <ms from the send to the result>``.
"""

import argparse
import os
import sys
import threading
import time

import rclpy
import rclpy.executors
from rclpy.action import ActionClient
from rclpy.node import Node
from rclpy.qos import QoSProfile
from test_msgs.action import Fibonacci

SUCCEEDED = 4


class Goal:
    def __init__(self, n: int) -> None:
        self.n = n
        self.sent = time.monotonic()
        self.accepted_at: float | None = None
        self.handle = None
        self.result = None
        self.result_at: float | None = None
        self.feedback: list[int] = []
        self.answered = threading.Event()
        self.finished = threading.Event()

    def line(self) -> str:
        if self.handle is None:
            return f"{self.n} lost - - - -"
        if not self.handle.accepted:
            return f"{self.n} rejected - - - -"
        accept_ms = f"{(self.accepted_at - self.sent) * 1000:.1f}"
        status = str(self.result.status) if self.result is not None else "-"
        result_ms = (f"{(self.result_at - self.accepted_at) * 1000:.1f}"
                     if self.result_at is not None else "-")
        feedback = ",".join(map(str, self.feedback)) or "-"
        return f"{self.n} accepted {status} {accept_ms} {result_ms} {feedback}"


def send(client: ActionClient, n: int) -> Goal:
    goal = Goal(n)

    def on_result(future) -> None:  # type: ignore[no-untyped-def]
        goal.result_at = time.monotonic()
        goal.result = future.result()
        goal.finished.set()

    def on_answer(future) -> None:  # type: ignore[no-untyped-def]
        goal.accepted_at = time.monotonic()
        goal.handle = future.result()
        goal.answered.set()
        if goal.handle.accepted:
            goal.handle.get_result_async().add_done_callback(on_result)
        else:
            goal.finished.set()

    future = client.send_goal_async(Fibonacci.Goal(order=n),
                                    feedback_callback=lambda m: goal.feedback.append(
                                        m.feedback.sequence[0]))
    future.add_done_callback(on_answer)
    return goal


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--action", required=True)
    parser.add_argument("--name", default="client")
    parser.add_argument("--out", required=True)
    parser.add_argument("--count", type=int, default=10)
    parser.add_argument("--deadline-s", type=float, default=10.0)
    parser.add_argument("--start-file")
    parser.add_argument("--continuous", action="store_true")
    parser.add_argument("--timeout-s", type=float, default=1.0)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    deep = QoSProfile(depth=1000)  # batch mode sends hundreds of goals at once
    client = ActionClient(node, Fibonacci, args.action, goal_service_qos_profile=deep,
                          result_service_qos_profile=deep, feedback_sub_qos_profile=deep)
    executor = rclpy.executors.MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        while not client.wait_for_server(timeout_sec=1.0):
            pass
        open(args.out + ".ready", "w").close()
        if args.continuous:
            run_continuous(client, args)
        else:
            run_batch(client, args)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        if rclpy.ok():
            rclpy.shutdown()


def run_batch(client: ActionClient, args) -> None:  # type: ignore[no-untyped-def]
    while args.start_file and not os.path.exists(args.start_file):
        time.sleep(0.02)
    goals = [send(client, n) for n in range(1, args.count + 1)]
    deadline = time.monotonic() + args.deadline_s
    for goal in goals:
        goal.finished.wait(max(0.0, deadline - time.monotonic()))
    time.sleep(0.2)  # feedback still in flight behind a result
    with open(args.out, "w") as out:
        for goal in goals:
            out.write(goal.line() + "\n")
    open(args.out + ".done", "w").close()
    threading.Event().wait()  # until ended: its agent still answers the block's exit


def run_continuous(client: ActionClient, args) -> None:  # type: ignore[no-untyped-def]
    n = 0
    with open(args.out, "a", buffering=1) as out:
        while rclpy.ok():
            n += 1
            goal = send(client, n)
            finished = goal.finished.wait(args.timeout_s)
            if goal.handle is not None and not goal.handle.accepted:
                outcome = "rejected"
            elif not finished:
                outcome = "lost"
            elif goal.result.status == SUCCEEDED:
                outcome = "ok"
            else:
                outcome = f"status{goal.result.status}"
            took_ms = (time.monotonic() - goal.sent) * 1000
            out.write(f"{time.time_ns()} {n} {outcome} {took_ms:.3f}\n")
            if not finished:
                time.sleep(0.05)


if __name__ == "__main__":
    main()
