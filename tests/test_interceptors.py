"""Pure logic of the interceptors: drop decisions and the delay line."""

from __future__ import annotations

import hashlib
import math
import random
import threading
import time
import weakref

from faultplane_agent.interceptors.delay import MAX_IN_FLIGHT, DelayLine
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.seeded import BurstChoice, SeededChoice, choice_for


def test_drop_decisions_are_a_pure_function_of_seed_identity_and_sequence() -> None:
    a = SeededChoice(0.5, seed=7, topic="/scan")
    b = SeededChoice(0.5, seed=7, topic="/scan")
    pattern = [a.chooses_published("/lidar#0", s) for s in range(1, 2001)]
    # Evaluated in another order, by another instance: the same pattern.
    assert [b.chooses_published("/lidar#0", s) for s in reversed(range(1, 2001))][::-1] == pattern
    other = [SeededChoice(0.5, seed=8, topic="/scan").chooses_published("/lidar#0", s)
             for s in range(1, 2001)]
    assert other != pattern


def test_drop_rate_is_within_a_binomial_bound() -> None:
    n = 20_000
    for rate in (0.0, 0.1, 0.5, 0.9, 1.0):
        d = SeededChoice(rate, seed=1, topic="/t")
        dropped = sum(d.chooses_published("/n#0", s) for s in range(1, n + 1))
        bound = 5 * math.sqrt(n * rate * (1 - rate)) + 1
        assert abs(dropped - rate * n) <= bound, (rate, dropped)


def test_nested_salts_are_independent() -> None:
    n = 20_000
    a, b = SeededChoice(0.5, 3, "/t", salt=0), SeededChoice(0.5, 3, "/t", salt=1)
    survive = sum(not a.chooses_published("/n#0", s) and not b.chooses_published("/n#0", s)
                  for s in range(1, n + 1))
    assert abs(survive - 0.25 * n) <= 5 * math.sqrt(n * 0.25 * 0.75)


def test_subscriber_side_decisions_agree_between_instances() -> None:
    a, b = SeededChoice(0.3, 5, "/t"), SeededChoice(0.3, 5, "/t")
    keys = [(1_700_000_000_000_000_000 + i * 1000, i) for i in range(1, 1000)]
    assert [a.chooses_received(*k) for k in keys] == [b.chooses_received(*k) for k in keys]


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


def _recorder(released: list[tuple[int, float]]):  # type: ignore[no-untyped-def]
    def make(i: int):  # type: ignore[no-untyped-def]
        return lambda: released.append((i, time.monotonic()))
    return make


def test_delay_line_close_drains_the_backlog_paced_in_order() -> None:
    line = DelayLine("/t")
    released: list[tuple[int, float]] = []
    make = _recorder(released)
    held_at = []
    for i in range(40):
        held_at.append(time.monotonic())
        assert line.hold(10_000, 0, make(i))
        time.sleep(0.005)
    closed_at = time.monotonic()
    assert line.close(max_drain_s=1.0) == 40 and line.draining
    # A message published while the backlog drains queues behind it.
    assert line.hold(0, 0, make(40))
    assert line.wait_drained(5), f"only {len(released)} of 41 released"
    assert not line.draining
    assert [i for i, _ in released] == list(range(41))
    # Released at twice the publish rate (the backlog is under max_drain_s): never due
    # earlier than its place on that pace, so the drain cannot be one burst.
    for (i, at), held in zip(released, held_at, strict=False):
        assert at >= closed_at + (held - held_at[0]) / 2 - 0.001, i
    assert released[-1][1] - closed_at < 5.0
    # Drained and closed: the next message goes out at once, in the caller's thread.
    assert not line.hold(10_000, 0, make(41)) and released[-1][0] == 41


def test_delay_line_close_of_an_overdue_backlog_does_not_hold_the_next_for_the_gap() -> None:
    # A SIGSTOPped process resumes with its backlog overdue: the scheduler (shared by
    # every line) is blocked here by another line's release instead, for a 1 s gap.
    blocked, unblock = threading.Event(), threading.Event()
    other = DelayLine("/other")
    line = DelayLine("/t")
    released: list[tuple[int, float]] = []
    make = _recorder(released)
    for i in range(5):
        assert line.hold(50, 0, make(i))
    assert other.hold(10, 0, lambda: (blocked.set(), unblock.wait(10)))
    assert blocked.wait(5), "the scheduler never ran the blocking release"
    frozen_until = time.monotonic() + 1.0
    while time.monotonic() < frozen_until:  # the gap itself, not a synchronisation
        time.sleep(0.05)
    assert line.close(max_drain_s=2.0) == 5 and not released
    held = time.monotonic()
    assert line.hold(50, 0, make(5))
    unblock.set()
    assert line.wait_drained(5), f"only {len(released)} of 6 released"
    assert [i for i, _ in released] == list(range(6))
    # Behind the overdue five at once, not a pace over the 1 s gap (0.5 s at 2x).
    assert released[5][1] - held < 0.25, released[5][1] - held


