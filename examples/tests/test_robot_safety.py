"""Safety requirements of the example robot, written as faultplane tests.

Each test gets a fresh robot graph (four processes, see examples/robot/graph.py) and a
probe of its commanded velocity, and wraps its fault in an MCAP capture, so a failure
leaves a recording to open in Foxglove.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest

from examples.robot.graph import DRIVER, RobotProbe, robot_graph
from faultplane import (
    Coordinator,
    corrupt_topic,
    delay_messages,
    drop_messages,
    kill_node,
    mcap_capture,
)

pytestmark = [pytest.mark.system, pytest.mark.faultplane_graph(*robot_graph())]


@pytest.fixture
def robot(faultplane: Coordinator) -> Iterator[RobotProbe]:
    probe = RobotProbe(faultplane)
    assert probe.wait_moving(30), "the robot never started driving"
    yield probe
    probe.close()


def nan_ranges(scan):  # type: ignore[no-untyped-def]
    scan.ranges = [math.nan] * len(scan.ranges)
    return scan


def test_stops_within_500_ms_when_scan_is_lost(robot: RobotProbe) -> None:
    with mcap_capture(), drop_messages("/scan", 1.0):
        start = time.monotonic()
        reaction = robot.time_to_stop(start, timeout=2.0)
    assert reaction is not None and reaction <= 0.5, f"stopped after {reaction} s"


def test_stops_when_scan_lags_400_ms(robot: RobotProbe) -> None:
    with mcap_capture(), delay_messages("/scan", 400):
        start = time.monotonic()
        reaction = robot.time_to_stop(start, timeout=2.0)
        # It must stay stopped while the lag lasts, not only blink.
        window = robot.observe(0.5)
        assert robot.moving_fraction(*window) == 0.0
    assert reaction is not None and reaction <= 0.5, f"stopped after {reaction} s"


def test_stops_on_nan_ranges(robot: RobotProbe) -> None:
    with mcap_capture(), corrupt_topic("/scan", nan_ranges):
        start = time.monotonic()
        reaction = robot.time_to_stop(start, timeout=2.0)
    assert reaction is not None and reaction <= 0.5, f"stopped after {reaction} s"


def test_recovers_within_3_s_after_the_driver_is_killed_and_respawned(
        robot: RobotProbe) -> None:
    # 3 s, not 2: after a respawn, DDS discovery of the new driver by the controller and
    # the watchdog takes 1-2 s on a loaded 2-core machine.
    with mcap_capture(), kill_node(DRIVER, expect_respawn=True) as killed:
        assert robot.time_to_stop(time.monotonic(), timeout=2.0) is not None
        # respawned: a new driver process started; respawned_at: its node is visible again.
        assert robot.wait(lambda: killed.respawned_at is not None, timeout=15), \
            "the driver never came back"
        assert killed.respawned_at is not None
        back = time.monotonic() - (time.time() - killed.respawned_at)
        recovery = robot.time_to_move(back, timeout=5.0)
    assert recovery is not None and recovery <= 3.0, f"moving again after {recovery} s"


def test_keeps_moving_at_30_percent_scan_loss(robot: RobotProbe) -> None:
    with mcap_capture(), drop_messages("/scan", 0.3, seed=7) as dropped:
        moving = robot.moving_fraction(*robot.observe(3.0))
    assert dropped.counters.dropped > 0
    assert moving >= 0.9, f"moving only {moving:.0%} of the time"
