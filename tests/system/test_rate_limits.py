"""limit_rate, limit_bandwidth and schedules (ramp, steps) across real multi-process graphs.

Rates are measured on the talker's own publish stamps (``--stamp``) of the messages the
listeners received, bandwidth on the listeners' receive times; every count is exact
(counters against what an unmodified listener recorded).
"""

from __future__ import annotations

import itertools
import json
import statistics
import time
from pathlib import Path

import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from faultplane import Coordinator, delay_messages, limit_bandwidth, limit_rate, ramp, steps
from tests.helpers import PYTHON, multithreaded_talker_graph, node_script, received, wait_until
from tests.system.test_topic_faults import Graph

pytestmark = pytest.mark.system


def stamps_s(lines: list[str]) -> list[float]:
    """The publish stamps (s) of listener data fields ``[P:]n:publish_ns``."""
    return [int(d.rsplit(":", 1)[1]) / 1e9 for d in lines]


def receive_times_s(out: Path) -> list[float]:
    return [int(line.rsplit(" ", 1)[1]) / 1e9 for line in out.read_text().splitlines()
            if line.strip()]


def test_limit_rate_passes_hz_evenly_and_counts_every_drop(faultplane: Coordinator,
                                                           tmp_path: Path) -> None:
    count, hz = 1200, 40.0
    graph = Graph(faultplane, tmp_path, rate=400, count=count, stamp=True)
    with limit_rate("/chatter", hz) as handle:
        assert handle.in_force == {"hz": hz}
        graph.run()
        counters = handle.read_counters()
        assert counters.seen == count
        delivered = count - counters.dropped
        first, second = graph.settle(expected=delivered)
    assert first == second, "two subscribers in two processes saw different streams"
    assert len(first) == delivered == count - handle.counters.dropped
    stamps = stamps_s(first)
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    # At most hz (the stamps are taken just before publish: 2 % for that slack); at least
    # 85 % of it on a loaded machine (a talker stalled longer than half a period loses).
    assert 0.85 * hz <= rate <= 1.02 * hz, f"delivered {rate:.2f} Hz under a {hz} Hz limit"
    # Evenly: never two messages within half a period (less the stamp-to-publish slack).
    assert min(gaps) >= 0.5 / hz - 0.005, f"two messages {min(gaps) * 1000:.1f} ms apart"


