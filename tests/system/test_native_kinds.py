"""The traffic faults in native processes: bursts, duplicates and reorders at a publisher on
rmw_faultplane, counted exactly from the sequence numbers an unmodified subscriber hears.

Every publisher here is on the shim (a C talker, or an rclpy one with native=True), or
for parity the same rclpy talker under the Python agent: the same seed must give the same
stream at the listener, whichever side made the decisions.
"""

from __future__ import annotations

import itertools
import random
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    delay_messages,
    drop_messages,
    duplicate_messages,
    limit_bandwidth,
    limit_rate,
    reorder_messages,
)
from faultplane_agent.seeded import BurstChoice, SeededChoice
from tests.fake_relay import FakeRelay
from tests.helpers import PYTHON, node_script, received, reordered, wait_until
from tests.native import c_node, wait_for_publisher
from tests.system.test_native import (
    build_dir,
    heard_past,
    shim_on_fake_relay,
)

pytestmark = [pytest.mark.system, pytest.mark.native]

__all__ = ["build_dir", "shim_on_fake_relay"]  # the fixtures, shared with test_native

IDENTITY = "/talker#0"  # the talker's node and its first publisher on the topic

# (publisher, listener): C -> Python, Python on the shim -> C, C -> C, and the Python
# agent's own publisher (the reference the native ones must match) -> C.
EDGES = [("c", "python"), ("rclpy_shim", "c"), ("c", "c"), ("rclpy_agent", "c")]


def start_talker(coord: Coordinator, build_dir: Path, publisher: str, *,
                 stamp: bool = False) -> None:
    """A talker ``/talker`` on ``/chatter`` that publishes 1, 2, ... once a subscriber is
    matched (every 5 ms); with ``stamp``, each as ``<n>:<publish time ns>``."""
    if publisher == "c":
        coord.spawn([c_node("talker", build_dir), "talker", "/chatter", "0", "5", "1",
                     *(["stamp"] if stamp else [])], native=True)
    else:
        coord.spawn([PYTHON, node_script("talker.py"), "--rate", "200",
                     "--wait-subscribers", "1", *(["--stamp"] if stamp else [])],
                    native=publisher == "rclpy_shim")
    wait_for_publisher(coord, "/talker", "/chatter")


def start_listener(coord: Coordinator, build_dir: Path, listener: str, out: Path) -> None:
    if listener == "c":
        coord.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                    native=True)
    else:
        coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])


def heard(out: Path) -> list[int]:
    return [int(h) for h in received(out)]


@pytest.mark.parametrize(("publisher", "listener"), EDGES)
def test_a_native_burst_drop_takes_the_sequence_numbers_the_python_one_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str,
        listener: str) -> None:
    count, rate, burst, seed = 300, 0.3, 5.0, 11
    choice = BurstChoice(rate, burst, seed, "/chatter")
    expected = [seq for seq in range(1, count + 1)
                if not choice.chooses_published(IDENTITY, seq)]
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, publisher)
    with drop_messages("/chatter", rate, seed=seed, burst=burst) as fault:
        assert fault.placement == "publisher"
        start_listener(faultplane, build_dir, listener, out)
        got = heard_past(out, count)
        counters = fault.read_counters()
    assert got == expected
    assert counters.seen > count and counters.dropped >= count - len(expected)


@pytest.mark.parametrize(("publisher", "listener"), EDGES)
def test_a_native_duplicate_publishes_the_chosen_messages_twice_as_python_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str,
        listener: str) -> None:
    count, rate, seed = 300, 0.2, 5
    choice = SeededChoice(rate, seed, "/chatter", stream="duplicate")
    expected = [seq for seq in range(1, count + 1)
                for _ in range(1 + choice.chooses_published(IDENTITY, seq))]
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, publisher)
    with duplicate_messages("/chatter", rate, seed=seed) as fault:
        assert fault.placement == "publisher"
        start_listener(faultplane, build_dir, listener, out)
        got = heard_past(out, count)
        counters = fault.read_counters()
    assert got == expected
    assert counters.duplicated >= len(expected) - count > 0
    assert counters.seen > count


