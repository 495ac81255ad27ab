"""faultplane.watch, reaction and recovery against real node processes.

The publishers are plain rclpy nodes (examples/nodes/talker.py, deadman.py) in their own
processes; the watches live in the test process, in the coordinator's private context.
"""

from __future__ import annotations

import logging
import statistics
import time
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    TopicWatch,
    UnknownTopicError,
    drop_messages,
    kill_node,
    mcap_capture,
    pause_node,
    reaction,
    recovery,
    topic_watch,
    watch,
)
from tests.helpers import PYTHON, node_script, wait_until

pytestmark = pytest.mark.system


def talker(coord: Coordinator, topic: str, *, rate: float = 50.0, agent: bool = True,
           name: str = "talker") -> None:
    coord.spawn([PYTHON, node_script("talker.py"), "--topic", topic, "--rate", str(rate),
                 "--name", name], agent=agent)
    if agent:
        coord.wait_for([f"/{name}"], timeout=30)
    else:
        coord.wait_for_graph([f"/{name}"], timeout=30)


def number(msg: Any) -> int:
    return int(str(msg.data).split(":")[0])


def test_a_watch_records_any_type_with_arrival_and_source_times(
        faultplane: Coordinator) -> None:
    talker(faultplane, "/chatter")
    with watch("/chatter") as chatter:
        assert chatter.type == "std_msgs/msg/String"
        first = chatter.first(timeout=10)
        wait_until(lambda: chatter.count >= 50, 10, "50 messages on /chatter")
        latest = chatter.latest()
        assert latest is not None
        # Arrival on the timeline's clock; the source time (String has no header) is the
        # publisher's source timestamp, a little before the arrival.
        assert abs(latest.time - time.time()) < 5
        assert 0 <= latest.time - latest.source_time < 1.0
        start, end = first.time, latest.time
        assert 20 < chatter.rate(start, end) < 80  # 50 Hz on a loaded machine
        assert chatter.gap_max(start, end) < 1.0
        even = chatter.all(lambda m: number(m) % 2 == 0, start, end)
        assert even and all(number(s.message) % 2 == 0 for s in even)
        later = chatter.first(lambda m: number(m) > number(latest.message), timeout=5)
        assert later.time >= latest.time
        # A wait for a time still to come: what arrives before it does not count.
        due = time.time() + 0.5
        assert chatter.first(after=due, timeout=5).time >= due
        assert chatter.first(lambda m: True, after=time.time() + 0.3, timeout=5).time > due
    assert chatter.closed
    count = chatter.count
    assert chatter.samples()  # readable after close
    time.sleep(0.2)  # nothing arrives after the close (a short window is enough to see it)
    assert chatter.count == count


def test_a_watch_on_a_topic_not_on_the_graph_lists_what_is_there(
        faultplane: Coordinator, monkeypatch: pytest.MonkeyPatch) -> None:
    talker(faultplane, "/chatter")
    with pytest.raises(UnknownTopicError, match=r"'/chatterr' is unknown.*/chatter"):
        watch("/chatterr")
    with pytest.raises(ValueError, match="relative"):
        watch("chatter")
    with pytest.raises(TypeError, match="faulted must be a bool"):
        watch("/chatter", faulted="yes")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="coordinator must be a Coordinator"):
        watch("/chatter", coordinator=42)  # type: ignore[arg-type]
    with watch("/chatter") as chatter:
        with pytest.raises(ValueError, match="timeout must be"):
            chatter.first(timeout=-1)
        with pytest.raises(TypeError, match="predicate must be callable"):
            chatter.all("x")  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="start must be a unix time"):
            chatter.rate("now")  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="is before start"):
            chatter.gap_max(time.time(), time.time() - 10)

    def not_installed(type_name: str) -> Any:
        raise ImportError(f"No module named {type_name.split('/')[0]!r}")

    # A type the graph lists that this process cannot import (a package only a node has).
    monkeypatch.setattr(topic_watch, "message_class", not_installed)
    with pytest.raises(TypeError, match=r"std_msgs/msg/String cannot be imported in this "
                                        r"process \(ImportError: No module named 'std_msgs'"):
        watch("/chatter")