def test_limit_rate_at_a_subscriber_placement_limits_each_subscription(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count, hz = 600, 25.0
    graph = Graph(faultplane, tmp_path, rate=300, count=count, stamp=True,
                  talker_agent=False)
    with limit_rate("/chatter", hz) as handle:
        assert handle.placement == "subscriber"
        graph.run()
        # Counted at the subscriptions: the talker being done is not their last take.
        wait_until(lambda: handle.read_counters().seen >= 2 * count, 30,
                   f"each subscription to see all {count} messages")
        counters = handle.read_counters()
        assert counters.seen == 2 * count, "each subscription sees every message"
        graph.settle(expected=1)
    outs = graph.settle()
    assert sum(len(o) for o in outs) == 2 * count - handle.counters.dropped
    for got, out in zip(outs, graph.outs, strict=True):
        stamps = stamps_s(got)
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        assert rate <= 1.05 * hz, f"a subscription got {rate:.2f} Hz"
        # At least 85 % of hz while the subscription ran: the bucket decides as messages
        # arrive, so a stall of the listener's process (S s) loses S * hz passes. Each gap
        # between receives counts at most two periods: a stall costs one period at most,
        # a limiter passing at half the rate still fails.
        gaps = [min(b - a, 2 / hz) for a, b in itertools.pairwise(receive_times_s(out))]
        running_rate = len(gaps) / sum(gaps)
        assert running_rate >= 0.85 * hz, \
            f"a subscription got {running_rate:.2f} Hz between its stalls"


def test_limit_bandwidth_paces_bytes_queues_in_order_and_counts_overflow_exactly(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count, queue = 500, 32
    prefix = "x" * 200  # ~220-byte messages
    size = len(serialize_message(String(data=f"{prefix}:100:{time.time_ns()}")))
    bytes_per_s = 100.0 * size  # ~100 messages/s of a 400 Hz talker
    graph = Graph(faultplane, tmp_path, listeners=1, rate=400, count=count, stamp=True,
                  prefix=prefix)
    with limit_bandwidth("/chatter", bytes_per_s, queue=queue) as handle:
        graph.run()
        counters = handle.read_counters()
        assert counters.seen == count
        assert counters.overflowed > 0, "a 4x overload never filled the queue"
        # Let the queue empty while the limit is on: the pace is then measured whole.
        (got,) = graph.settle(expected=count - counters.overflowed)
        final_before_exit = handle.read_counters()
    assert handle.counters.drained == 0
    assert handle.counters.overflowed == final_before_exit.overflowed == count - len(got)
    numbers = [int(d.split(":")[1]) for d in got]
    assert numbers == sorted(numbers), "the bandwidth queue reordered messages"
    assert handle.counters.delayed >= queue
    times = receive_times_s(graph.outs[0])
    sizes = [len(serialize_message(String(data=d))) for d in got]
    # The slope of the bytes delivered against their receive times (least squares): a
    # stall of the listener at either end (this machine has them) no longer moves it.
    sent = list(itertools.accumulate(sizes))
    measured = statistics.linear_regression(times, sent).slope
    assert abs(measured - bytes_per_s) <= 0.05 * bytes_per_s, \
        f"{measured:.0f} B/s delivered under a {bytes_per_s:.0f} B/s limit"


def test_a_steps_schedule_changes_the_delivered_rate_and_the_reported_value(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count, switch_s = 1500, 2.0
    graph = Graph(faultplane, tmp_path, listeners=1, rate=400, count=count, stamp=True)
    with limit_rate("/chatter", steps([(0, 20), (switch_s, 100)])) as handle:
        assert handle.installed_at is not None
        origin = handle.installed_at
        assert handle.in_force["hz"] == 20
        graph.run()
        wait_until(lambda: time.time() >= origin + switch_s + 0.1, 10, "the switch")
        assert handle.in_force["hz"] == 100
        counters = handle.read_counters()
        (got,) = graph.settle(expected=count - counters.dropped)
    t = [s - origin for s in stamps_s(got)]

    def rate_within(low: float, high: float) -> float:
        return len([x for x in t if low <= x < high]) / (high - low)

    published_until = t[-1]
    assert published_until > switch_s + 1.0, "the talker stopped before the second step"
    before = rate_within(0.5, switch_s - 0.1)
    after = rate_within(switch_s + 0.1, min(published_until, switch_s + 1.5))
    assert 0.8 * 20 <= before <= 1.1 * 20, f"{before:.1f} Hz before the step to 100"
    assert 0.8 * 100 <= after <= 1.1 * 100, f"{after:.1f} Hz after the step to 100"


def test_a_bandwidth_limit_then_a_delay_compose_in_chain_order(faultplane: Coordinator,
                                                               tmp_path: Path) -> None:
    """limit_bandwidth (25) releases what it queued through the delay (30) after it."""
    count = 200
    size = len(serialize_message(String(data=f"{count}:{time.time_ns()}")))
    bytes_per_s = 100.0 * size
    graph = Graph(faultplane, tmp_path, listeners=1, rate=200, count=count, stamp=True)
    with limit_bandwidth("/chatter", bytes_per_s, queue=1024) as limit, \
            delay_messages("/chatter", 150) as delay:
        graph.run()
        graph.settle(expected=count)
    assert limit.counters.overflowed == 0 and limit.counters.seen == count
    assert delay.counters.delayed == count, "a message queued by the limit skipped the delay"
    lines = graph.outs[0].read_text().splitlines()
    numbers = [int(line.split(":")[0]) for line in lines]
    assert numbers == list(range(1, count + 1)), "lost or reordered"
    published = stamps_s([line.split(" ")[0] for line in lines])
    arrived = receive_times_s(graph.outs[0])
    latencies = [a - p for a, p in zip(arrived, published, strict=True)]
    assert min(latencies) >= 0.14, f"a message came after {min(latencies) * 1000:.0f} ms"
    # Queued at 200 Hz, sent at ~100 Hz: the last waited ~1 s in the queue, then 150 ms.
    assert latencies[-1] >= 0.8 + 0.14, f"the last came after {latencies[-1]:.2f} s"


def test_a_ramped_delay_grows_as_scheduled(faultplane: Coordinator, tmp_path: Path) -> None:
    count = 300
    graph = Graph(faultplane, tmp_path, listeners=1, rate=100, count=count, stamp=True)
    with delay_messages("/chatter", ramp(0, 300, 2.0)) as handle:
        assert handle.installed_at is not None
        origin = handle.installed_at
        graph.run()
        graph.settle(expected=count)
        assert handle.in_force["ms"] == 300
    lines = graph.outs[0].read_text().splitlines()
    published = stamps_s([line.split(" ")[0] for line in lines])
    arrived = receive_times_s(graph.outs[0])
    by_time = [(p - origin, (a - p) * 1000) for a, p in zip(arrived, published, strict=True)]
    early = [ms for t, ms in by_time if 0.1 <= t <= 0.4]
    late = [ms for t, ms in by_time if t >= 2.2]
    assert early and late, "the talker did not publish across the ramp"
    # 150 ms per second of ramp: under 60 ms early on (+ delivery), ~300 ms after it.
    assert max(early) < 60 + 40, f"early messages held {max(early):.0f} ms"
    assert min(late) >= 290 and max(late) <= 300 + 60, \
        f"after the ramp: {min(late):.0f}..{max(late):.0f} ms"


def test_a_process_that_joins_during_a_schedule_counts_from_the_same_instant(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Its agent learns the origin with the fault set: not the schedule's first value."""
    out, start, done = tmp_path / "late.txt", tmp_path / "late.go", tmp_path / "late.done"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic",
                      "/late", "--name", "late_listener"])
    faultplane.wait_for(["/late_listener"], 60)
    wait_until(lambda: faultplane.graph.subscriptions("/late"), 30, "the /late subscription")
    switch_s = 1.0
    with limit_rate("/late", steps([(0, 1000), (switch_s, 5)])) as handle:
        assert handle.installed_at is not None
        origin = handle.installed_at
        faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "/late", "--name",
                          "late_talker", "--rate", "100", "--count", "300", "--stamp",
                          "--start-file", str(start), "--done-file", str(done),
                          "--wait-subscribers", "1"])
        faultplane.wait_for(["/late_talker"], 60)

        def placed_at_the_new_publisher() -> bool:
            # Seen on the graph before its agent announced it, the publisher may have had
            # the fault moved to the subscribers and back: wait for the last move's end.
            announced = any(p["topic"] == "/late" for a in faultplane.agents()
                            for p in a.publishers)
            moves = [e for e in handle.events if e.get("event") == "fault_moved"]
            return announced and (not moves or moves[-1].get("placement") == "publisher")
        wait_until(placed_at_the_new_publisher, 30, "the fault at the late publisher")
        wait_until(lambda: time.time() >= origin + switch_s + 0.2, 30, "the switch to 5 Hz")
        assert handle.in_force["hz"] == 5
        start.touch()
        wait_until(done.exists, 60, "the late talker's 300 messages")
        counters = handle.read_counters()
        assert counters.seen == 300
        wait_until(lambda: len(received(out)) >= 300 - counters.dropped, 30,
                   "what the limit passed")
    stamps = stamps_s(received(out))
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 0.8 * 5 <= rate <= 1.05 * 5, f"the late publisher got {rate:.1f} Hz (1000 Hz: " \
        f"it did not learn the schedule's origin)"