def held_order(choice: SeededChoice, hold: int, count: int,
                     seqs: Iterable[int] | None = None) -> list[int]:
    """The order reorder (interceptors/reorder.py, at a publisher) passes 1..count (or
    ``seqs``, in their order) in, before the exit's drain (``helpers.reordered``)."""
    return reordered(lambda seq: choice.chooses_published(IDENTITY, seq),
                     range(1, count + 1) if seqs is None else seqs, hold, drained=False)


@pytest.mark.parametrize(("publisher", "listener"), EDGES)
def test_a_native_reorder_holds_the_chosen_messages_behind_the_next_ones_as_python_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str,
        listener: str) -> None:
    count, rate, hold, seed = 300, 0.2, 3, 9
    choice = SeededChoice(rate, seed, "/chatter", stream="reorder")
    expected = [seq for seq in held_order(choice, hold, count + 2 * hold + 50) if seq <= count]
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, publisher)
    with reorder_messages("/chatter", rate, seed=seed, hold=hold) as fault:
        assert fault.placement == "publisher"
        start_listener(faultplane, build_dir, listener, out)
        wait_until(lambda: set(range(1, count + 1)) <= set(heard(out)), 30,
                   f"every message up to {count}, held ones too (have {len(heard(out))})")
        counters = fault.read_counters()
        last_in_block = max(heard(out))
    assert [seq for seq in heard(out) if seq <= count] == expected
    assert counters.reordered >= count - sum(1 for s in range(1, count + 1)
                                             if not choice.chooses_published(IDENTITY, s))
    # What the fault still held at its exit is published then: nothing is lost.
    wait_until(lambda: set(range(1, last_in_block + 1)) <= set(heard(out)), 30,
               f"the messages held at the exit (missing "
               f"{sorted(set(range(1, last_in_block + 1)) - set(heard(out)))[:10]})")


def test_what_a_native_reorder_holds_at_its_exit_still_passes_the_delay_after_it(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # reorder (every message chosen, none passing: all held until the exit) inside a
    # 1 s delay: what the reorder lets go at its exit passes the delay after it, as in
    # the Python chain, so nothing arrives in the second after the exit.
    ms, held_wanted = 1000, 300  # 1.5 s of the talker: past the delay of those before
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, "c")
    start_listener(faultplane, build_dir, "c", out)
    wait_until(lambda: len(received(out)) >= 10, 30, "10 messages before the faults")
    with delay_messages("/chatter", ms) as delay:
        with reorder_messages("/chatter", 1.0, seed=3, hold=1000) as reorder:
            assert reorder.placement == delay.placement == "publisher"
            wait_until(lambda: reorder.read_counters().reordered >= held_wanted, 30,
                       f"{held_wanted} messages held by the reorder")
            exit_s = time.time_ns() / 1e9
            heard_at_exit = len(received(out))
        held = reorder.counters.reordered
        wait_until(lambda: len(received(out)) >= heard_at_exit + held, 30,
                   f"the {held} messages the reorder held (have "
                   f"{len(received(out)) - heard_at_exit} since its exit)")
    seqs = heard(out)
    assert seqs == list(range(seqs[0], seqs[-1] + 1)), "lost, duplicated or reordered"
    early = [(seq, round(t - exit_s, 3)) for seq, t in arrivals(out)
             if exit_s <= t < exit_s + ms / 1000 * 0.8]
    assert not early, f"heard within {ms} ms of the reorder's exit: {early[:10]}"
    assert delay.counters.delayed >= held


def nested_reordered(faults: list[tuple[SeededChoice, int]], count: int) -> list[int]:
    """The order nested reorders (at a publisher, in the chain's order) pass 1..count in:
    each message, and what each fault releases, passes the faults after it."""
    lines: list[tuple[list[tuple[int, int]], list[int]]] = [([], [0]) for _ in faults]
    order: list[int] = []
    for seq in range(1, count + 1):
        items = [seq]
        for (choice, hold), (held, passed) in zip(faults, lines, strict=True):
            out: list[int] = []
            for item in items:
                if choice.chooses_published(IDENTITY, item):
                    held.append((passed[0] + hold, item))
                    continue
                out.append(item)
                if held:
                    passed[0] += 1
                    while held and held[0][0] <= passed[0]:
                        out.append(held.pop(0)[1])
            items = out
        order += items
    return order


@pytest.mark.parametrize(("publisher", "listener"), [("c", "c"), ("rclpy_shim", "python"),
                                                   ("rclpy_agent", "c")])
