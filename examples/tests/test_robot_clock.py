"""Clock requirements of the example robot, written as faultplane tests.

The odometry and the lidar driver stamp what they publish with their ROS clock; the
safety watchdog compares a scan's stamp with wall time. A clock jump in one process is
what an NTP step or a simulator reset does to a real robot. The test watches /cmd_vel and
/odom (``faultplane.watch``: a sample's ``source_time`` is the message's header stamp).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest

from examples.robot.graph import DRIVER, moving, moving_fraction, observe, robot_graph, stopped
from faultplane import Coordinator, TopicWatch, jump_clock, mcap_capture, reaction, recovery, watch

pytestmark = [pytest.mark.system, pytest.mark.faultplane_graph(*robot_graph())]


@pytest.fixture
def cmd_vel(faultplane: Coordinator) -> Iterator[TopicWatch]:
    with watch("/cmd_vel") as commands:
        try:
            commands.first(moving, timeout=30)
        except TimeoutError as exc:
            pytest.fail(f"the robot never started driving: {exc}")
        yield commands


def test_keeps_a_monotonic_pose_under_a_2_s_clock_jump(cmd_vel: TopicWatch) -> None:
    with watch("/odom") as odom:
        start = odom.first(timeout=10).time
        with mcap_capture(), jump_clock("/odometry", -2.0) as jumped:
            window = observe(cmd_vel, 1.0)
        odom.first(after=jumped.left_at + 0.5, timeout=10)  # half a second after the exit
        poses = odom.samples(start)
    xs = [s.message.pose.pose.position.x for s in poses]
    assert all(b >= a for a, b in itertools.pairwise(xs)), "the pose went backwards"
    steps = [b.source_time - a.source_time for a, b in itertools.pairwise(poses)]
    # The fault acted: the stamps stepped back 2 s once (less the 20 ms between two
    # messages, or more under load), and forward again once, at exit.
    assert sum(1 for s in steps if s < -1.5) == 1 and sum(1 for s in steps if s > 1.5) == 1
    assert moving_fraction(cmd_vel, *window) >= 0.9, "the robot did not keep driving"


def test_stops_within_500_ms_when_the_lidar_clock_falls_2_s_behind(
        cmd_vel: TopicWatch) -> None:
    # Scans stamped 2 s in the past are stale to the watchdog, whatever their arrival.
    with mcap_capture(), jump_clock(DRIVER, -2.0) as behind:
        reaction(cmd_vel, stopped, to=behind, within=0.5)
        window = observe(cmd_vel, 0.5)
        assert moving_fraction(cmd_vel, *window) == 0.0, "it did not stay stopped"
    recovery(cmd_vel, moving, after=behind, within=3.0)
