"""limit_rate's bucket on simulated clocks: the long-run rate, the spacing, the burst."""

from __future__ import annotations

import itertools

import pytest

from faultplane_agent.interceptors.limit_rate import RateBucket
from faultplane_agent.schedules import ScheduledValue


def _passes(hz: float, source_hz: float, seconds: float) -> list[float]:
    bucket = RateBucket(ScheduledValue({"hz": hz}, "hz"))
    times = (n / source_hz for n in range(int(source_hz * seconds)))
    return [t for t in times if bucket.admits("/talker#0", t)]


@pytest.mark.parametrize("hz, source_hz", [(30, 100), (10, 200), (1000, 5000), (1, 50),
                                           (40, 80)])
def test_the_long_run_rate_is_hz_and_no_two_pass_within_half_a_period(
        hz: float, source_hz: float) -> None:
    passed = _passes(hz, source_hz, 10)
    rate = (len(passed) - 1) / (passed[-1] - passed[0])
    assert rate == pytest.approx(hz, rel=0.005)
    gaps = [b - a for a, b in itertools.pairwise(passed)]
    assert min(gaps) >= 0.5 / hz - 1e-9


def test_a_bucket_capped_at_one_token_would_deliver_25_of_30_hz() -> None:
    """100 Hz limited to 30 Hz: gaps of 30 and 40 ms, not every fourth message."""
    gaps = {round((b - a) * 1000) for a, b in itertools.pairwise(_passes(30, 100, 2))}
    assert gaps == {30, 40}


def test_after_idling_one_message_passes_not_a_burst() -> None:
    bucket = RateBucket(ScheduledValue({"hz": 10}, "hz"))
    assert bucket.admits("s", 0.0)
    assert bucket.admits("s", 5.0)  # long idle: one token, not fifty
    assert not bucket.admits("s", 5.001)
    assert not bucket.admits("s", 5.049)


def test_each_stream_has_its_own_bucket() -> None:
    bucket = RateBucket(ScheduledValue({"hz": 1}, "hz"))
    assert bucket.admits("a", 0.0) and bucket.admits("b", 0.0)
    assert not bucket.admits("a", 0.1)