def test_nested_native_reorders_compose_as_the_python_chain_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str,
        listener: str) -> None:
    count = 300
    # The inner block's salt is 1: one reorder was open on the topic at its entry.
    faults = [(SeededChoice(0.2, 9, "/chatter", stream="reorder"), 3),
              (SeededChoice(0.3, 4, "/chatter", salt=1, stream="reorder"), 2)]
    expected = [seq for seq in nested_reordered(faults, count + 100) if seq <= count]
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, publisher)
    with reorder_messages("/chatter", 0.2, seed=9, hold=3) as outer, \
            reorder_messages("/chatter", 0.3, seed=4, hold=2) as inner:
        assert outer.placement == inner.placement == "publisher"
        start_listener(faultplane, build_dir, listener, out)
        wait_until(lambda: set(range(1, count + 1)) <= set(heard(out)), 30,
                   f"every message up to {count} (have {len(heard(out))})")
    assert [seq for seq in heard(out) if seq <= count] == expected
    assert expected != [seq for seq in nested_reordered(faults[:1], count + 100) if seq <= count]


@pytest.mark.parametrize("listener", ["python", "c"])
def test_a_native_limit_bandwidth_and_reorder_compose_as_the_python_chain_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, listener: str) -> None:
    # What the link lets go (from the delay scheduler's thread) and what the talker's own
    # thread passes once the link is gone both go through reorder's lines, in order:
    # the heard stream is reorder's over the messages the link did not overflow.
    bytes_per_s, queue, wanted = 240.0, 8, 30  # one 12-byte message every 50 ms
    rate, hold, seed = 0.3, 2, 9
    choice = SeededChoice(rate, seed, "/chatter", stream="reorder")
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, "c")
    with reorder_messages("/chatter", rate, seed=seed, hold=hold) as reorder:
        with limit_bandwidth("/chatter", bytes_per_s, queue=queue) as limit:
            assert limit.placement == reorder.placement == "publisher"
            start_listener(faultplane, build_dir, listener, out)
            wait_until(lambda: len(received(out)) >= wanted, 30,
                       f"{wanted} messages through the link (have {len(received(out))})")
        # The link's exit let its queue go through reorder while the talker goes on.
        wait_until(lambda: len(received(out)) >= wanted + 100, 30,
                   f"100 messages past the link's exit (have {len(received(out))})")
        in_block = heard(out)
    wait_until(lambda: consecutive_tail(heard(out), 50), 30,
               "50 consecutive messages once both faults are gone")
    seqs = heard(out)
    passed = sorted(seqs)
    assert len(passed) == len(set(passed)), "a message was published twice"
    missing = set(range(1, passed[-1] + 1)) - set(passed)
    assert len(missing) == limit.counters.overflowed > 0, "lost beyond the link's overflow"
    assert limit.counters.delayed > 0
    # Reorder saw the first ``seen`` messages the link passed (in order), held exactly
    # the chosen ones among them, and everything heard in its block is in its order.
    entered = passed[:reorder.counters.seen]
    assert reorder.counters.reordered == sum(
        1 for seq in entered if choice.chooses_published(IDENTITY, seq)) > 0
    assert in_block == held_order(choice, hold, 0, passed)[:len(in_block)]
    assert in_block != sorted(in_block), "nothing reordered"


@pytest.mark.parametrize(("publisher", "listener"), EDGES)
def test_a_native_limit_rate_passes_hz_messages_a_second_of_each_publisher(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str,
        listener: str) -> None:
    hz, wanted = 20.0, 40  # the talker publishes at 200 Hz: 9 of 10 are dropped
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, publisher, stamp=True)
    with limit_rate("/chatter", hz) as fault:
        assert fault.placement == "publisher"
        start_listener(faultplane, build_dir, listener, out)
        wait_until(lambda: len(received(out)) >= wanted, 30,
                   f"{wanted} messages through the limit (have {len(received(out))})")
        counters = fault.read_counters()
    passed = [tuple(map(int, data.split(":"))) for data in received(out)[:wanted]]
    seqs, stamps_s = [seq for seq, _ in passed], [ns / 1e9 for _, ns in passed]
    assert seqs == sorted(set(seqs)), "duplicated or reordered"
    # A pass forgives half a period: passed messages are at least 1 / (2 hz) apart
    # (2 ms: the talker's stamp is read before the shim's clock), and n of them span at
    # least (n - 1.5) / hz, so the long-run rate is at most hz.
    gaps = [b - a for a, b in itertools.pairwise(stamps_s)]
    assert min(gaps) >= 1 / (2 * hz) - 0.002, gaps
    span = stamps_s[-1] - stamps_s[0]
    assert span >= (wanted - 1.5) / hz - 0.002, span
    assert span <= (wanted - 1) / hz * 2, f"{span:.2f} s: far below {hz} Hz"  # a stalled talker
    skipped = seqs[-1] - seqs[0] + 1 - wanted
    assert counters.dropped >= skipped > 0
    assert counters.seen >= counters.dropped + wanted


