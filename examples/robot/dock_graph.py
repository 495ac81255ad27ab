"""The docking station beside the robot graph, and a probe of the controller's docking.

``dock_server_process()`` is the station's process (the /dock action server, see
dock_server.py); the controller of ``robot_graph()`` is its client (docking.py).
``DockProbe`` lives in the test process: it asks the controller to dock (/dock/request)
and records what the controller reports (/dock/state).
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

from examples.robot.graph import HERE, PY
from faultplane import Coordinator, NodeProcess

DOCK_SERVER = "/dock_server"


def dock_server_process() -> NodeProcess:
    return NodeProcess([PY, str(HERE / "dock_server.py")], name="dock_server",
                       nodes=[DOCK_SERVER])


class DockProbe:
    """Requests docking attempts and records the controller's /dock/state reports."""

    def __init__(self, coordinator: Coordinator) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import String

        self._string = String
        self._context = Context()
        rclpy.init(context=self._context, domain_id=coordinator.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node("dock_probe", context=self._context)
        self._lock = threading.Lock()
        self.reports: list[tuple[float, str]] = []  # (monotonic time, /dock/state)
        self._numbers = itertools.count(1)
        self._requests = self._node.create_publisher(String, "/dock/request", 10)
        self._node.create_subscription(String, "/dock/state", self._on_state, 10)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._spin, daemon=True, name="dock-probe")
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while self._context.ok():
                self._executor.spin_once(timeout_sec=0.1)
        except ExternalShutdownException:
            pass

    def _on_state(self, msg: Any) -> None:
        with self._lock:
            self.reports.append((time.monotonic(), str(msg.data)))

    def wait_connected(self, timeout: float = 30.0) -> bool:
        """Until the controller subscribes to the requests and publishes its reports."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._requests.get_subscription_count() and \
                    self._node.count_publishers("/dock/state"):
                return True
            time.sleep(0.05)
        return False

    def dock(self, timeout: float) -> tuple[str, float] | None:
        """Ask for one docking attempt; its outcome (``docked``, ``gave_up <why>``) and the
        seconds from the request to it, or None if the controller said nothing in time."""
        n = next(self._numbers)
        asked = time.monotonic()
        self._requests.publish(self._string(data=str(n)))
        deadline = asked + timeout
        while time.monotonic() < deadline:
            with self._lock:
                for at, report in self.reports:
                    state, number, *why = report.split(" ")
                    if int(number) == n and state != "docking":
                        return " ".join([state, *why]), at - asked
            time.sleep(0.01)
        return None

    def wait_docking(self, timeout: float = 30.0) -> bool:
        """Until an attempt docks (the controller's action client has found the station)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            outcome = self.dock(timeout=max(0.1, deadline - time.monotonic()))
            if outcome is not None and outcome[0] == "docked":
                return True
            time.sleep(0.2)  # "gave_up no_server": discovery is still under way
        return False

    def close(self) -> None:
        self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._context.try_shutdown()
        self._thread.join(5)
