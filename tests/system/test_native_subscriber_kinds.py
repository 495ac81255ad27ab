"""Every traffic kind at a native subscriber (the subscriber placement: the publisher has
no agent and no shim), in C (native/src/subscriber_chain.c) as in Python.

The publisher is a plain rclpy talker outside faultplane, so each fault is placed at the
subscriptions. Three subscribers hear it: the C listener and an rclpy listener, both on
rmw_faultplane, and an rclpy listener with the Python agent (the reference: its chain,
topic_chain.TopicChain.receive, is what the C one follows). A seeded choice at a
subscriber is keyed on what every subscriber sees of a message (its source timestamp and
publication sequence number), so the three must hear the very same stream; the counts
come from the sequence numbers they recorded.
"""

from __future__ import annotations

import time
from collections import Counter
from functools import partial
from pathlib import Path

import pytest

from faultplane import (
    Coordinator,
    delay_messages,
    duplicate_messages,
    limit_bandwidth,
    limit_rate,
    reorder_messages,
)
from tests.fake_relay import FakeRelay, shim_on
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.native import c_node
from tests.system.test_native import build_dir

pytestmark = [pytest.mark.system, pytest.mark.native]

__all__ = ["build_dir"]  # the fixture, shared with test_native

LISTENERS = ("c", "shim", "agent")


def start_subscribers(coord: Coordinator, build_dir: Path, tmp: Path, *,
                      stamp: bool = False, rate: float = 100.0,
                      talker: tuple[str, ...] = ()) -> dict[str, Path]:
    """The three listeners, then the outside talker (1, 2, ... at ``rate`` once all three
    are matched; ``talker``: its further arguments); each listener's record by name."""
    outs = {name: tmp / f"{name}.txt" for name in LISTENERS}
    coord.spawn([c_node("listener", build_dir), "c_listener", "/chatter", str(outs["c"])],
                native=True)
    coord.spawn([PYTHON, node_script("listener.py"), "--name", "shim_listener", "--out",
                 str(outs["shim"])], native=True)
    coord.spawn([PYTHON, node_script("listener.py"), "--name", "agent_listener", "--out",
                 str(outs["agent"])])
    coord.wait_for(["/c_listener", "/shim_listener", "/agent_listener"])
    coord.spawn([PYTHON, node_script("talker.py"), "--rate", str(rate), "--wait-subscribers",
                 "3", *(["--stamp"] if stamp else []), *talker], agent=False)
    wait_until(lambda: coord.graph.publishers("/chatter"), 30,
               "the outside talker's publisher on the graph")
    return outs


def seqs(out: Path) -> list[int]:
    return [int(data.split(":")[0]) for data in received(out)]


def heard_from(outs: dict[str, Path]) -> int:
    """The first sequence number surely published after every subscriber's installation
    (a message published before it passes unfaulted)."""
    return max((s for out in outs.values() for s in seqs(out)), default=0) + 20


def wait_for_all(outs: dict[str, Path], wanted: set[int], what: str) -> None:
    for name, out in outs.items():
        def has_all(out: Path = out) -> bool:
            return wanted <= set(seqs(out))
        wait_until(has_all, 60, f"{what} at the {name} listener (missing "
                   f"{sorted(wanted - set(seqs(out)))[:10]})")


def passed_since(out: Path, first: int, count: int) -> bool:
    return len([s for s in seqs(out) if s >= first]) >= count


def window(out: Path, first: int, last: int) -> list[int]:
    return [s for s in seqs(out) if first <= s <= last]