def consecutive_tail(seqs: list[int], count: int) -> bool:
    tail = seqs[-count:]
    return len(tail) == count and tail == list(range(tail[0], tail[0] + count))


def arrivals(out: Path) -> list[tuple[int, float]]:
    """(sequence number, receive time s) of each message a listener recorded."""
    return [(int(data), int(ns) / 1e9) for data, ns in
            (line.split() for line in out.read_text().splitlines() if line.strip())]


@pytest.mark.parametrize(("publisher", "listener"), EDGES)
def test_a_native_limit_bandwidth_paces_queues_in_order_and_overflows_counted(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str,
        listener: str) -> None:
    # "123" as a std_msgs/String is 12 bytes of CDR (4 of header, 4 of length, 4 of
    # characters and NUL): a 240 B/s link passes one every 50 ms; the talker offers one
    # every 5 ms, so the queue of 8 fills and the rest overflow.
    bytes_per_s, queue, wanted = 240.0, 8, 30
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, publisher)
    with limit_bandwidth("/chatter", bytes_per_s, queue=queue) as fault:
        assert fault.placement == "publisher"
        start_listener(faultplane, build_dir, listener, out)
        wait_until(lambda: len(received(out)) >= wanted, 30,
                   f"{wanted} messages through the link (have {len(received(out))})")
        in_block = arrivals(out)
    # Unfaulted after the exit: once the last 50 heard are consecutive, everything the
    # limit ever saw is behind them.
    wait_until(lambda: consecutive_tail(heard(out), 50), 30,
               "50 consecutive messages once the limit is gone")
    seqs = heard(out)
    assert seqs == sorted(set(seqs)), "duplicated or reordered"
    # Paced: 1- to 3-digit numbers are 10 to 12 bytes, 42 to 50 ms on the link (the first
    # passes at once, and a loaded machine may stall the talker, not speed the link).
    steady = [t for seq, t in in_block if seq >= 100][:wanted]
    if len(steady) >= 5:
        mean_gap = (steady[-1] - steady[0]) / (len(steady) - 1)
        assert mean_gap >= 10 / bytes_per_s * 0.9, f"{mean_gap * 1000:.1f} ms apart"
    # Every publish up to well past the exit either arrived (at once, or queued and let
    # go in order, the last at the exit) or overflowed the queue: counted exactly.
    missing = set(range(1, seqs[-1] + 1)) - set(seqs)
    assert len(missing) == fault.counters.overflowed > 0
    assert fault.counters.delayed > 0


# The kinds' install lines (control.c, kinds.c), well formed.
WELL_FORMED = {
    "burst": "install {req} {id} burst /chatter 0.3 4.0 7 0 *",
    "burstrx": "install {req} {id} burstrx /chatter 0.3 4.0 7 0 /listener",
    "duplicate": "install {req} {id} duplicate /chatter 0.2 7 0 *",
    "reorder": "install {req} {id} reorder /chatter 0.2 3 7 0 *",
    "limit_rate": "install {req} {id} limit_rate /chatter 20.0 *",
    "limit_bandwidth": "install {req} {id} limit_bandwidth /chatter 240.0 8 *",
    # A value word may be a ramp (fp_schedule.h; steps: test_native_schedules.py).
    "limit_rate ramp": "install {req} {id} limit_rate /chatter ramp:20.0:200.0:1.5 *",
    "delay ramp": "install {req} {id} delay /chatter ramp:1.0:5.0:2.0 2.0 *",
    # the service kinds (native/src/services.c): the topic is the service's name
    "drop_requests": "install {req} {id} drop_requests /svc 0.3 7 0 *",
    "drop_requests_sent": "install {req} {id} drop_requests_sent /svc 0.3 7 0 /client",
    "delay_responses": "install {req} {id} delay_responses /svc 50.0 10.0 2000.0 /server",
    # at the subscriptions (subscriber_chain.c)
    "delayrx": "install {req} {id} delayrx /chatter 5.0 2.0 /listener",
    "duplicaterx": "install {req} {id} duplicaterx /chatter 0.2 7 0 *",
    "reorderrx": "install {req} {id} reorderrx /chatter 0.2 3 7 0 *",
    "limit_raterx": "install {req} {id} limit_raterx /chatter 20.0 *",
    "limit_bandwidthrx": "install {req} {id} limit_bandwidthrx /chatter 240.0 8 *",
}