def test_delay_line_drain_speeds_up_to_end_within_max_drain() -> None:
    line = DelayLine("/t")
    released: list[tuple[int, float]] = []
    make = _recorder(released)
    for i in range(20):
        assert line.hold(10_000, 0, make(i))
        time.sleep(0.01)
    # A 0.2 s backlog in at most 0.05 s: a speed-up of 5, not 2.
    started = time.monotonic()
    line.close(max_drain_s=0.05)
    assert line.wait_drained(5)
    assert [i for i, _ in released] == list(range(20))
    assert released[-1][1] - started >= 0.19 / 5 - 0.001


def test_delay_line_close_without_drain_releases_at_once() -> None:
    line = DelayLine("/t")
    released: list[tuple[int, float]] = []
    make = _recorder(released)
    for i in range(5):
        line.hold(10_000, 0, make(i))
    assert line.close(max_drain_s=0) == 5
    assert [i for i, _ in released] == list(range(5)) and not line.draining


def test_delay_line_ease_keeps_the_held_and_paces_the_next() -> None:
    line = DelayLine("/t")
    released: list[tuple[int, float]] = []
    make = _recorder(released)
    for i in range(10):
        last_held = time.monotonic()
        assert line.hold(300, 0, make(i))
        time.sleep(0.005)
    line.ease(shed_ms=250, max_drain_s=1.0)  # the delay goes from 300 to 50 ms
    time.sleep(0.04)
    held = time.monotonic()
    assert line.hold(50, 0, make(10))
    deadline = time.monotonic() + 5
    while len(released) < 11 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [i for i, _ in released] == list(range(11))
    # Not due with the last held one (a burst), but on a pace of twice the publish rate.
    assert released[10][1] >= last_held + 0.3 + (held - last_held) / 2 - 0.001


def test_copy_message_is_deep_and_equal() -> None:
    import numpy as np
    from geometry_msgs.msg import PoseWithCovariance
    from sensor_msgs.msg import LaserScan, PointCloud2, PointField
    from std_msgs.msg import String

    from faultplane_agent.interceptors.corrupt import copy_message

    scan = LaserScan(ranges=[5.0] * 8, intensities=[1.0] * 8)
    scan.header.frame_id = "laser"
    cloud = PointCloud2(fields=[PointField(name="x")], data=bytes(8))
    pose = PoseWithCovariance(covariance=np.arange(36, dtype=float))
    for original in (String(data="a"), scan, cloud, pose):
        copied = copy_message(original)
        assert copied == original and copied is not original
    copied_scan, copied_cloud, copied_pose = (copy_message(m) for m in (scan, cloud, pose))
    copied_scan.ranges[0] = 9.0
    copied_scan.header.frame_id = "other"
    copied_cloud.fields[0].name = "CORRUPT"
    copied_cloud.data[0] = 7
    copied_pose.covariance[0] = 99.0
    copied_pose.pose.position.x = 3.0
    assert scan.ranges[0] == 5.0 and scan.header.frame_id == "laser"
    assert cloud.fields[0].name == "x" and cloud.data[0] == 0
    assert pose.covariance[0] == 0.0 and pose.pose.position.x == 0.0


# Digests (sha256, first 16 hex digits) of the drop decisions for seqs 1..5000 at a
# publisher and at a subscriber, as the first release computed them: the decisions of
# drop_messages without ``burst`` (or with burst=1.0) must never change, or a seed
# recorded in an old failure would not replay it.
DROP_GOLDEN = {
    (0.5, 42, 0, "/talker#0"): ("111cca2398cd8768", "6280d2ed539fb508"),
    (0.1, 7, 1, "/lidar#0"): ("27132fe3c2afb83b", "50f960e36c89cb38"),
    (0.93, 123456789, 0, "/mt_talker#0"): ("fe6a7527d307a0b4", "aae0113d807bca7e"),
    (0.0, 1, 0, "/a#0"): ("61d43f4b120a6fc6", "61d43f4b120a6fc6"),
    (1.0, 1, 0, "/a#0"): ("7329360cc0f6f4b0", "7329360cc0f6f4b0"),
    (0.3, 2**62, 3, "/ns/x#2"): ("f862500e6290dd96", "57a552844eb27cc8"),
}


def _digest(bits: list[bool]) -> str:
    return hashlib.sha256("".join("1" if b else "0" for b in bits).encode()).hexdigest()[:16]


