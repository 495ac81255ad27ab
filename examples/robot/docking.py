"""The controller's docking: on a request, a /dock goal, and its outcome reported.

A std_msgs/String on /dock/request (its data: the attempt's number) sends a goal to the
/dock action; /dock/state (std_msgs/String) says ``docking <n>``, then ``docked <n>`` or
``gave_up <n> <why>``: ``rejected``, ``aborted``, ``status<s>`` (another end state),
``no_server``, or ``timeout`` when the dock has not answered (goal response and result)
within ``TIMEOUT_S`` (the goal is then cancelled). Plain rclpy: knows nothing of
faultplane.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from rclpy.action import ActionClient
from std_msgs.msg import String
from test_msgs.action import Fibonacci

TIMEOUT_S = 4.0
SUCCEEDED, ABORTED = 4, 6


@dataclass
class Attempt:
    n: int
    deadline: float
    handle: Any = None
    done: bool = False


class Docking:
    """Docking for ``node`` (its executor runs every callback)."""

    def __init__(self, node: Any) -> None:
        self.client = ActionClient(node, Fibonacci, "/dock")
        self.state = node.create_publisher(String, "/dock/state", 10)
        node.create_subscription(String, "/dock/request", self.on_request, 10)
        node.create_timer(0.1, self.check_timeout)
        self.attempt: Attempt | None = None

    def report(self, attempt: Attempt, state: str, why: str = "") -> None:
        if state != "docking":
            if attempt.done:
                return  # a late answer of an attempt already given up
            attempt.done = True
        self.state.publish(String(data=f"{state} {attempt.n} {why}".strip()))

    def on_request(self, msg: String) -> None:
        attempt = self.attempt = Attempt(int(msg.data), time.monotonic() + TIMEOUT_S)
        if not self.client.server_is_ready():
            self.report(attempt, "gave_up", "no_server")
            return
        self.report(attempt, "docking")
        sent = self.client.send_goal_async(Fibonacci.Goal(order=attempt.n))
        sent.add_done_callback(lambda future: self.on_answer(attempt, future.result()))

    def on_answer(self, attempt: Attempt, handle: Any) -> None:
        if not handle.accepted:
            self.report(attempt, "gave_up", "rejected")
            return
        attempt.handle = handle
        handle.get_result_async().add_done_callback(
            lambda future: self.on_result(attempt, future.result().status))

    def on_result(self, attempt: Attempt, status: int) -> None:
        if status == SUCCEEDED:
            self.report(attempt, "docked")
        else:
            self.report(attempt, "gave_up", "aborted" if status == ABORTED else f"status{status}")

    def check_timeout(self) -> None:
        attempt = self.attempt
        if attempt is None or attempt.done or time.monotonic() < attempt.deadline:
            return
        if attempt.handle is not None:
            attempt.handle.cancel_goal_async()
        self.report(attempt, "gave_up", "timeout")