MALFORMED_KINDS = [
    ("install s1 f1 drop_requests /svc 0.3 7 *",
     "err install drop_requests takes <service> <rate> <seed> <salt> <nodes>"),
    ("install s2 f1 drop_requests /svc 1.5 7 0 *", "err rate must be a number in [0, 1]"),
    ("install s3 f1 drop_requests svc 0.3 7 0 *", "err bad topic name"),
    ("install s4 f1 delay_responses /svc 50 0 *",
     "err install delay_responses takes <service> <ms> <jitter_ms> <max_drain_ms> <nodes>"),
    ("install s5 f1 delay_responses /svc 50 101 2000 *",
     "err ms and jitter_ms must be numbers in [0, 60000], jitter_ms at most 2 * ms"),
    ("install s6 f1 delay_responses /svc 60001 0 2000 *",
     "err ms and jitter_ms must be numbers in [0, 60000], jitter_ms at most 2 * ms"),
    ("install s7 f1 delay_responses /svc 50 0 5001 *",
     "err max_drain_ms must be a number in [0, 5000]"),
    ("held s8 svc", "err bad service name"),
    ("held s9 /svc", "ok 0"),
    ("install r1 f1 burst /chatter 0.3 4.0 7 *",
     "err install burst takes <topic> <rate> <burst> <seed> <salt> <nodes>"),
    ("install r2 f1 burst /chatter 1.5 4.0 7 0 *", "err rate must be a number in [0, 1]"),
    ("install r3 f1 burst /chatter 0.3 0.5 7 0 *", "err burst must be a number in [1, 1000]"),
    ("install r4 f1 burstrx /chatter 0.3 1001 7 0 *",
     "err burst must be a number in [1, 1000]"),
    ("install r5 f1 burst /chatter 0.3 nan 7 0 *", "err burst must be a number in [1, 1000]"),
    ("install r6 f1 duplicate /chatter 0.2 7x 0 *", "err seed and salt must be integers"),
    ("install r7 f1 duplicate /chatter 0.2 7 0 0 *",
     "err install duplicate takes <topic> <rate> <seed> <salt> <nodes>"),
    ("install r8 f1 reorder /chatter 0.2 0 7 0 *", "err hold must be an integer in [1, 1000]"),
    ("install r9 f1 reorder /chatter 0.2 1001 7 0 *",
     "err hold must be an integer in [1, 1000]"),
    ("install r10 f1 reorder /chatter 0.2 1.5 7 0 *",
     "err hold must be an integer in [1, 1000]"),
    ("install r11 f1 limit_rate /chatter 0 *", "err hz must be a number in (0, 100000]"),
    ("install r12 f1 limit_rate /chatter inf *", "err hz must be a number in (0, 100000]"),
    ("install r13 f1 limit_rate /chatter 100001 *", "err hz must be a number in (0, 100000]"),
    ("install r14 f1 limit_bandwidth /chatter 0 8 *",
     "err bytes_per_s must be a number in (0, 1e10]"),
    ("install r15 f1 limit_bandwidth /chatter 240 1025 *",
     "err queue must be an integer in [0, 1024]"),
    ("install r16 f1 limit_bandwidth /chatter 240 -1 *",
     "err queue must be an integer in [0, 1024]"),
    ("install r17 f1 limit_bandwidth chatter 240 8 *", "err bad topic name"),
    ("install r18 f$ limit_rate /chatter 20 *", "err bad fault id"),
    ("install r19 f1 duplicate /chatter 0.2 7 0 /a,,/b", "err bad node list"),
    ("install r20 f1 limit_rate /chatter 20", "err install limit_rate takes <topic> <hz> <nodes>"),
    # Decimal only: strtod alone would read hexadecimal (the relay writes repr()s).
    ("install r21 f1 burst /chatter 0x0.8 4.0 7 0 *", "err rate must be a number in [0, 1]"),
    ("install r22 f1 drop /chatter 0x0.8 7 0 *", "err rate must be a number in [0, 1]"),
]


