"""The fault set's logic without processes: barriers, rollback, generations, placement.

A fake control plane answers the commands as the test scripts it; the placement watch
is not a thread here: the test calls ``check_placement`` itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import pytest

from faultplane.control import AgentInfo, CommandResult
from faultplane.errors import BarrierTimeout, FaultInstallError
from faultplane.events import Event
from faultplane.fault_set import FaultSet
from faultplane.faults.placement import (
    LOST_AGENT_GRACE_S,
    covered_by_count,
    covering_agents,
    placement_for,
)
from faultplane_agent import protocol

TOPIC = "/chatter"


def publisher(node: str, topic: str = TOPIC) -> dict[str, Any]:
    return {"node": node, "topic": topic}


def agent(agent_id: str, *nodes: str, topic: str = TOPIC) -> AgentInfo:
    return AgentInfo(agent_id, pid=int(agent_id.split("-")[0]), nodes=list(nodes),
                     publishers=[publisher(n, topic) for n in nodes], has_state=True)


@dataclass
class Sent:
    kind: str
    body: dict[str, Any]
    expected: set[str]
    also_to: set[str]


@dataclass
class FakeControl:
    """Agents, and how each answers: ``answers[agent_id](kind, body)`` (None: silent)."""

    connected: list[AgentInfo] = field(default_factory=list)
    lost: dict[str, AgentInfo] = field(default_factory=dict)
    answers: dict[str, Callable[[str, dict[str, Any]], dict[str, Any] | None]] = field(
        default_factory=dict)
    sent: list[Sent] = field(default_factory=list)
    paused: set[str] = field(default_factory=set)
    # Called with the agent ids of each refresh_states (it may change ``connected``).
    on_refresh: Callable[[set[str]], None] = lambda ids: None
    refreshed: list[set[str]] = field(default_factory=list)

    def command(self, kind: str, body: dict[str, Any], expected: set[str], timeout: float, *,
                also_to: set[str] | None = None) -> CommandResult:
        expected = set(expected) - self.paused  # as ControlPlane.command
        self.sent.append(Sent(kind, body, expected, set(also_to or ()) - self.paused))
        acks = {}
        for agent_id in expected:
            answer = self.answers.get(agent_id, ok)(kind, body)
            if answer is not None:
                acks[agent_id] = dict(answer, agent=agent_id)
        return CommandResult(acks=acks, missing=expected - set(acks), lost=set())

    def broadcast(self, kind: str, body: dict[str, Any], timeout: float) -> CommandResult:
        return self.command(kind, body, self.agent_ids(), timeout)

    def agent_ids(self) -> set[str]:
        return {a.agent_id for a in self.connected}

    def agents(self) -> list[AgentInfo]:
        return list(self.connected)

    def lost_agents(self) -> dict[str, AgentInfo]:
        return dict(self.lost)

    def refresh_states(self, agent_ids: Iterable[str], timeout: float) -> None:
        self.refreshed.append(set(agent_ids))
        self.on_refresh(set(agent_ids))

    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        if predicate():
            return True
        time.sleep(timeout)  # no agent changes here but those on_refresh makes
        return predicate()

    def set_paused(self, agent_id: str, paused: bool) -> None:
        self.paused = (self.paused | {agent_id}) if paused else (self.paused - {agent_id})

    def of_kind(self, kind: str) -> list[Sent]:
        return [s for s in self.sent if s.kind == kind]


def ok(kind: str, body: dict[str, Any]) -> dict[str, Any]:
    if kind == protocol.CMD_COUNTERS:
        return {"pid": 1, "counters": {"f1": {"seen": 3, "dropped": 2}}}
    return {"ok": True, "pid": 1, "counters": {"seen": 5, "dropped": 1}}


def refuse(kind: str, body: dict[str, Any]) -> dict[str, Any]:
    if kind == protocol.CMD_INSTALL:
        return {"ok": False, "pid": 2, "error": "no such interceptor"}
    return ok(kind, body)


def silent_install(kind: str, body: dict[str, Any]) -> dict[str, Any] | None:
    return None if kind == protocol.CMD_INSTALL else ok(kind, body)


@dataclass
class FakeGraph:
    by_topic: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    endpoint_reads: list[str] = field(default_factory=list)  # publishers() calls, by topic
    servers: dict[str, list[dict[str, Any]]] = field(default_factory=dict)  # by service

    def publishers(self, topic: str) -> list[dict[str, Any]]:
        self.endpoint_reads.append(topic)
        return list(self.by_topic.get(topic, []))

    def publisher_count(self, topic: str) -> int:
        return len(self.by_topic.get(topic, []))

    def service_servers(self, service: str) -> list[dict[str, Any]]:
        return list(self.servers.get(service, []))


class FakeWatch:
    def __init__(self, check: Callable[[], None]) -> None:
        self.check = check
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True


@dataclass
class Rig:
    control: FakeControl
    graph: FakeGraph
    events: list[dict[str, Any]]
    faults: FaultSet
    watches: list[FakeWatch]


@pytest.fixture
def rig() -> Rig:
    control = FakeControl(connected=[agent("1-a", "/talker"), agent("2-b", "/listener")])
    graph = FakeGraph({TOPIC: [publisher("/talker")]})
    events: list[dict[str, Any]] = []
    watches: list[FakeWatch] = []

    def start_watch(check: Callable[[], None]) -> FakeWatch:
        watches.append(FakeWatch(check))
        return watches[-1]

    def record(event: Event) -> None:  # the timeline's JSON, less its wall-clock time
        events.append({k: v for k, v in event.to_dict().items() if k != "time"})

    faults = FaultSet(control, graph, record, 2.0, start_watch=start_watch)
    return Rig(control, graph, events, faults, watches)


def spec(fault_id: str = "f1") -> protocol.FaultSpec:
    return protocol.FaultSpec(fault_id=fault_id, kind="drop", topic=TOPIC,
                              params={"rate": 1.0, "seed": 1, "salt": 0})


# ------------------------------------------------------------------ placement_for
def test_placement_is_publisher_when_every_graph_publisher_has_an_agent() -> None:
    assert placement_for(TOPIC, [publisher("/talker")], [agent("1-a", "/talker")]) == \
        "publisher"


def test_placement_is_subscriber_when_a_publisher_has_no_agent() -> None:
    assert placement_for(TOPIC, [publisher("/talker"), publisher("/bare")],
                         [agent("1-a", "/talker")]) == "subscriber"


def test_placement_counts_publishers_per_node() -> None:
    # Two publishers of one node on the topic, an agent announcing one: not covered.
    two = [publisher("/talker"), publisher("/talker")]
    assert placement_for(TOPIC, two, [agent("1-a", "/talker")]) == "subscriber"
    assert placement_for(TOPIC, two, [agent("1-a", "/talker", "/talker")]) == "publisher"


def test_placement_ignores_an_agents_publishers_on_other_topics() -> None:
    assert placement_for(TOPIC, [publisher("/talker")],
                         [agent("1-a", "/talker", topic="/other")]) == "subscriber"


def test_a_publisher_whose_agent_cannot_apply_an_open_kind_is_not_covered(rig: Rig) -> None:
    native = agent("3-c", "/lidar")
    native.runs_python = False
    assert native.applies({"drop", "delay", "corrupt_fields"})
    assert not native.applies({"drop", "corrupt"})  # a mutator runs Python
    assert agent("2-b", "/talker").applies({"corrupt"})  # a Python agent: every kind
    rig.control.connected.append(native)
    rig.graph.by_topic[TOPIC] = [publisher("/talker"), publisher("/lidar")]
    assert rig.faults.placement(TOPIC, kinds={"drop"}) == "publisher"
    assert rig.faults.placement(TOPIC, kinds={"drop", "corrupt"}) == "subscriber"


def test_an_install_waits_for_the_announcement_of_a_hosted_nodes_new_publisher(
        rig: Rig) -> None:
    # The graph lists /talker's second publisher before its agent announces it: the
    # install asks that agent for its state rather than placing at the subscribers.
    rig.graph.by_topic[TOPIC] = [publisher("/talker"), publisher("/talker")]

    def announce(ids: set[str]) -> None:
        if len(rig.control.refreshed) == 2:  # on the second ask
            rig.control.connected[0] = agent("1-a", "/talker", "/talker")

    rig.control.on_refresh = announce
    rig.faults.install(spec())
    assert rig.faults.active()[0].placement == "publisher"
    assert rig.control.refreshed == [{"1-a"}, {"1-a"}]


def test_an_install_does_not_wait_for_a_publisher_of_a_node_without_an_agent(
        rig: Rig) -> None:
    rig.graph.by_topic[TOPIC] = [publisher("/talker"), publisher("/bare")]
    rig.faults.install(spec())
    assert rig.faults.active()[0].placement == "subscriber"
    assert rig.control.refreshed == []


def test_an_install_waits_for_an_announcement_a_bounded_time(
        rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    # A node of the agent's with a publisher it never announces (another process of the
    # same name): the install places at the subscribers once the wait is over.
    monkeypatch.setattr("faultplane.fault_set.ANNOUNCE_WAIT_S", 0.2)
    rig.graph.by_topic[TOPIC] = [publisher("/talker"), publisher("/talker")]
    started = time.monotonic()
    rig.faults.install(spec())
    assert rig.faults.active()[0].placement == "subscriber"
    assert 0.2 <= time.monotonic() - started < 2.0
    assert rig.control.refreshed and all(r == {"1-a"} for r in rig.control.refreshed)


def test_a_service_fault_waits_for_the_announcement_of_a_hosted_nodes_new_server(
        rig: Rig) -> None:
    rig.control.connected.append(agent("3-c", "/server"))
    rig.graph.servers["/add"] = [{"node": "/server"}]

    def announce(ids: set[str]) -> None:
        rig.control.connected[-1].services = [{"service": "/add", "role": "server",
                                               "node": "/server"}]

    rig.control.on_refresh = announce
    assert rig.faults.placement("/add", "service", kinds={"drop_requests"}) == "server"
    assert rig.control.refreshed == [{"3-c"}]
    rig.graph.servers["/other"] = [{"node": "/elsewhere"}]  # no agent hosts it: no wait
    assert rig.faults.placement("/other", "service", kinds={"drop_requests"}) == "client"
    assert rig.control.refreshed == [{"3-c"}]


def test_an_interrupt_in_the_announcement_wait_installs_nothing(rig: Rig) -> None:
    # Ctrl-C while the install waits for an announcement: nothing registered, nothing
    # sent, and the caller's roll-back leaves no fault anywhere.
    rig.graph.by_topic[TOPIC] = [publisher("/talker"), publisher("/talker")]

    def interrupt(ids: set[str]) -> None:
        raise KeyboardInterrupt

    rig.control.on_refresh = interrupt
    fault = spec()
    with pytest.raises(KeyboardInterrupt):
        rig.faults.install(fault)
    assert rig.faults.active() == [] and rig.control.of_kind(protocol.CMD_INSTALL) == []
    rig.faults.roll_back(fault)
    assert rig.faults.active() == []


def test_a_placement_move_does_not_wait_for_announcements(rig: Rig) -> None:
    rig.faults.install(spec())
    rig.graph.by_topic[TOPIC] = [publisher("/talker"), publisher("/talker")]
    rig.faults.check_placement()
    assert rig.faults.active()[0].placement == "subscriber"
    assert rig.control.refreshed == []


def test_placement_without_graph_publishers_is_publisher() -> None:
    assert placement_for(TOPIC, [], []) == "publisher"


def test_covered_by_count_needs_the_announced_count_and_every_announced_one_listed() -> None:
    agents = [agent("1-a", "/talker", "/talker"), agent("2-b", "/other", topic="/other")]
    listed = {"/talker": 2}
    assert covered_by_count(TOPIC, 2, listed, agents)
    assert not covered_by_count(TOPIC, 3, listed, agents), "a publisher without an agent"
    assert not covered_by_count(TOPIC, 1, listed, agents), "one fewer in the graph"
    # As many as announced, but one announced was never listed (another host, not
    # discovered yet): the second one counted may be a publisher without an agent.
    assert not covered_by_count(TOPIC, 2, {"/talker": 1, "/bare": 1}, agents)
    assert not covered_by_count(TOPIC, 2, {}, agents)
    assert covered_by_count(TOPIC, 0, {}, [])


def test_recently_lost_agents_still_cover_their_publishers() -> None:
    lost = agent("1-a", "/talker")
    lost.lost_at = 100.0
    assert covering_agents([], [lost], now=100.0 + LOST_AGENT_GRACE_S - 0.1) == [lost]
    assert covering_agents([], [lost], now=100.0 + LOST_AGENT_GRACE_S + 0.1) == []


# ------------------------------------------------------------------ install barrier
def test_install_registers_places_and_acknowledges(rig: Rig) -> None:
    fault = spec()
    installed = rig.faults.install(fault)
    assert set(installed.result.acks) == {"1-a", "2-b"}
    assert fault.placement == "publisher"
    assert rig.faults.active() == [fault]
    assert rig.faults.snapshot() == ([fault.to_wire()], {})
    (sent,) = rig.control.of_kind(protocol.CMD_INSTALL)
    assert sent.expected == {"1-a", "2-b"} and sent.body["fault"] == fault.to_wire()
    assert [e["event"] for e in rig.events] == ["fault_installed"]
    assert rig.events[0]["agents"] == ["1-a", "2-b"]
    assert len(rig.watches) == 1, "the first install starts the placement watch"


def test_install_serves_mutators_in_the_snapshot(rig: Rig) -> None:
    rig.faults.install(spec(), "BLOB")
    assert rig.faults.snapshot()[1] == {"f1": "BLOB"}


def test_refused_install_raises_and_the_rollback_waits_for_who_answered(rig: Rig) -> None:
    rig.control.answers["2-b"] = refuse
    fault = spec()
    with pytest.raises(FaultInstallError, match=r"agent 2-b \(pid 2\) refused: no such"):
        rig.faults.install(fault)
    rig.faults.roll_back(fault)
    assert rig.faults.active() == [] and rig.faults.snapshot() == ([], {})
    (removal,) = rig.control.of_kind(protocol.CMD_REMOVE)
    assert removal.expected == {"1-a", "2-b"} and removal.also_to == set()
    assert removal.body == {"fault_id": "f1", "generation": 0}
    assert not [e for e in rig.events if e["event"] == "fault_installed"]


def test_install_timeout_rolls_back_without_waiting_for_the_silent(rig: Rig) -> None:
    rig.control.answers["2-b"] = silent_install
    fault = spec()
    with pytest.raises(BarrierTimeout) as info:
        rig.faults.install(fault)
    assert info.value.missing == ["2-b"]
    assert "/listener" in str(info.value), "the silent agent's nodes are named"
    rig.faults.roll_back(fault)
    (removal,) = rig.control.of_kind(protocol.CMD_REMOVE)
    # The install already waited ack_timeout for 2-b: it is sent the removal, not awaited.
    assert removal.expected == {"1-a"} and removal.also_to == {"2-b"}
    assert rig.faults.active() == []


def test_rollback_of_an_interrupted_install_waits_for_every_agent(rig: Rig) -> None:
    fault = spec()

    def interrupted(kind: str, body: dict[str, Any]) -> dict[str, Any] | None:
        raise KeyboardInterrupt

    rig.control.answers["1-a"] = interrupted
    with pytest.raises(KeyboardInterrupt):
        rig.faults.install(fault)
    rig.control.answers.clear()
    rig.faults.roll_back(fault)
    (removal,) = rig.control.of_kind(protocol.CMD_REMOVE)
    assert removal.expected == {"1-a", "2-b"} and removal.also_to == set()


def test_nothing_is_sent_once_closed(rig: Rig) -> None:
    fault = spec()
    rig.faults.install(fault)
    rig.faults.close()
    assert rig.watches[0].stopped
    assert rig.faults.active() == []
    sent = len(rig.control.sent)
    rig.faults.roll_back(fault)
    rig.faults.check_placement()
    assert len(rig.control.sent) == sent
    with pytest.raises(RuntimeError, match="stopped"):
        rig.faults.install(spec("f2"))


# ------------------------------------------------------------------ removal, counters
def test_remove_unregisters_and_returns_the_final_counters(rig: Rig) -> None:
    fault = spec()
    rig.faults.install(fault)
    removed = rig.faults.remove(fault)
    assert rig.faults.active() == []
    assert removed.counters.seen == 10 and removed.counters.dropped == 2
    (removal,) = rig.control.of_kind(protocol.CMD_REMOVE)
    assert removal.expected == {"1-a", "2-b"}
    assert rig.events[-1]["event"] == "fault_removed"
    assert rig.events[-1]["counters"]["seen"] == 10


def test_read_counters_asks_every_agent(rig: Rig) -> None:
    rig.faults.install(spec())
    counters = rig.faults.read_counters("f1")
    assert counters.seen == 6 and counters.dropped == 4
    assert rig.control.of_kind(protocol.CMD_COUNTERS)[-1].expected == {"1-a", "2-b"}


# ------------------------------------------------------------------ placement moves
def test_a_bare_publisher_moves_the_fault_with_a_newer_generation(rig: Rig) -> None:
    fault = spec()
    rig.faults.install(fault)
    rig.faults.check_placement()
    assert len(rig.control.of_kind(protocol.CMD_INSTALL)) == 1, "nothing to move yet"
    rig.graph.by_topic[TOPIC].append(publisher("/bare"))
    rig.faults.check_placement()
    move = rig.control.of_kind(protocol.CMD_INSTALL)[-1]
    assert move.body["fault"]["placement"] == "subscriber"
    assert move.body["fault"]["generation"] == 1
    assert rig.events[-1] == {"event": "fault_moved", "fault_id": "f1", "topic": TOPIC,
                              "placement": "subscriber", "generation": 1}
    assert rig.faults.snapshot()[0][0]["generation"] == 1
    # Its removal carries the generation of the move.
    rig.faults.remove(fault)
    assert rig.control.of_kind(protocol.CMD_REMOVE)[-1].body["generation"] == 1


def test_the_graph_is_asked_for_publishers_only_when_the_counts_change(rig: Rig) -> None:
    # Once the graph listed every announced publisher, the same count needs no endpoint
    # read (rclpy builds an object with its QoS per publisher, most of an entry).
    rig.control.connected = [agent("1-a", "/talker"), agent("2-b")]
    fault = spec()
    rig.faults.install(fault)
    assert fault.placement == "publisher" and rig.graph.endpoint_reads == [TOPIC]
    rig.faults.check_placement()
    rig.faults.remove(fault)
    rig.faults.install(spec("f2"))
    assert rig.graph.endpoint_reads == [TOPIC], "the count did not change"
    # One publisher more than announced: the graph is asked who it is, and it moves.
    rig.graph.by_topic[TOPIC].append(publisher("/bare"))
    rig.faults.check_placement()
    assert rig.graph.endpoint_reads == [TOPIC, TOPIC]
    assert rig.faults.active()[0].placement == "subscriber"


def test_a_bare_publisher_in_the_place_of_a_lost_agents_is_not_covered_by_count(
        rig: Rig) -> None:
    # The count is the same as at the last read, but the agent that announced the
    # publisher then is lost (still covering for a moment) and its publisher gone from
    # the graph: the publisher counted now is one without an agent.
    rig.control.connected = [agent("1-a", "/talker"), agent("2-b")]
    rig.faults.install(spec())
    rig.faults.remove(rig.faults.active()[0])
    lost = rig.control.connected.pop(0)
    lost.lost_at = time.monotonic()
    rig.control.lost = {lost.agent_id: lost}
    rig.graph.by_topic[TOPIC] = [publisher("/bare")]
    fault = spec("f2")
    rig.faults.install(fault)
    assert fault.placement == "subscriber"


def test_a_graph_listing_no_publisher_moves_nothing(rig: Rig) -> None:
    # At subscriber placement (a bare publisher), the graph briefly lists no publisher of
    # the topic (a discovery glitch): moving to the publishers would leave the bare
    # publisher's messages unfaulted until the move back.
    rig.graph.by_topic[TOPIC].append(publisher("/bare"))
    fault = spec()
    rig.faults.install(fault)
    assert fault.placement == "subscriber"
    listed = rig.graph.by_topic.pop(TOPIC)
    rig.faults.check_placement()
    assert fault.placement == "subscriber" and fault.generation == 0
    assert not [e for e in rig.events if e["event"] == "fault_moved"]
    # Listed again, and covered now (the bare publisher got an agent): it moves.
    rig.graph.by_topic[TOPIC] = [p for p in listed if p["node"] != "/bare"]
    rig.faults.check_placement()
    assert fault.placement == "publisher" and fault.generation == 1


def test_a_fault_removed_while_the_watch_decides_is_never_moved(rig: Rig) -> None:
    fault = spec()
    rig.faults.install(fault)
    real = rig.graph.publishers

    def removed_meanwhile(topic: str) -> list[dict[str, Any]]:
        # The watch has read the active faults; the block's removal runs now.
        rig.graph.publishers = real  # type: ignore[method-assign]
        rig.faults.remove(fault)
        return [*real(topic), publisher("/bare")]

    rig.graph.publishers = removed_meanwhile  # type: ignore[method-assign]
    installs = len(rig.control.of_kind(protocol.CMD_INSTALL))
    rig.faults.check_placement()
    assert len(rig.control.of_kind(protocol.CMD_INSTALL)) == installs, "moved after removal"
    assert fault.generation == 0 and rig.faults.active() == []
    assert not [e for e in rig.events if e["event"] == "fault_moved"]


def test_a_held_agent_is_left_out_and_resumed_to_the_faults_open_then(rig: Rig) -> None:
    ended, opened = spec("f1"), spec("f2")
    rig.faults.install(ended)
    held = rig.faults.hold_agent("1-a")
    rig.faults.remove(ended)
    rig.faults.install(opened)
    assert all("1-a" not in s.expected | s.also_to for s in rig.control.sent[1:])
    rig.control.sent.clear()
    assert rig.faults.resume_agent("1-a", held)
    sent = [(s.kind, s.expected) for s in rig.control.sent]
    assert sent == [(protocol.CMD_REMOVE, {"1-a"}), (protocol.CMD_INSTALL, {"1-a"})]
    assert rig.control.sent[0].body["fault_id"] == ended.fault_id
    assert rig.control.sent[1].body["fault"]["fault_id"] == opened.fault_id
    rig.faults.remove(opened)
    assert "1-a" in rig.control.sent[-1].expected  # addressed again


def test_a_schedules_origin_is_broadcast_and_kept_for_reconnecting_agents(rig: Rig) -> None:
    scheduled = spec()
    scheduled.params["rate"] = {"schedule": "ramp", "start": 0.0, "end": 1.0, "over_s": 2.0}
    installed = rig.faults.install(scheduled)
    rig.faults.start_schedules(scheduled, installed.at)
    (sent,) = rig.control.of_kind(protocol.CMD_START_SCHEDULE)
    assert sent.body == {"fault_id": "f1", "origin": installed.at}
    assert sent.expected == {"1-a", "2-b"}
    faults, _ = rig.faults.snapshot()
    assert faults[0]["params"]["schedule_origin"] == installed.at
    assert "schedule_origin" not in scheduled.public_params()


def test_a_refused_or_unanswered_schedule_start_fails_the_entry(rig: Rig) -> None:
    def refuse_start(kind: str, body: dict[str, Any]) -> dict[str, Any] | None:
        if kind == protocol.CMD_START_SCHEDULE:
            return {"ok": False, "pid": 2, "error": "no"}
        return ok(kind, body)

    rig.control.answers["2-b"] = refuse_start
    installed = rig.faults.install(spec())
    with pytest.raises(FaultInstallError, match="refused the schedule's start"):
        rig.faults.start_schedules(spec(), installed.at)
    rig.control.answers["2-b"] = lambda kind, body: None
    with pytest.raises(BarrierTimeout, match="schedule start not acknowledged"):
        rig.faults.start_schedules(spec(), installed.at)
