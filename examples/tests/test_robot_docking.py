"""Docking requirements of the example robot, written as faultplane tests.

The robot graph (examples/robot/graph.py) plus its docking station (the /dock action
server, examples/robot/dock_server.py); the controller is the action's client
(examples/robot/docking.py), asked to dock by a probe in the test process.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from examples.robot.dock_graph import DockProbe, dock_server_process
from examples.robot.docking import TIMEOUT_S
from examples.robot.graph import robot_graph
from faultplane import Coordinator, abort_goals, delay_results, mcap_capture, reject_goals

pytestmark = [pytest.mark.system,
              pytest.mark.faultplane_graph(*robot_graph(), dock_server_process())]

GIVE_UP_BOUND_S = 5.0


@pytest.fixture
def dock(faultplane: Coordinator) -> Iterator[DockProbe]:
    probe = DockProbe(faultplane)
    assert probe.wait_connected(30), "the controller never connected to the dock probe"
    assert probe.wait_docking(30), f"no docking at start: {probe.reports[-3:]}"
    yield probe
    probe.close()


def test_gives_up_docking_within_5_s_when_the_dock_action_never_answers(
        dock: DockProbe) -> None:
    assert TIMEOUT_S < GIVE_UP_BOUND_S
    with mcap_capture(), delay_results("/dock", 30_000) as silent:
        outcome = dock.dock(timeout=GIVE_UP_BOUND_S + 2.0)
    assert outcome is not None, "the controller never gave up"
    assert outcome[0] == "gave_up timeout" and outcome[1] <= GIVE_UP_BOUND_S, outcome
    assert silent.counters.total["delayed"] == 1
    assert dock.dock(timeout=10) is not None  # docks again once the dock answers


def test_reports_a_rejected_dock_at_once(dock: DockProbe) -> None:
    with mcap_capture(), reject_goals("/dock", 1.0):
        outcome = dock.dock(timeout=GIVE_UP_BOUND_S)
    assert outcome is not None and outcome[0] == "gave_up rejected" and outcome[1] < 1.0, \
        outcome


def test_reports_an_aborted_dock(dock: DockProbe) -> None:
    with mcap_capture(), abort_goals("/dock", after_ms=200):
        outcome = dock.dock(timeout=GIVE_UP_BOUND_S)
    assert outcome is not None and outcome[0] == "gave_up aborted", outcome
