"""Schedules (ramp, steps): their values over time, their validation on both sides."""

from __future__ import annotations

import time
from typing import Any

import pytest

from faultplane import ramp, steps
from faultplane_agent import rules, schedules
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.schedules import SCHEDULE_ORIGIN, ScheduledValue


def test_a_ramp_goes_linearly_then_holds_its_end() -> None:
    r = ramp(10, 30, 2.0)
    assert [r.at(t) for t in (-1, 0, 1, 2, 5)] == [10, 10, 20, 30, 30]


def test_steps_hold_each_value_from_its_time_and_the_first_before() -> None:
    s = steps([(0.5, 1), (1.0, 2), (3, 0)])
    assert [s.at(t) for t in (0, 0.5, 0.99, 1.0, 2.9, 3, 100)] == [1, 1, 1, 2, 2, 0, 0]


def test_a_schedule_travels_and_comes_back_the_same() -> None:
    for schedule in (ramp(0.1, 0.9, 3), steps([(0, 5), (1, 50)])):
        assert schedules.from_wire(schedule.to_wire()) == schedule


@pytest.mark.parametrize("make, error, message", [
    (lambda: steps([(0, 1), (1, 2), (1, 3)]), ValueError, "step times must increase"),
    (lambda: steps([(2, 1), (1, 2)]), ValueError, "step times must increase"),
    (lambda: steps([(0, float("nan"))]), ValueError, "finite"),
    (lambda: steps([]), ValueError, "empty"),
    (lambda: steps("01"), TypeError, "list of"),
    (lambda: steps([(0, "1")]), TypeError, "number"),
    (lambda: ramp(0, 1, -1), ValueError, "over_s"),
    (lambda: ramp(0, float("inf"), 1), ValueError, "finite"),
    (lambda: ramp(None, 1, 1), TypeError, "number"),
])
def test_bad_schedules_are_refused_at_construction(make: Any, error: type[Exception],
                                                   message: str) -> None:
    with pytest.raises(error, match=message):
        make()


@pytest.mark.parametrize("kind, params, message", [
    ("drop", {"rate": {"schedule": "ramp", "start": 0, "end": 2, "over_s": 1}, "seed": 1},
     "rate must be within"),
    ("delay", {"ms": {"schedule": "steps", "points": [[0, 5], [0, 6]]}}, "increase"),
    ("limit_rate", {"hz": {"schedule": "steps", "points": [[0, 5], [1, 0]]}}, "hz must be"),
    ("limit_rate", {"hz": {"schedule": "wave"}}, "unknown schedule"),
    ("limit_bandwidth", {"bytes_per_s": {"schedule": "ramp", "start": 1}}, "number"),
])
def test_an_agent_refuses_a_forged_schedule(kind: str, params: dict[str, Any],
                                            message: str) -> None:
    """What got past (or around) a coordinator is refused on install, as a ValueError."""
    with pytest.raises(ValueError, match=message):
        rules.validate(FaultSpec("f", kind, "/t", params))


def test_a_scheduled_value_holds_its_start_until_the_origin_is_known() -> None:
    params: dict[str, Any] = {"hz": ramp(10, 110, 10).to_wire()}
    value = ScheduledValue(params, "hz")
    assert value.now() == 10
    params[SCHEDULE_ORIGIN] = time.time() - 5  # the coordinator's start arrived
    assert 59 <= value.now() <= 61
    assert ScheduledValue({"hz": 3}, "hz").now() == 3