def test_drop_decisions_are_those_of_the_first_release() -> None:
    for (rate, seed, salt, identity), (published, received) in DROP_GOLDEN.items():
        d = SeededChoice(rate, seed, "/chatter", salt)
        assert _digest([d.chooses_published(identity, s) for s in range(1, 5001)]) == published
        assert _digest([d.chooses_received(1_700_000_000_000_000_000 + s * 1_000_003, s)
                        for s in range(1, 5001)]) == received


def test_burst_of_one_is_independent_loss_and_bursts_keep_the_rate() -> None:
    for rate in (0.0, 0.1, 0.5, 0.93, 1.0):
        plain, burst1 = SeededChoice(rate, 4, "/t"), BurstChoice(rate, 1.0, 4, "/t")
        assert ([plain.chooses_published("/n#0", s) for s in range(1, 5001)]
                == [burst1.chooses_published("/n#0", s) for s in range(1, 5001)])
    spec = FaultSpec("f", "drop", "/chatter", {"rate": 0.5, "seed": 42, "burst": 1.0})
    assert type(choice_for(spec)) is SeededChoice
    n = 100_000
    for rate, burst in ((0.2, 4.0), (0.5, 2.0), (0.05, 10.0)):
        choice = BurstChoice(rate, burst, 3, "/t")
        bits = [choice.chooses_published("/n#0", s) for s in range(1, n + 1)]
        runs = [len(r) for r in "".join(map(str, bits)).split("0") if r]
        sd = math.sqrt(rate * (1 - rate) / n * (2 * burst - 1))
        assert abs(sum(bits) / n - rate) <= 5 * sd, (rate, burst)
        mean_run = burst / (1 - rate)
        assert abs(sum(runs) / len(runs) - mean_run) <= 0.1 * mean_run, (rate, burst)


def test_burst_decisions_are_a_pure_function_of_the_sequence_number() -> None:
    reference = BurstChoice(0.3, 8.0, 9, "/t")
    pattern = [reference.chooses_published("/n#0", s) for s in range(1, 6001)]
    # Started late (a block installed mid-stream), from the end, or by 4 threads at once.
    late = BurstChoice(0.3, 8.0, 9, "/t")
    assert [late.chooses_published("/n#0", s) for s in range(3000, 6001)] == pattern[2999:]
    backwards = BurstChoice(0.3, 8.0, 9, "/t")
    assert [backwards.chooses_published("/n#0", s)
            for s in reversed(range(1, 6001))][::-1] == pattern
    shared = BurstChoice(0.3, 8.0, 9, "/t")
    seqs = list(range(1, 6001))
    random.Random(1).shuffle(seqs)
    got: dict[int, int] = {}

    def work(part: list[int]) -> None:
        for s in part:
            got[s] = shared.chooses_published("/n#0", s)

    threads = [threading.Thread(target=work, args=(seqs[k::4],)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert [got[s] for s in range(1, 6001)] == pattern
    # At a subscriber the chain runs over the publication numbers, whatever the timestamp.
    assert ([reference.chooses_received(s * 7, s) for s in range(1, 2001)]
            == [reference.chooses_received(0, s) for s in range(1, 2001)])


def test_reorder_and_duplicate_pass_on_through_the_rest_of_the_chain() -> None:
    from faultplane_agent import interceptors
    from faultplane_agent.registry import PublisherEntry
    from faultplane_agent.topic_chain import InstalledFault, TopicChain

    chain = TopicChain("/t", "publisher", lambda event: None)
    specs = [FaultSpec("d", "duplicate", "/t", {"rate": 0.2, "seed": 1}),
             FaultSpec("r", "reorder", "/t", {"rate": 0.2, "seed": 2, "hold": 2})]
    for spec in specs:
        stage = interceptors.stage_for(spec.kind)
        chain.faults.append(InstalledFault(spec, state=stage.build(spec, None)))
    chain.rebuild()
    duplicate, reorder = chain.faults
    entry = PublisherEntry("/n", "/t", "x", 0, weakref.ref(chain))
    out: list[int] = []
    for seq in range(1, 1001):
        chain.on_publish(entry, seq, seq.to_bytes(4, "little"), lambda b: out.append(
            int.from_bytes(b, "little")))
    doubled = {s for s in range(1, 1001) if duplicate.state.chooses_published("/n#0", s)}
    assert duplicate.counters["duplicated"] == len(doubled) > 0
    held_at_exit = interceptors.stage_for("reorder").removed(chain, reorder, [])
    assert sorted(out) == sorted([*range(1, 1001), *doubled]), "lost or extra messages"
    assert reorder.counters["drained"] == held_at_exit
    late = sum(1 for i, s in enumerate(out) if s < max(out[:i], default=0))
    assert 0 < reorder.counters["reordered"] - held_at_exit <= late <= reorder.counters[
        "reordered"]
