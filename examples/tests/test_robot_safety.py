"""Safety requirements of the example robot, written as faultplane tests.

Each test gets a fresh robot graph (four processes, see examples/robot/graph.py) and a
watch of its commanded velocity (``faultplane.watch("/cmd_vel")``), judges it with
``faultplane.reaction`` / ``recovery`` (recorded on the capture's timeline, passed or
not), and wraps its fault in an MCAP capture, so a failure leaves a recording to open in
Foxglove.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from examples.robot.graph import (
    DRIVER,
    RECOVERY_AFTER_RESPAWN_S,
    moving,
    moving_fraction,
    observe,
    robot_graph,
    stopped,
)
from faultplane import (
    Coordinator,
    TopicWatch,
    corrupt_topic,
    delay_messages,
    drop_messages,
    kill_node,
    mcap_capture,
    reaction,
    recovery,
    watch,
)

pytestmark = [pytest.mark.system, pytest.mark.faultplane_graph(*robot_graph())]


@pytest.fixture
def cmd_vel(faultplane: Coordinator) -> Iterator[TopicWatch]:
    with watch("/cmd_vel") as commands:
        try:
            commands.first(moving, timeout=30)
        except TimeoutError as exc:
            pytest.fail(f"the robot never started driving: {exc}")
        yield commands


def nan_ranges(scan):  # type: ignore[no-untyped-def]
    scan.ranges = [math.nan] * len(scan.ranges)
    return scan


def test_stops_within_500_ms_when_scan_is_lost(cmd_vel: TopicWatch) -> None:
    with mcap_capture(), drop_messages("/scan", 1.0) as lost:
        reaction(cmd_vel, stopped, to=lost, within=0.5)


def test_stops_when_scan_lags_400_ms(cmd_vel: TopicWatch) -> None:
    with mcap_capture(), delay_messages("/scan", 400) as lagging:
        reaction(cmd_vel, stopped, to=lagging, within=0.5)
        # It must stay stopped while the lag lasts, not only blink.
        window = observe(cmd_vel, 0.5)
        assert moving_fraction(cmd_vel, *window) == 0.0


def test_stops_on_nan_ranges(cmd_vel: TopicWatch) -> None:
    with mcap_capture(), corrupt_topic("/scan", nan_ranges) as corrupted:
        reaction(cmd_vel, stopped, to=corrupted, within=0.5)


def test_recovers_within_5_s_after_the_driver_is_killed_and_respawned(
        cmd_vel: TopicWatch) -> None:
    # The block's exit waits for the respawned driver to be visible again: recovery
    # counts from there (the bound's reason: RECOVERY_AFTER_RESPAWN_S).
    with mcap_capture(), kill_node(DRIVER, expect_respawn=True) as killed:
        reaction(cmd_vel, stopped, to=killed, within=2.0)
    assert killed.respawned, "the driver never came back"
    recovery(cmd_vel, moving, after=killed, within=RECOVERY_AFTER_RESPAWN_S)


def test_keeps_moving_at_30_percent_scan_loss(cmd_vel: TopicWatch) -> None:
    with mcap_capture(), drop_messages("/scan", 0.3, seed=7) as dropped:
        observe(cmd_vel, 3.0)
    assert dropped.entered_at is not None and dropped.left_at is not None
    moving_share = moving_fraction(cmd_vel, dropped.entered_at, dropped.left_at)
    assert dropped.counters.dropped > 0
    assert moving_share >= 0.9, f"moving only {moving_share:.0%} of the time"
