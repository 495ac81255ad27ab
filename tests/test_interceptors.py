"""Pure logic of the interceptors: drop decisions and the delay line."""

from __future__ import annotations

import math
import threading
import time

from faultplane_agent.interceptors.delay import MAX_IN_FLIGHT, DelayLine
from faultplane_agent.interceptors.drop import DropDecider


def test_drop_decisions_are_a_pure_function_of_seed_identity_and_sequence() -> None:
    a = DropDecider(0.5, seed=7, topic="/scan")
    b = DropDecider(0.5, seed=7, topic="/scan")
    pattern = [a.drops_published("/lidar#0", s) for s in range(1, 2001)]
    # Evaluated in another order, by another instance: the same pattern.
    assert [b.drops_published("/lidar#0", s) for s in reversed(range(1, 2001))][::-1] == pattern
    other = [DropDecider(0.5, seed=8, topic="/scan").drops_published("/lidar#0", s)
             for s in range(1, 2001)]
    assert other != pattern


def test_drop_rate_is_within_a_binomial_bound() -> None:
    n = 20_000
    for rate in (0.0, 0.1, 0.5, 0.9, 1.0):
        d = DropDecider(rate, seed=1, topic="/t")
        dropped = sum(d.drops_published("/n#0", s) for s in range(1, n + 1))
        bound = 5 * math.sqrt(n * rate * (1 - rate)) + 1
        assert abs(dropped - rate * n) <= bound, (rate, dropped)


def test_nested_salts_are_independent() -> None:
    n = 20_000
    a, b = DropDecider(0.5, 3, "/t", salt=0), DropDecider(0.5, 3, "/t", salt=1)
    survive = sum(not a.drops_published("/n#0", s) and not b.drops_published("/n#0", s)
                  for s in range(1, n + 1))
    assert abs(survive - 0.25 * n) <= 5 * math.sqrt(n * 0.25 * 0.75)


def test_subscriber_side_decisions_agree_between_instances() -> None:
    a, b = DropDecider(0.3, 5, "/t"), DropDecider(0.3, 5, "/t")
    keys = [(1_700_000_000_000_000_000 + i * 1000, i) for i in range(1, 1000)]
    assert [a.drops_received(*k) for k in keys] == [b.drops_received(*k) for k in keys]


def test_delay_line_keeps_fifo_order_with_jitter_and_releases_on_flush() -> None:
    line = DelayLine("/t")
    released: list[int] = []
    done = threading.Event()

    def make(i: int):  # type: ignore[no-untyped-def]
        def release() -> None:
            released.append(i)
            if i == 199:
                done.set()
        return release

    for i in range(200):
        assert line.hold(20, 30, make(i))
    assert done.wait(5), f"only {len(released)} of 200 released"
    assert released == list(range(200))
    for i in range(10):
        line.hold(10_000, 0, make(1000 + i))
    assert line.flush() == 10
    assert released[-10:] == list(range(1000, 1010))


def test_delay_line_overflow_is_counted() -> None:
    overflows: list[int] = []
    line = DelayLine("/t", on_overflow=lambda: overflows.append(1))
    accepted = sum(line.hold(60_000, 0, lambda: None) for _ in range(MAX_IN_FLIGHT + 5))
    assert accepted == MAX_IN_FLIGHT and len(overflows) == 5
    line.flush()


def test_delay_is_not_early() -> None:
    line = DelayLine("/t")
    times: list[float] = []
    start = time.monotonic()
    ev = threading.Event()
    line.hold(50, 0, lambda: (times.append(time.monotonic()), ev.set()))
    assert ev.wait(5)
    assert times[0] - start >= 0.050