def test_a_duplicate_at_native_subscribers_hands_the_chosen_messages_out_twice(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    outs = start_subscribers(faultplane, build_dir, tmp_path)
    with duplicate_messages("/chatter", 0.3, seed=11) as fault:
        assert fault.placement == "subscriber"
        first = heard_from(outs)
        last = first + 150
        wait_for_all(outs, set(range(first, last + 2)), "every message of the window")
        counters = fault.read_counters()
    streams = {name: window(out, first, last) for name, out in outs.items()}
    assert streams["c"] == streams["agent"], "C and Python subscribers chose differently"
    assert streams["shim"] == streams["agent"], "rclpy on the shim chose differently"
    got = streams["c"]
    assert got == sorted(got), "a copy out of order"
    times = Counter(got)
    assert set(times) == set(range(first, last + 1)), "a message lost"
    assert set(times.values()) <= {1, 2}
    twice = sum(1 for n in times.values() if n == 2)
    assert 15 < twice < 80, f"{twice} of 151 duplicated at 0.3"
    assert counters.duplicated >= 3 * twice  # each of the three subscribers counted


def heard_window(outs: dict[str, Path], size: int) -> tuple[int, int, dict[str, list[int]]]:
    """A window of ``size + 1`` messages published inside the block, once every listener
    heard all of it: (first, last, what each heard of it, in its order)."""
    first = heard_from(outs)
    last = first + size
    wait_for_all(outs, set(range(first, last + 1)), "every message of the window")
    return first, last, {name: window(out, first, last) for name, out in outs.items()}


def reordered_once(in_block: dict[str, list[int]], first: int, last: int) -> None:
    """The three subscribers heard the window in one order: each message once, some out
    of order."""
    assert in_block["c"] == in_block["agent"], "C and Python subscribers reordered differently"
    assert in_block["shim"] == in_block["agent"], "rclpy on the shim reordered differently"
    got = in_block["c"]
    assert sorted(got) == list(range(first, last + 1)), "lost or duplicated"
    assert got != sorted(got), "nothing reordered"


def test_nested_reorders_at_native_subscribers_compose_as_the_python_chain(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    outs = start_subscribers(faultplane, build_dir, tmp_path)
    with reorder_messages("/chatter", 0.2, seed=5, hold=3) as outer, \
            reorder_messages("/chatter", 0.3, seed=6, hold=2) as inner:
        assert outer.placement == inner.placement == "subscriber"
        first, last, in_block = heard_window(outs, 150)
        counters = outer.read_counters(), inner.read_counters()
    reordered_once(in_block, first, last)
    assert all(c.reordered > 0 for c in counters)
    # What the faults still held at the exit goes out then: nothing is lost.
    top = max(max(seqs(out)) for out in outs.values())
    wait_for_all(outs, set(range(first, top + 1)), "the messages held at the exit")
    for out in outs.values():
        assert sorted(Counter(seqs(out)).values())[-1] == 1, "a message handed out twice"


def test_reorder_beside_limit_bandwidth_at_native_subscribers_composes(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    outs = start_subscribers(faultplane, build_dir, tmp_path)
    # ~11 B a message at 1000 B/s: 11 ms on the link, offered every 10 ms: a backlog
    # builds (a queue long enough that nothing overflows), and what leaves the link
    # passes the reorder, a held message after the next two.
    with limit_bandwidth("/chatter", 1000.0, queue=500) as link, \
            reorder_messages("/chatter", 0.3, seed=8, hold=2) as reorder:
        assert link.placement == reorder.placement == "subscriber"
        first, last, in_block = heard_window(outs, 80)
        counters = link.read_counters(), reorder.read_counters()
    reordered_once(in_block, first, last)
    assert counters[0].overflowed == 0 and counters[0].delayed > 0
    assert counters[1].reordered > 0


def latencies(out: Path, first: int, last: int) -> list[tuple[int, float]]:
    """(sequence number, receive time - publish time, s) of the window's messages."""
    result = []
    for line in out.read_text().splitlines():
        data, recv_ns = line.split()
        seq, sent_ns = map(int, data.split(":"))
        if first <= seq <= last:
            result.append((seq, (int(recv_ns) - sent_ns) / 1e9))
    return result


def test_a_delay_at_native_subscribers_holds_each_message_until_due_in_order(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    ms = 150.0
    outs = start_subscribers(faultplane, build_dir, tmp_path, stamp=True)
    with delay_messages("/chatter", ms) as fault:
        assert fault.placement == "subscriber"
        first = heard_from(outs)
        last = first + 100
        wait_for_all(outs, set(range(first, last + 1)), "every message of the window")
        counters = fault.read_counters()
    for name, out in outs.items():
        got = latencies(out, first, last)
        assert [seq for seq, _ in got] == list(range(first, last + 1)), name
        # Held until due (not before), and woken when due: not waiting for the next
        # message (10 ms apart), nor for a poll.
        assert min(lat for _, lat in got) >= ms / 1000 - 0.002, name
        late = sorted(lat for _, lat in got)[len(got) // 2] - ms / 1000
        assert late < 0.1, f"{name}: median {late * 1000:.0f} ms past due"
    assert counters.delayed >= 3 * 101


def test_a_limit_rate_at_native_subscribers_passes_hz_a_second_in_order(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    hz, wanted = 10.0, 20  # the talker publishes at 100 Hz
    outs = start_subscribers(faultplane, build_dir, tmp_path)
    with limit_rate("/chatter", hz) as fault:
        assert fault.placement == "subscriber"
        first = heard_from(outs)
        for name, out in outs.items():
            wait_until(partial(passed_since, out, first, wanted), 60,
                       f"{wanted} messages through the limit at the {name} listener")
        counters = fault.read_counters()
    for name, out in outs.items():
        passed = [s for s in seqs(out) if s >= first][:wanted]
        assert passed == sorted(set(passed)), f"{name}: duplicated or reordered"
        # 100 Hz limited to 10 Hz: about one in ten passes (a pass forgives half a period).
        span = passed[-1] - passed[0]
        assert span >= (wanted - 1.5) * 100 / hz * 0.9, f"{name}: {span} numbers for {wanted}"
    assert counters.dropped > 3 * wanted


def test_a_limit_bandwidth_at_native_subscribers_queues_in_order_and_overflows_counted(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # ~11 B a message at 220 B/s: one every 50 ms, offered every 10 ms: the queue of 4
    # fills, the rest overflow; what waits at the exit goes out then.
    outs = start_subscribers(faultplane, build_dir, tmp_path)
    with limit_bandwidth("/chatter", 220.0, queue=4) as fault:
        assert fault.placement == "subscriber"
        first = heard_from(outs)
        for name, out in outs.items():
            wait_until(partial(passed_since, out, first, 20), 60,
                       f"20 messages through the link at the {name} listener")
    counters = fault.counters  # final: counted until the exit
    top = max(max(seqs(out)) for out in outs.values()) + 50
    wait_for_all(outs, set(range(top - 30, top + 1)), "the stream once the limit is gone")
    lost = 0
    for name, out in outs.items():
        got = seqs(out)
        assert len(got) == len(set(got)), f"{name}: a message handed out twice"
        # In order at the native subscribers. (The Python agent's link releases what it
        # queued at the exit through its executor, where a message taken meanwhile may
        # overtake it.)
        assert name == "agent" or got == sorted(got), f"{name}: reordered"
        lost += len(set(range(1, top + 1)) - set(got))
    # Every message up to well past the exit arrived or overflowed the queue: exactly.
    assert lost == counters.overflowed > 0
    assert counters.delayed > 0


def test_messages_held_at_a_native_subscriber_go_out_once_in_order_after_the_exit(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # A long delay, then the block's exit: the held messages keep their release times
    # (as delay.c's at a publisher), the new ones queue behind them; each is handed out
    # once, in order, none lost. (The native listeners: the Python agent's line drains
    # paced on its own terms.)
    outs = start_subscribers(faultplane, build_dir, tmp_path)
    del outs["agent"]
    with delay_messages("/chatter", 400.0) as block:
        first = heard_from(outs)
        wait_for_all(outs, {first}, "a message held past the installation")
    top = max(max(seqs(out)) for out in outs.values()) + 30
    wait_for_all(outs, set(range(1, top + 1)), "every message, the held ones too")
    for name, out in outs.items():
        got = seqs(out)
        assert got == sorted(set(got)), f"{name}: duplicated or reordered"
    assert block.counters.delayed > 0


def test_the_last_messages_held_at_a_native_subscriber_come_out_with_no_traffic_after(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # The talker publishes 30 messages and stops: nothing arrives after the last ones,
    # so only the shim's rmw_wait (its timeout shortened to their due time) wakes the
    # listeners for them.
    ms, count, start = 300.0, 30, tmp_path / "start"
    outs = start_subscribers(faultplane, build_dir, tmp_path, stamp=True,
                             talker=("--count", str(count), "--start-file", str(start)))
    with delay_messages("/chatter", ms) as fault:
        assert fault.placement == "subscriber"
        start.write_text("1")
        wait_for_all(outs, set(range(1, count + 1)), "the delayed messages, the last too")
    for name, out in outs.items():
        got = latencies(out, 1, count)
        assert [seq for seq, _ in got] == list(range(1, count + 1)), name
        assert min(lat for _, lat in got) >= ms / 1000 - 0.002, name


def test_the_fail_safe_hands_out_at_once_what_a_native_subscriber_holds(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # A C listener whose relay is the test, an outside talker: a 10 s delay holds what
    # the listener takes; the fail-safe (the relay's clear) hands it all out at once,
    # in order, each message once.
    relay, out = FakeRelay(tmp_path / "relay.sock"), tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "100",
                      "--wait-subscribers", "1"], agent=False)
    with shim_on(relay, [c_node("listener", build_dir), "listener", "/chatter", str(out)],
                 faultplane.env(native=True, agent=False)) as listener:
        wait_until(lambda: len(received(out)) >= 5, 30, "the listener's first messages")
        assert relay.ask("install r1 d1 delayrx /chatter 10000.0 0.0 *") == "ok"

        def held() -> int:
            return int(relay.ask("counters r2").split(":")[3])  # d1's "delayed"

        wait_until(lambda: held() >= 30, 30, "30 messages held at the subscription")
        before = max(int(h) for h in received(out))
        cleared = time.time_ns()
        assert relay.ask("clear r3") == "ok"
        wait_until(lambda: max(int(h) for h in received(out)) > before + 30, 5,
                   "the held messages, well before their 10 s were up")
        assert listener.poll() is None
    lines = [line.split() for line in out.read_text().splitlines()]
    got = [int(seq) for seq, _ in lines]
    assert got == sorted(set(got)), "duplicated or reordered"
    assert got == list(range(got[0], got[-1] + 1)), "a held message lost"
    released = [int(ns) for seq, ns in lines if int(seq) > before]
    assert min(released) >= cleared