def test_a_predicate_that_raises_is_reported_once_and_the_watch_keeps_working(
        faultplane: Coordinator, caplog: pytest.LogCaptureFixture) -> None:
    talker(faultplane, "/chatter")

    def odd_ones_raise(msg: Any) -> bool:
        if number(msg) % 2:
            raise KeyError("odd")
        return False

    with watch("/chatter") as chatter, caplog.at_level(logging.ERROR, "faultplane.watch"):
        chatter.first(timeout=10)
        with pytest.raises(TimeoutError) as failed:
            chatter.first(odd_ones_raise, timeout=0.5)
        assert "KeyError: 'odd'" in str(failed.value)
        assert "Traceback" in str(failed.value) and "odd_ones_raise" in str(failed.value)
        error = chatter.predicate_error(odd_ones_raise)
        assert error is not None and error.count > 1
        assert len([r for r in caplog.records if "odd_ones_raise" in r.getMessage()]) == 1
        # The watch goes on: later messages arrive and other predicates work.
        seen = chatter.count
        chatter.first(lambda m: True, after=time.time(), timeout=5)
        assert chatter.count > seen


def test_only_a_faulted_watch_sees_a_fault_placed_at_the_subscriptions(
        faultplane: Coordinator) -> None:
    # A talker without an agent: the drop sits at the subscriptions (the in-process
    # agent's), which the faulted watch is one of and the plain watch is not.
    talker(faultplane, "/bare", agent=False, name="bare_talker")
    with watch("/bare") as plain, watch("/bare", faulted=True) as faulted:
        plain.first(timeout=10)
        faulted.first(timeout=10)
        with drop_messages("/bare", 1.0) as lost:
            assert lost.placement == "subscriber"
            plain.first(after=time.time(), timeout=5)  # still arriving
            wait_until(lambda: time.time() - lost.entered_at > 0.5, 5, "half a second")
        assert lost.entered_at is not None and lost.left_at is not None
        assert faulted.all(None, lost.entered_at + 0.1, lost.left_at) == []
        assert plain.rate(lost.entered_at, lost.left_at) > 10
        faulted.first(after=lost.left_at, timeout=5)  # back after the exit


def test_watches_are_closed_with_their_coordinator(tmp_path: Any) -> None:
    with Coordinator(run_dir=tmp_path / "run") as coord:
        talker(coord, "/chatter")
        chatter = watch("/chatter", coordinator=coord)
        chatter.first(timeout=10)
    assert chatter.closed
    assert chatter.latest() is not None


def stopped(msg: Any) -> bool:
    return bool(msg.point.x == 0.0)


def running(msg: Any) -> bool:
    return bool(msg.point.x == 1.0)


def test_reaction_to_an_input_drop_is_within_10_ms_of_the_truth(
        faultplane: Coordinator) -> None:
    """deadman.py zeroes its output exactly 200 ms after the last input it received and
    stamps each output with that input's arrival. Two truths, each on the median of 20:

    - the node's own: stamp + 0.2 - entered_at. What the measurement adds to it is the
      output's delivery to the watch (DDS on loopback, ~1 ms) and the watch thread's
      wake-up: a wrong clock, a watch that timestamps late or a slow path would show;
    - the nominal 200 ms from the fault's entry barrier: the input stops at most one of
      its periods (5 ms at 200 Hz) plus the install's acknowledgement before the barrier
      returns, so the reaction is a few ms under 200 (an entered_at taken at the wrong
      instant, e.g. the request's, or after some extra step, would show).

    10 ms leaves room for a loaded 2-core machine's scheduling (runs at load 7.5 had
    medians of 0.5 ms and 197 ms); the median, so one starved sample cannot fail it.
    """
    faultplane.spawn([PYTHON, node_script("deadman.py"), "--hold", "0.2"])
    talker(faultplane, "/deadman/input", rate=200)
    faultplane.wait_for(["/deadman"], timeout=30)
    errors, reactions = [], []
    with watch("/deadman/output") as output:
        output.first(running, timeout=10)
        for _ in range(20):
            with drop_messages("/deadman/input", 1.0) as lost:
                measured = reaction(output, stopped, to=lost, within=2.0)
            truth = deadman_truth(output, lost)[0]
            errors.append(measured - truth)
            reactions.append(measured)
            recovery(output, running, after=lost, within=5.0)
    median = statistics.median(errors)
    assert abs(median) <= 0.010, (f"median error {median * 1000:.1f} ms; errors (ms): "
                                  f"{[round(e * 1000, 1) for e in errors]}")
    nominal = statistics.median(reactions)
    assert abs(nominal - 0.2) <= 0.010, (f"median reaction {nominal * 1000:.1f} ms, not "
                                         f"200 ± 10: {[round(r * 1000, 1) for r in reactions]}")
    # Each measurement is after the truth (a message cannot arrive before it is sent).
    assert min(errors) >= -0.002, [round(e * 1000, 1) for e in errors]


