"""Topic-fault semantics with real processes: narrowing, exit drains, salts, mutators.

Each test is the regression test of one finding (issues 11 and 12): the faults must do
what docs/topic_faults.md says at either placement, with nodes that reuse their messages,
stock queue depths, latched topics and failing mutators.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    RemoteMutatorError,
    corrupt_topic,
    delay_messages,
    drop_messages,
    mcap_capture,
)
from faultplane.events import Event, MutatorError
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.system.test_topic_faults import COUNT, Graph, binomial_ok

pytestmark = pytest.mark.system


class Lines:
    """A listener.py file of a talker.py --stamp stream: prefix, n, publish and arrival."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def rows(self) -> list[tuple[str, int, int, int, str]]:
        """(prefix, n, published ns, received ns, data) per line, in arrival order."""
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            data, arrived = line.rsplit(" ", 1)
            prefix, n, stamp = data.rstrip("+").split(":")
            out.append((prefix, int(n), int(stamp), int(arrived), data))
        return out

    def published_between(self, prefix: str, start_ns: int,
                          end_ns: int) -> list[tuple[str, int, int, int, str]]:
        return [r for r in self.rows() if r[0] == prefix and start_ns < r[2] < end_ns]


def _spawn_stamped_talker(coord: Coordinator, name: str, topic: str, prefix: str,
                          rate: float = 100.0, agent: bool = True) -> Any:
    child = coord.spawn([PYTHON, node_script("talker.py"), "--name", name, "--topic", topic,
                         "--prefix", prefix, "--stamp", "--rate", str(rate)], agent=agent)
    if not agent:  # placement is decided from the coordinator's graph: it must list it
        wait_until(lambda: any(p["node"] == f"/{name}" for p in coord.graph.publishers(topic)),
                   60, f"/{name} on the coordinator's graph as a publisher of {topic}")
    return child


def _spawn_listener(coord: Coordinator, out: Path, name: str, topic: str,
                    *extra: str) -> Any:
    return coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--name", name,
                        "--topic", topic, *extra])


def _window(block_factory: Callable[[], Any], lines: Lines, prefix: str,
            messages: int) -> tuple[Any, int, int]:
    """Open the block, wait for ``messages`` of ``prefix`` published inside it to arrive."""
    with block_factory() as handle:
        start = time.time_ns()
        wait_until(lambda: len(lines.published_between(prefix, start, time.time_ns()))
                   >= messages, 30, f"{messages} messages of {prefix} during the block")
        end = time.time_ns()
    return handle, start, end


# ---------------------------------------------------------------------- A: pids= narrowing


