"""Clock requirements of the example robot, written as faultplane tests.

The odometry and the lidar driver stamp what they publish with their ROS clock; the
safety watchdog compares a scan's stamp with wall time. A clock jump in one process is
what an NTP step or a simulator reset does to a real robot.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from examples.robot.graph import DRIVER, RobotProbe, robot_graph
from faultplane import Coordinator, jump_clock, mcap_capture

pytestmark = [pytest.mark.system, pytest.mark.faultplane_graph(*robot_graph())]


class OdomProbe:
    """Records /odom in the test process: (arrival monotonic time, stamp s, pose x)."""

    def __init__(self, coordinator: Coordinator) -> None:
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self._context = Context()
        rclpy.init(context=self._context, domain_id=coordinator.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node("odom_probe", context=self._context)
        self._lock = threading.Lock()
        self.poses: list[tuple[float, float, float]] = []
        self._node.create_subscription(Odometry, "/odom", self._on_odom, 100)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def _on_odom(self, msg: Any) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        with self._lock:
            self.poses.append((time.monotonic(), stamp, msg.pose.pose.position.x))

    def since(self, start: float) -> list[tuple[float, float, float]]:
        with self._lock:
            return [p for p in self.poses if p[0] >= start]

    def close(self) -> None:
        self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._context.try_shutdown()
        self._thread.join(5)


@pytest.fixture
def robot(faultplane: Coordinator) -> Iterator[RobotProbe]:
    probe = RobotProbe(faultplane)
    assert probe.wait_moving(30), "the robot never started driving"
    yield probe
    probe.close()


def test_keeps_a_monotonic_pose_under_a_2_s_clock_jump(faultplane: Coordinator,
                                                       robot: RobotProbe) -> None:
    odom = OdomProbe(faultplane)
    try:
        start = time.monotonic()
        assert robot.wait(lambda: len(odom.since(start)) >= 10, 10), "no /odom"
        with mcap_capture(), jump_clock("/odometry", -2.0):
            window = robot.observe(1.0)
        after = time.monotonic()
        assert robot.wait(lambda: len(odom.since(after)) >= 10, 10), "no /odom after"
        poses = odom.since(start)
    finally:
        odom.close()
    xs = [x for _, _, x in poses]
    assert all(b >= a for a, b in itertools.pairwise(xs)), "the pose went backwards"
    steps = [b[1] - a[1] for a, b in itertools.pairwise(poses)]
    # The fault acted: the stamps stepped back 2 s once (less the 20 ms between two
    # messages, or more under load), and forward again once, at exit.
    assert sum(1 for s in steps if s < -1.5) == 1 and sum(1 for s in steps if s > 1.5) == 1
    assert robot.moving_fraction(*window) >= 0.9, "the robot did not keep driving"


def test_stops_within_500_ms_when_the_lidar_clock_falls_2_s_behind(
        robot: RobotProbe) -> None:
    # Scans stamped 2 s in the past are stale to the watchdog, whatever their arrival.
    with mcap_capture(), jump_clock(DRIVER, -2.0):
        reaction = robot.time_to_stop(time.monotonic(), timeout=2.0)
        window = robot.observe(0.5)
        assert robot.moving_fraction(*window) == 0.0, "it did not stay stopped"
    assert reaction is not None and reaction <= 0.5, f"stopped after {reaction} s"
    assert robot.time_to_move(time.monotonic(), timeout=3.0) is not None, \
        "it did not drive again once the clock was back"