def broken(line: str, rng: random.Random) -> str:
    """``line`` made invalid: a word gone, one more, or a value (id, topic, number, node
    list) replaced by one its position refuses."""
    words = line.split(" ")
    how = rng.randrange(3)
    if how == 0:
        del words[rng.randrange(2, len(words))]
    elif how == 1:
        words.insert(rng.randrange(2, len(words) + 1), rng.choice(["1", "x", "/t", "*"]))
    else:
        at = rng.choice([2, 4, *range(5, len(words))])
        junk = {2: "f$", 4: "no_slash", len(words) - 1: "/a,,/b"}
        words[at] = junk.get(at, rng.choice(["nan", "1e999", "0x1", "-", "1.0.0", "", "9" * 30]))
    return " ".join(words)


def test_the_shim_refuses_malformed_lines_of_the_new_kinds_and_installs_nothing(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, talker = shim_on_fake_relay
    for line, answer in MALFORMED_KINDS:
        assert relay.ask(line) == answer, line
    rng = random.Random(16)
    for n in range(600):  # every kind's line, broken at random: refused, nothing installed
        line = broken(rng.choice(list(WELL_FORMED.values())).format(req=f"q{n}", id="f9"), rng)
        answer = relay.ask(line)
        assert answer.startswith("err "), (line, answer)
    assert relay.ask("counters r30") == "ok "
    # Well formed, each installs, is counted, and is removed with its seven counters.
    for n, (kind, line) in enumerate(WELL_FORMED.items()):
        assert relay.ask(line.format(req=f"w{n}", id=f"k{n}")) == "ok", kind
    wait_until(lambda: len(received(out)) >= 10, 30, "the talker to publish through them")
    for n, kind in enumerate(WELL_FORMED):
        fault_id, *numbers = relay.ask(f"remove d{n} k{n}").split(" ", 1)[1].split(":")
        assert fault_id == f"k{n}" and len(numbers) == 7, (kind, numbers)
    assert relay.ask("counters r31") == "ok "
    assert talker.poll() is None


def test_a_burst_drop_at_the_subscribers_is_the_same_in_c_and_python_subscribers(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    c_out, py_out = tmp_path / "c.txt", tmp_path / "py.txt"
    start_listener(faultplane, build_dir, "c", c_out)
    start_listener(faultplane, build_dir, "python", py_out)
    faultplane.wait_for(["/listener"])
    # A publisher outside faultplane: the drop is placed at every subscriber with an agent
    # (the chain runs over the publication sequence numbers both subscribers see).
    faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "100",
                      "--wait-subscribers", "2"], agent=False)
    faultplane.wait_for_graph(["/talker"])
    wait_until(lambda: faultplane.graph.publishers("/chatter"), 30,
               "the outside talker's publisher on the graph")
    with drop_messages("/chatter", 0.4, seed=3, burst=4.0) as fault:
        assert fault.placement == "subscriber"
        # Messages published before the installation pass: look well after it.
        first = max((h for out in (py_out, c_out) for h in heard(out)), default=0) + 20
        last = first + 150
        for out in (py_out, c_out):
            heard_past(out, last)
        counters = fault.read_counters()
    in_c = [h for h in heard(c_out) if first <= h <= last]
    in_py = [h for h in heard(py_out) if first <= h <= last]
    assert in_c == in_py, "the C and the Python subscriber saw different streams"
    lost = sorted(set(range(first, last + 1)) - set(in_c))
    runs = sum(1 for a, b in itertools.pairwise([-2, *lost]) if b != a + 1)
    assert 20 < len(lost) < 110, f"{len(lost)} of 151 lost at 0.4"
    # Mean run burst / (1 - rate) = 6.7 (independent loss: 1.7).
    assert len(lost) / runs > 2.5, f"{len(lost)} lost in {runs} runs: not bursty"
    assert counters.dropped >= 2 * len(lost)  # both subscriber processes counted