def test_pids_narrow_each_fault_also_when_another_fault_is_open(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Finding A, publisher placement: a fault with pids= applies to those processes only."""
    topic = "/pt"
    out = tmp_path / "pt.txt"
    _spawn_listener(faultplane, out, "pt_listener", topic)
    talker_a = _spawn_stamped_talker(faultplane, "pt_a", topic, "a")
    talker_b = _spawn_stamped_talker(faultplane, "pt_b", topic, "b")
    faultplane.wait_for(["/pt_listener", "/pt_a", "/pt_b"], 60)
    lines = Lines(out)
    wait_until(lambda: {r[0] for r in lines.rows()} == {"a", "b"}, 30, "both talkers heard")

    # An untargeted delay and a drop of A only: B loses nothing.
    def delay_and_drop_a() -> Any:
        return _Both(delay_messages(topic, 10), drop_messages(topic, 1.0, pids=[talker_a.pid]))

    handles, start, end = _window(delay_and_drop_a, lines, "b", 100)
    assert handles[0].placement == "publisher"
    wait_until(lambda: lines.published_between("b", end, time.time_ns() + 10**12), 30,
               "B's messages published after the block")
    assert lines.published_between("a", start, end) == [], "A's messages were not dropped"
    b_seqs = [r[1] for r in lines.published_between("b", start, end)]
    assert b_seqs == list(range(b_seqs[0], b_seqs[0] + len(b_seqs))), (
        "B lost messages to a drop narrowed to A's pid")
    assert handles[1].counters.per_process.get(talker_b.pid, {}).get("dropped", 0) == 0

    # Corrupt A only, delay B only: each gets exactly its own fault.
    def corrupt_a_delay_b() -> Any:
        return _Both(corrupt_topic(topic, _mark, pids=[talker_a.pid]),
                     delay_messages(topic, 800, pids=[talker_b.pid]))

    _, start, end = _window(corrupt_a_delay_b, lines, "a", 150)
    wait_until(lambda: lines.published_between("b", end, time.time_ns() + 10**12), 30,
               "B's messages published after the block")
    rows_a, rows_b = (lines.published_between(p, start, end) for p in ("a", "b"))
    assert rows_a and rows_b
    assert all(r[4].endswith("+") for r in rows_a), "A was not corrupted"
    assert not [r for r in rows_b if r[4].endswith("+")], "B was corrupted (targets A only)"
    assert max((r[3] - r[2]) / 1e6 for r in rows_a) < 400, "A was delayed (targets B only)"
    # B's messages held to term (not released early by the exit) waited 800 ms.
    held_to_term = [r for r in rows_b if r[2] < end - 900_000_000]
    assert held_to_term and min((r[3] - r[2]) / 1e6 for r in held_to_term) >= 790


def test_pids_narrow_each_fault_at_subscriber_placement(faultplane: Coordinator,
                                                        tmp_path: Path) -> None:
    """Finding A, subscriber placement: pids= picks the subscribing processes."""
    topic = "/pts"
    outs = [tmp_path / "pts1.txt", tmp_path / "pts2.txt"]
    first = _spawn_listener(faultplane, outs[0], "pts_listener1", topic)
    _spawn_listener(faultplane, outs[1], "pts_listener2", topic)
    _spawn_stamped_talker(faultplane, "pts_bare", topic, "x", agent=False)
    faultplane.wait_for(["/pts_listener1", "/pts_listener2"], 60)
    lines = [Lines(o) for o in outs]
    wait_until(lambda: all(li.rows() for li in lines), 30, "both listeners hearing the talker")

    def delay_and_drop_first() -> Any:
        return _Both(delay_messages(topic, 10), drop_messages(topic, 1.0, pids=[first.pid]))

    handles, start, end = _window(delay_and_drop_first, lines[1], "x", 50)
    assert handles[1].placement == "subscriber"
    wait_until(lambda: lines[1].published_between("x", end, time.time_ns() + 10**12), 30,
               "messages published after the block")
    # A message published inside the block but taken after the drop's removal passes (at
    # subscriber placement nothing is faulted after the removal's ack): only those taken
    # before the exit began must be gone (CI: one published 5 ms before the exit got through).
    taken_inside = [r for r in lines[0].published_between("x", start, end) if r[3] < end]
    assert taken_inside == [], "the first listener got some while the drop was open"
    seqs = [r[1] for r in lines[1].published_between("x", start, end)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), (
        "the second listener lost messages to a drop narrowed to the first's pid")


class _Both:
    """Two fault blocks as one ``with`` (entered in order, exited in reverse)."""

    def __init__(self, outer: Any, inner: Any) -> None:
        self.blocks = (outer, inner)

    def __enter__(self) -> tuple[Any, Any]:
        first = self.blocks[0].__enter__()
        try:
            second = self.blocks[1].__enter__()
        except BaseException:
            self.blocks[0].__exit__(None, None, None)
            raise
        return first, second

    def __exit__(self, *exc: Any) -> None:
        try:
            self.blocks[1].__exit__(*exc)
        finally:
            self.blocks[0].__exit__(*exc)


def _mark(msg: Any) -> Any:
    msg.data = msg.data + "+"
    return msg


# ---------------------------------------------------------------------- B: exit drains


@pytest.mark.parametrize("nesting", ["single", "nested"])
def test_held_messages_reach_stock_depth_queues_at_exit(faultplane: Coordinator,
                                                        tmp_path: Path, nesting: str) -> None:
    """Finding B: publisher and subscriber with KEEP_LAST 10 lose nothing at a delay's exit.

    ``single``: a 1.5 s delay exits with about 30 messages held (20 Hz). ``nested``: a
    1.2 s delay inside a 0.3 s one exits first (its messages must not burst out either),
    then the outer. 20 Hz: drained at twice that, the listener may stall 250 ms unharmed.
    """
    topic = f"/shallow_{nesting}"
    out = tmp_path / "shallow.txt"
    _spawn_listener(faultplane, out, "shallow_listener", topic, "--depth", "10")
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "shallow_talker", "--topic",
                      topic, "--rate", "20", "--depth", "10", "--stamp"])
    faultplane.wait_for(["/shallow_listener", "/shallow_talker"], 60)
    wait_until(lambda: len(received(out)) >= 10, 30, "the stream before the block")
    with delay_messages(topic, 300 if nesting == "nested" else 1500) as outer:
        if nesting == "nested":
            with delay_messages(topic, 1200) as inner:
                wait_until(lambda: inner.read_counters().delayed >= 40, 30, "40 messages held")
            wait_until(lambda: outer.read_counters().delayed >= inner.counters.delayed + 12, 30,
                       "12 messages held by the outer delay after the inner's exit")
        else:
            wait_until(lambda: outer.read_counters().delayed >= 40, 30, "40 messages held")
        exited_at = time.time_ns()
    wait_until(lambda: [d for d in received(out) if int(d.split(":")[1]) > exited_at + 5e8],
               30, "messages published 0.5 s after the exit")
    seqs = [int(d.split(":")[0]) for d in received(out)]
    missing = sorted(set(range(seqs[0], seqs[-1] + 1)) - set(seqs))
    assert not missing, f"{len(missing)} held messages never arrived: {missing[:20]}"
    assert seqs == sorted(seqs), "held messages were reordered"
    assert outer.counters.overflowed == 0
    assert outer.counters.drained > 0, "the exit drained nothing"
    assert 0 < outer.counters.drain_s <= 3.0, outer.counters.drain_s


# ---------------------------------------------------------------------- C: salts


def test_overlapping_same_seed_drops_stay_independent(faultplane: Coordinator,
                                                      tmp_path: Path) -> None:
    """Finding C: A, B open; A closes; C opens: B and C must not share a salt."""
    graph = Graph(faultplane, tmp_path, listeners=1)
    a = drop_messages("/chatter", 0.5, seed=3)
    b = drop_messages("/chatter", 0.5, seed=3)
    c = drop_messages("/chatter", 0.5, seed=3)
    a.__enter__()
    handle_b = b.__enter__()
    a.__exit__(None, None, None)
    handle_c = c.__enter__()
    try:
        graph.run()
    finally:
        c.__exit__(None, None, None)
        b.__exit__(None, None, None)
    (got,) = graph.settle()
    assert binomial_ok(len(got), COUNT, 0.25), f"{len(got)} of {COUNT} survived (B and C " \
        f"salts {handle_b.params['salt']}, {handle_c.params['salt']})"
    # Reproducible: the same nesting gives the same salts, so the same drops.
    salts = []
    for _ in range(2):
        x, y, z = (drop_messages("/chatter", 0.5, seed=3) for _ in range(3))
        x.__enter__()
        hy = y.__enter__()
        x.__exit__(None, None, None)
        hz = z.__enter__()
        z.__exit__(None, None, None)
        y.__exit__(None, None, None)
        salts.append((hy.params["salt"], hz.params["salt"]))
    assert salts[0] == salts[1] == (handle_b.params["salt"], handle_c.params["salt"])


# ---------------------------------------------------------------------- D: failing mutators


def _explode_on_odd(msg: Any) -> Any:
    if int(msg.data.split(":")[0]) % 2:
        raise ZeroDivisionError("odd message " + msg.data)
    return msg


def test_a_mutator_error_that_arrives_after_the_removal_ack_is_raised_at_exit(
        faultplane: Coordinator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The error event and the removal ack travel separately: the event may come second.

    The exit waits for it (the final counters say there were errors) and raises it. Here
    the coordinator's control plane holds every mutator_error event until the removal
    is done, then hands them on.
    """
    graph = Graph(faultplane, tmp_path, listeners=1, count=200, rate=200)
    real_emit = faultplane.events.emit  # the run's bus: the control plane emits on it
    held: list[Event] = []

    def hold_errors(event: Event) -> None:
        if isinstance(event, MutatorError):
            held.append(event)
        else:
            real_emit(event)

    def release_after_removal(event: dict[str, Any]) -> None:
        if event.get("event") == "fault_removed":
            threading.Timer(0.2, lambda: [real_emit(e) for e in list(held)]).start()

    monkeypatch.setattr(faultplane.events, "emit", hold_errors)
    faultplane.add_event_listener(release_after_removal)
    with pytest.raises(RemoteMutatorError, match="ZeroDivisionError: odd message 1"):
        with corrupt_topic("/chatter", _explode_on_odd) as handle:
            graph.start_file.touch()
            wait_until(lambda: handle.read_counters().errors >= 1, 30, "a mutator error")
            assert not [e for e in handle.events if e.get("event") == "mutator_error"]
    assert held, "no mutator_error event was held"
    faultplane.remove_event_listener(release_after_removal)


@pytest.mark.parametrize("talker_agent", [True, False], ids=["publisher", "subscriber"])
def test_a_raising_mutator_leaves_the_node_running(faultplane: Coordinator, tmp_path: Path,
                                                   talker_agent: bool) -> None:
    """Finding D: the node survives, the failing messages are not delivered, the test hears."""
    graph = Graph(faultplane, tmp_path, listeners=1, count=200, rate=200,
                  talker_agent=talker_agent)
    victim = graph.talker if talker_agent else faultplane.children()[0]
    with corrupt_topic("/chatter", _explode_on_odd) as handle:
        assert handle.placement == ("publisher" if talker_agent else "subscriber")
        graph.run()
        wait_until(lambda: any(e.get("event") == "mutator_error" for e in handle.events), 30,
                   "the mutator error to reach the coordinator")
        with pytest.raises(RemoteMutatorError, match="ZeroDivisionError: odd message 1") as info:
            handle.counters  # noqa: B018 - any handle access raises it
        assert info.value.pid == victim.pid
        assert "in _explode_on_odd" in info.value.remote_traceback
        (got,) = graph.settle(expected=100)
        assert handle.read_counters().errors == 100  # raised once: now it reads
    assert victim.is_running(), "the node died of its mutator's exception"
    assert graph.talker.is_running()
    assert got == [str(n) for n in range(2, 201, 2)]


# ---------------------------------------------------------------------- E: latched samples


@pytest.mark.parametrize("talker_agent", [True, False], ids=["publisher", "subscriber"])
def test_a_late_subscriber_gets_the_latched_sample_at_either_placement(
        faultplane: Coordinator, tmp_path: Path, talker_agent: bool) -> None:
    """Finding E: the same drop gives the late joiner the same latched sample anywhere."""
    topic = "/latched"
    done = tmp_path / "latched.done"
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "latcher", "--topic", topic,
                      "--count", "1", "--done-file", str(done), "--transient-local",
                      "--depth", "1"], agent=talker_agent)
    if talker_agent:
        faultplane.wait_for(["/latcher"], 60)
    wait_until(done.exists, 60, "the latched sample to be published")
    wait_until(lambda: faultplane.graph.publishers(topic), 30, "the latching publisher")
    go = tmp_path / "late.go"
    out = tmp_path / "late.txt"
    with drop_messages(topic, 1.0) as handle:
        assert handle.placement == ("publisher" if talker_agent else "subscriber")
        late = _spawn_listener(faultplane, out, "late_listener", topic, "--transient-local",
                               "--start-file", str(go))

        def late_has_the_drop() -> bool:
            pids = {a.agent_id: a.pid for a in faultplane.agents()}
            return any(pids.get(agent) == late.pid and handle.fault_id in ids
                       for agent, ids in faultplane.installed_faults().items())

        wait_until(late_has_the_drop, 60, "the late listener's agent to have the drop")
        go.touch()  # it subscribes now, behind the drop
        wait_until(lambda: received(out) or handle.read_counters().dropped, 30,
                   "the latched sample to be delivered or dropped")
    assert received(out) == ["1"], (
        f"placement {handle.placement}: the late joiner got {received(out)} "
        f"(dropped: {handle.counters.dropped})")


