"""The example robot graph as a launch description, and a probe of what the robot does.

``ROBOT_GRAPH`` lists the processes (as ``faultplane.NodeProcess``); the driver is
respawned by the launcher, like launch_ros ``Node(respawn=True)``. ``RobotProbe`` lives in
the test process and watches /cmd_vel and /safety/state.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any

from faultplane import Coordinator, NodeProcess

HERE = Path(__file__).resolve().parent
PY = sys.executable

DRIVER = "/lidar_driver"
NODES = [DRIVER, "/odometry", "/controller", "/safety_watchdog"]


def robot_graph(obstacle: float = 1000.0, respawn_delay: float = 0.5) -> list[NodeProcess]:
    """The four processes of the robot; ``obstacle`` metres to the wall ahead."""
    return [
        NodeProcess([PY, str(HERE / "lidar_driver.py"), "--obstacle", str(obstacle)],
                    name="lidar_driver", nodes=[DRIVER], respawn=True,
                    respawn_delay=respawn_delay),
        NodeProcess([PY, str(HERE / "odometry.py")], name="odometry", nodes=["/odometry"]),
        NodeProcess([PY, str(HERE / "controller.py")], name="controller",
                    nodes=["/controller"]),
        NodeProcess([PY, str(HERE / "safety_watchdog.py")], name="safety_watchdog",
                    nodes=["/safety_watchdog"]),
    ]


class RobotProbe:
    """Records the commanded velocity and the watchdog's verdict, with arrival times."""

    def __init__(self, coordinator: Coordinator) -> None:
        import rclpy
        from geometry_msgs.msg import Twist
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import LaserScan
        from std_msgs.msg import String

        self._context = Context()
        rclpy.init(context=self._context, domain_id=coordinator.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node("robot_probe", context=self._context)
        self._lock = threading.Lock()
        self.velocities: list[tuple[float, float]] = []  # (monotonic time, linear.x)
        self.states: list[tuple[float, str]] = []
        self.scan_times: list[float] = []
        self._node.create_subscription(Twist, "/cmd_vel", self._on_cmd, 50)
        self._node.create_subscription(String, "/safety/state", self._on_state, 50)
        self._node.create_subscription(LaserScan, "/scan", self._on_scan, 50)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._spin, daemon=True, name="robot-probe")
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while self._context.ok():
                self._executor.spin_once(timeout_sec=0.1)
        except ExternalShutdownException:
            pass

    def _on_cmd(self, msg: Any) -> None:
        with self._lock:
            self.velocities.append((time.monotonic(), float(msg.linear.x)))

    def _on_state(self, msg: Any) -> None:
        with self._lock:
            self.states.append((time.monotonic(), str(msg.data)))

    def _on_scan(self, msg: Any) -> None:
        with self._lock:
            self.scan_times.append(time.monotonic())

    def scans_between(self, start: float, end: float) -> int:
        with self._lock:
            return sum(1 for t in self.scan_times if start <= t <= end)

    def velocity_since(self, start: float) -> list[tuple[float, float]]:
        with self._lock:
            return [(t, v) for t, v in self.velocities if t >= start]

    def wait(self, predicate: Any, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.01)
        return bool(predicate())

    def observe(self, seconds: float) -> tuple[float, float]:
        """An observation window: let the robot run ``seconds``; (start, end) times."""
        start = time.monotonic()
        end = start + seconds
        self.wait(lambda: time.monotonic() >= end, seconds + 1.0)
        return start, time.monotonic()

    def wait_moving(self, timeout: float = 30.0) -> bool:
        """Until the robot is commanded forward (the graph is up and driving)."""
        now = time.monotonic()
        return self.wait(lambda: any(v > 0 for _, v in self.velocity_since(now)), timeout)

    def time_to_stop(self, start: float, timeout: float) -> float | None:
        """Seconds from ``start`` until the first zero velocity command, or None."""
        def stopped() -> float | None:
            for t, v in self.velocity_since(start):
                if v == 0.0:
                    return t - start
            return None
        self.wait(lambda: stopped() is not None, timeout)
        return stopped()

    def time_to_move(self, start: float, timeout: float) -> float | None:
        """Seconds from ``start`` until the robot is commanded forward again, or None."""
        def moving() -> float | None:
            for t, v in self.velocity_since(start):
                if v > 0.0:
                    return t - start
            return None
        self.wait(lambda: moving() is not None, timeout)
        return moving()

    def moving_fraction(self, start: float, end: float) -> float:
        with self._lock:
            window = [v for t, v in self.velocities if start <= t <= end]
        return sum(1 for v in window if v > 0) / len(window) if window else 0.0

    def close(self) -> None:
        self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._context.try_shutdown()
        self._thread.join(5)