def test_limits_on_a_multithreaded_publisher_count_exactly_and_keep_each_source_in_order(
        faultplane: Coordinator, tmp_path: Path) -> None:
    out, go, stop, done = multithreaded_talker_graph(faultplane, tmp_path, rate=100)
    size = len(serialize_message(String(data="t0:100")))
    with limit_rate("/mt", 200) as rate, \
            limit_bandwidth("/mt", 100.0 * size, queue=16) as bandwidth:
        go.touch()
        wait_until(lambda: len(received(out)) >= 150, 30, "150 messages through both limits")
        stop.touch()
        report = json.loads(wait_until(lambda: done.exists() and done.read_text(), 30,
                                       "the multi-threaded talker's report"))
        published = sum(report["published"].values())
        bandwidth_now = bandwidth.read_counters()
        expected = bandwidth_now.seen - bandwidth_now.overflowed
        wait_until(lambda: len(received(out)) >= expected, 30, "the queue to empty")
    assert report["errors"] == []
    assert rate.counters.seen == published
    assert bandwidth.counters.seen == rate.counters.seen - rate.counters.dropped
    assert bandwidth.counters.overflowed > 0 and rate.counters.dropped > 0
    got = received(out)
    assert len(got) == bandwidth.counters.seen - bandwidth.counters.overflowed
    by_source: dict[str, list[int]] = {}
    for data in got:
        source, n = data.split(":")
        by_source.setdefault(source, []).append(int(n))
    assert all(ns == sorted(ns) for ns in by_source.values()), "a source was reordered"


def test_limit_bandwidth_at_a_subscriber_placement_is_a_link_per_subscription(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count, queue = 300, 8
    size = len(serialize_message(String(data=f"{count}:{time.time_ns()}")))
    graph = Graph(faultplane, tmp_path, rate=300, count=count, stamp=True,
                  talker_agent=False)
    with limit_bandwidth("/chatter", 60.0 * size, queue=queue) as handle:
        assert handle.placement == "subscriber"
        graph.run()
        # Counted at the subscriptions: the talker being done is not their last take.
        wait_until(lambda: handle.read_counters().seen >= 2 * count, 30,
                   f"each subscription to see all {count} messages")
        counters = handle.read_counters()
        assert counters.seen == 2 * count, "each subscription sees every message"
        wait_until(lambda: sum(len(received(o)) for o in graph.outs)
                   >= 2 * count - handle.read_counters().overflowed, 30,
                   "the subscriptions' queues to empty")
    outs = graph.settle()
    assert sum(len(o) for o in outs) == 2 * count - handle.counters.overflowed
    for out, got in zip(graph.outs, outs, strict=True):
        numbers = [int(d.split(":")[0]) for d in got]
        assert numbers == sorted(numbers), "a subscription's queue reordered messages"
        times = receive_times_s(out)
        sizes = [len(serialize_message(String(data=d))) for d in got]
        measured = sum(sizes[:-1]) / (times[-1] - times[0])
        # Released in the node's executor (a guard condition): its latency is the slack.
        assert 0.85 * 60 * size <= measured <= 1.1 * 60 * size, \
            f"{measured:.0f} B/s through a {60 * size} B/s link"