# ---------------------------------------------------------------------- F, G: reused objects


def _add_one_to_ranges(msg: Any) -> Any:
    msg.ranges = [r + 1.0 for r in msg.ranges]
    return msg


def _rename_first_field(msg: Any) -> Any:
    msg.fields[0].name = "CORRUPT"
    return msg


def _value(msg: Any) -> Any:
    return float(msg.ranges[0]) if hasattr(msg, "ranges") else msg.fields[0].name


@pytest.mark.parametrize(("kind", "mutator", "clean", "corrupted"), [
    ("scan", _add_one_to_ranges, 5.0, 6.0),
    ("cloud", _rename_first_field, "x", "CORRUPT"),
])
def test_an_in_place_mutator_leaves_the_publishers_object_alone(
        faultplane: Coordinator, tmp_path: Path, kind: str, mutator: Callable[[Any], Any],
        clean: Any, corrupted: Any) -> None:
    """Finding F (and G's snapshot): a node that publishes one object over and over."""
    from faultplane.capture import PUBLISHED_PREFIX
    from tests.system.test_capture import read_mcap

    topic = f"/reused_{kind}"
    state_file = tmp_path / "state.json"
    faultplane.spawn([PYTHON, node_script("reusing_publisher.py"), "--type", kind, "--topic",
                      topic, "--rate", "50", "--state-file", str(state_file)])
    faultplane.wait_for(["/reusing_publisher"], 60)
    with mcap_capture(tmp_path / "reused.mcap", topics=[topic], include_published=True) as cap:
        assert cap.wait_for(topic, 5, 30)
        with corrupt_topic(topic, mutator) as corrupt:
            wait_until(lambda: corrupt.read_counters().mutated >= 20, 30, "20 mutated messages")
        after_corrupt = cap.count(topic)
        assert cap.wait_for(topic, after_corrupt + 10, 30)
        with delay_messages(topic, 100) as delay:
            wait_until(lambda: delay.read_counters().delayed >= 20, 30, "20 delayed messages")
        assert cap.wait_for(topic, cap.count(topic) + 10, 30)
    state = json.loads(state_file.read_text())
    assert state["ranges0" if kind == "scan" else "field0"] == clean, (
        f"the node's own object was changed: {state}")
    data = read_mcap(cap.path)
    seen = [(r.data.header.stamp.sec, _value(r.data)) for r in data.messages[topic]]
    values = [v for _, v in seen]
    assert set(values) <= {clean, corrupted}, f"corruption accumulated: {sorted(set(values))}"
    assert values.count(corrupted) == corrupt.counters.mutated
    assert values[-10:] == [clean] * 10, "the corruption outlived the block"
    stamps = [s for s, _ in seen]
    assert stamps == sorted(set(stamps)), "a held message changed with the reused object"
    published = [_value(r.data) for r in data.messages[PUBLISHED_PREFIX + topic]]
    assert set(published) == {clean}, "the tap recorded a corrupted object"