def deadman_truth(output: Any, block: Any) -> tuple[float, float]:
    """deadman.py's (``--hold 0.2``) own reaction to ``block``, and its last input: the
    first zero after the entry is stamped with the arrival of the last input it got, and
    goes out 200 ms after it."""
    assert block.entered_at is not None
    zero = output.first(stopped, after=block.entered_at, timeout=0).message.header.stamp
    last_input = zero.sec + zero.nanosec * 1e-9
    return last_input + 0.2 - block.entered_at, last_input


def assert_reaction_matches_the_nodes_truth(output: Any, block: Any, measured: float) -> None:
    """A reaction of deadman.py's output to ``block``, against the node's truth
    (:func:`deadman_truth`) rather than a nominal 200 ms: a loaded machine may stall the
    input (or the entry barrier) on its own (CI once measured 0.7 ms). A zero already out
    at the entry is seen with the next message. Nothing arrived long after the entry: the
    input stopped.
    """
    truth, last_input = deadman_truth(output, block)
    assert truth - 0.002 <= measured <= max(truth, 0.0) + 0.05, (measured, truth)
    assert last_input <= block.entered_at + 0.05, (
        f"an input arrived {last_input - block.entered_at:.3f} s after the entry")


def test_reaction_and_recovery_are_recorded_on_the_timeline_and_explain_a_failure(
        faultplane: Coordinator) -> None:
    faultplane.spawn([PYTHON, node_script("deadman.py"), "--hold", "0.2"])
    talker(faultplane, "/deadman/input", rate=200)
    faultplane.wait_for(["/deadman"], timeout=30)
    with watch("/deadman/output") as output:
        output.first(running, timeout=10)
        with mcap_capture(topics=[]) as cap:
            with drop_messages("/deadman/input", 1.0) as lost:
                measured = reaction(output, stopped, to=lost, within=1.0,
                                    requirement="SAF-1")
                with pytest.raises(AssertionError) as failed:
                    reaction(output, lambda m: m.point.x > 5, to=lost, within=0.3,
                             describe="x above 5")
            recovery(output, running, after=lost, within=5.0)
    text = str(failed.value)
    assert "x above 5" in text and "message(s) arrived" in text and "longest gap" in text
    assert "point=geometry_msgs.msg.Point(x=0.0" in text  # what was seen instead
    verdicts = [e for e in cap.events if e["event"] in ("reaction", "recovery")]
    assert [(e["event"], e["ok"]) for e in verdicts] == [
        ("reaction", True), ("reaction", False), ("recovery", True)]
    first, missed, back = verdicts
    assert first["fault_id"] == lost.fault_id and first["kind"] == "drop"
    assert first["topic"] == "/deadman/output" and first["predicate"] == "stopped"
    assert first["requirement"] == "SAF-1" and first["seconds"] == measured
    assert_reaction_matches_the_nodes_truth(output, lost, measured)
    assert missed["seconds"] is None and missed["within"] == 0.3
    assert missed["predicate"] == "x above 5" and missed["requirement"] is None
    assert back["predicate"] == "running" and back["seconds"] < 5.0
    # The fault's own events keep the fault's topic (a verdict names the watched one).
    removed = next(e for e in cap.events if e["event"] == "fault_removed")
    assert removed["topic"] == "/deadman/input"


