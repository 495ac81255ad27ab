"""The event list (faultplane.events): docs, JSON and the bus, without processes."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from faultplane import capture, events
from faultplane.events import (
    EVENT_NAMES,
    EVENT_TYPES,
    AgentLost,
    CaptureStopped,
    DelayOverflow,
    Event,
    EventBus,
    MutatorError,
    NodeRespawn,
    UnlistedAgentEvent,
    agent_event,
    event_fields,
)

DOCS = Path(__file__).resolve().parents[1] / "docs"


def capture_md_event_table() -> dict[str, str]:
    """docs/capture.md's timeline table: event name -> its row's fields cell."""
    text = (DOCS / "capture.md").read_text()
    section = text.split("### The timeline: `/faultplane/events`", 1)[1]
    rows: dict[str, str] = {}
    for line in section.splitlines():
        if not line.startswith("| `"):
            if rows:
                break
            continue
        names, fields = line.split("|")[1:3]
        if names.strip() == "`event`":  # the header
            continue
        for name in re.findall(r"`([a-z_]+)`", names):
            rows[name] = fields
    return rows


def test_the_capture_docs_table_lists_every_event_in_order() -> None:
    assert tuple(capture_md_event_table()) == EVENT_NAMES


@pytest.mark.parametrize("cls", EVENT_TYPES, ids=lambda cls: cls.NAME)
def test_the_capture_docs_table_names_every_field(cls: type[Event]) -> None:
    row = capture_md_event_table()[cls.NAME]
    documented = set(re.findall(r"`([a-z_]+)`", row))
    assert set(event_fields(cls)) <= documented, \
        f"{cls.NAME}: fields {sorted(set(event_fields(cls)) - documented)} not in the docs"


def test_kill_node_docs_list_the_node_events_fields() -> None:
    text = (DOCS / "kill_node.md").read_text().split("## Timeline events", 1)[1]
    items = text.split("\n- ")  # the list, one item each (the first is the intro)
    for cls in (events.NodeKill, events.NodeExit, events.NodeRespawn):
        line = next(item for item in items if item.startswith(f"`{cls.NAME}`"))
        assert set(event_fields(cls)) <= set(re.findall(r"`([a-z_]+)`", line)), cls.NAME


def test_names_are_unique_and_every_event_says_who_emits_it() -> None:
    assert len(set(EVENT_NAMES)) == len(EVENT_NAMES)
    assert all(cls.EMITTER for cls in EVENT_TYPES)


def test_the_timeline_schema_names_every_event() -> None:
    described = capture.EVENT_JSON_SCHEMA["properties"]["event"]["description"]
    assert all(name in described for name in EVENT_NAMES)


def test_the_json_is_the_event_its_fields_and_time() -> None:
    lost = AgentLost(agent="1-a", pid=1, nodes=["/n"], topics=["/t"], time=2.5)
    assert lost.to_dict() == {"event": "agent_lost", "agent": "1-a", "pid": 1,
                              "nodes": ["/n"], "topics": ["/t"], "time": 2.5}


def test_optional_fields_are_left_out_when_unknown() -> None:
    respawn = NodeRespawn(name="/n", old_pid=3, latency=0.5, evidence="child",
                          visibility="graph", time=1.0)
    assert "pid" not in respawn.to_dict()
    assert NodeRespawn(name="/n", old_pid=3, latency=0.5, evidence="child",
                       visibility="graph", pid=4, time=1.0).to_dict()["pid"] == 4
    stopped = CaptureStopped(counts={}, time=1.0)
    assert stopped.to_dict() == {"event": "capture_stopped", "counts": {}, "time": 1.0}
    assert CaptureStopped(counts={}, exception="E: x").to_dict()["exception"] == "E: x"


def test_the_json_shares_mutable_values() -> None:
    """capture_stopped's counts are filled in after it is recorded."""
    counts: dict[str, int] = {}
    record = CaptureStopped(counts=counts).to_dict()
    counts["/t"] = 1
    assert record["counts"] == {"/t": 1}


def test_an_agent_event_keeps_what_the_agent_sent() -> None:
    body: dict[str, Any] = {"event": "mutator_error", "topic": "/t", "fault_id": "f",
                            "count": 2, "error": "E: x", "traceback": "tb", "agent": "1-a",
                            "pid": 1, "newer": True}
    event = agent_event(body)
    assert isinstance(event, MutatorError) and event.count == 2
    assert {k: v for k, v in event.to_dict().items() if k != "time"} == body
    assert isinstance(agent_event({"event": "delay_overflow", "topic": "/t",
                                   "fault_id": "f", "agent": "1-a", "pid": 1}),
                      DelayOverflow)


def test_an_unlisted_agent_event_is_recorded_as_it_came() -> None:
    event = agent_event({"event": "clock_skew", "agent": "1-a", "pid": 1, "ms": 3,
                         "time": 4.0})
    assert isinstance(event, UnlistedAgentEvent)
    assert event.to_dict() == {"event": "clock_skew", "agent": "1-a", "pid": 1, "ms": 3,
                               "time": 4.0}


def test_the_bus_calls_every_subscriber_even_after_one_raised() -> None:
    bus, seen = EventBus(), list[Event]()

    def broken(event: Event) -> None:
        raise RuntimeError("a broken observer")

    bus.subscribe(broken)
    bus.subscribe(seen.append)
    event = CaptureStopped(counts={})
    bus.emit(event)
    assert seen == [event]
    bus.unsubscribe(seen.append)
    bus.unsubscribe(seen.append)  # not subscribed any more: ignored
    bus.emit(event)
    assert seen == [event]


def test_the_capture_timeline_numbers_fills_in_and_ends_at_capture_stopped() -> None:
    from faultplane.capture.handle import Capture
    from faultplane.capture.timeline import Timeline

    cap = Capture(Path("unused.mcap"), "session", None)
    queued: list[tuple[Any, ...]] = []
    timeline = Timeline(cap, queued.append)
    timeline.record(events.FaultInstalled(
        fault_id="f", kind="drop", topic="/t", params={"rate": 0.5, "seed": 7},
        placement="publisher", agents=["1-a"], requested_at=1.0, time=2.0))
    timeline.record(events.FaultRemoved(fault_id="f", kind="drop", topic="/t",
                                        agents=["1-a"], counters={"seen": 3}, time=3.0))
    timeline.record(CaptureStopped(counts={}, time=4.0))
    timeline.record(AgentLost(agent="1-a", pid=1, nodes=[], topics=[]))  # too late
    assert [record for _, record in queued] == cap.events
    assert [(e["event"], e["seq"]) for e in cap.events] == [
        ("fault_installed", 1), ("fault_removed", 2), ("capture_stopped", 3)]
    removed = cap.events[1]
    assert removed["params"] == {"rate": 0.5, "seed": 7} and removed["seed"] == 7
    assert removed["placement"] == "publisher"
    assert cap.seeds == [7]


def test_capture_info_describes_only_listed_events() -> None:
    from faultplane.capture_inspect import EVENT_DESCRIPTIONS

    assert set(EVENT_DESCRIPTIONS) <= set(EVENT_NAMES)