def test_reaction_and_recovery_count_from_kill_node_and_pause_node_too(
        faultplane: Coordinator) -> None:
    # The input talker stops when paused or killed; deadman.py zeroes 200 ms later.
    faultplane.spawn([PYTHON, node_script("deadman.py"), "--hold", "0.2"])
    faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "/deadman/input",
                      "--rate", "200", "--name", "input"], respawn=True, respawn_delay=0.2)
    faultplane.wait_for(["/deadman", "/input"], timeout=30)
    with watch("/deadman/output") as output, mcap_capture(topics=[]) as cap:
        output.first(running, timeout=10)
        with pause_node("/input") as paused:
            paused_s = reaction(output, stopped, to=paused, within=2.0)
        assert paused.entered_at == paused.paused_at and paused.left_at == paused.resumed_at
        resumed_s = recovery(output, running, after=paused, within=5.0)
        with kill_node("/input", expect_respawn=True) as killed:
            killed_s = reaction(output, stopped, to=killed, within=2.0)
        assert killed.entered_at == killed.exited_at and killed.left_at == killed.closed_at
        respawned_s = recovery(output, running, after=killed, within=10.0)
    # The pause's barrier is every thread stopped, the kill's the process's exit: the
    # input stopped by then, and each reaction is the node's 200 ms from its last input.
    assert_reaction_matches_the_nodes_truth(output, paused, paused_s)
    assert_reaction_matches_the_nodes_truth(output, killed, killed_s)
    assert resumed_s < 1.0 and respawned_s < 10.0, (resumed_s, respawned_s)
    verdicts = [(e["event"], e["kind"], e["fault_id"]) for e in cap.events
                if e["event"] in ("reaction", "recovery")]
    assert verdicts == [("reaction", "pause_node", "/input"),
                        ("recovery", "pause_node", "/input"),
                        ("reaction", "kill_node", "/input"),
                        ("recovery", "kill_node", "/input")]


def test_reaction_and_recovery_refuse_bad_input(faultplane: Coordinator) -> None:
    talker(faultplane, "/chatter")
    with watch("/chatter") as chatter:
        block = drop_messages("/chatter", 0.1)
        with pytest.raises(ValueError, match="not entered"):
            reaction(chatter, bool, to=block.handle, within=1)
        with block as dropped:
            with pytest.raises(ValueError, match="not exited"):
                recovery(chatter, bool, after=dropped, within=1)
            with pytest.raises(ValueError, match="within"):
                reaction(chatter, bool, to=dropped, within=-1)
            with pytest.raises(TypeError, match="TopicWatch"):
                reaction("/chatter", bool, to=dropped, within=1)  # type: ignore[arg-type]
            with pytest.raises(TypeError, match="callable"):
                reaction(chatter, "x", to=dropped, within=1)  # type: ignore[arg-type]
            with pytest.raises(TypeError, match="handle"):
                reaction(chatter, bool, to=object(), within=1)  # type: ignore[arg-type]
    assert isinstance(chatter, TopicWatch)
    assert faultplane.active_faults() == []  # the failed calls left nothing open


def test_a_watch_keeps_the_last_history_samples_and_counts_all(
        faultplane: Coordinator, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(topic_watch, "HISTORY", 20)
    talker(faultplane, "/chatter", rate=100)
    with watch("/chatter") as chatter:
        start = chatter.first(timeout=10).time
        wait_until(lambda: chatter.count >= 60, 10, "60 messages")
        kept = chatter.samples()
        assert 20 <= len(kept) <= 22 and chatter.count >= 60
        assert [number(s.message) for s in kept] == sorted(number(s.message) for s in kept)
        assert kept[0].time > start  # the oldest went first
        # A wait from before the history still finds what is kept (and what comes).
        assert chatter.first(after=start, timeout=5).time >= kept[0].time
