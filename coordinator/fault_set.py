"""The run's active faults: their specs and mutators, generations, barriers and placement.

One ``FaultSet`` per started coordinator owns everything about the faults that are open:
what is registered (and what a reconnecting agent is served), the install and removal
barriers (an install that is refused or not acknowledged is taken back by
:meth:`FaultSet.roll_back`), counter reads, and the placement watch that moves a topic's
faults between publishers and subscribers. It is given its collaborators: the control
plane (commands and agents), the ROS graph (publishers) and an event sink.

A fault's generation grows with every move; a removal carries the generation current at
its unregistration, under the same lock as a move, so no install newer than a removal is
sent after it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from faultplane_agent import protocol, rules, schedules

from .control import AgentInfo, CommandResult, runs_python
from .errors import BarrierTimeout, FaultInstallError
from .events import Event, FaultInstalled, FaultMoved, FaultRemoved
from .faults.counters import FaultCounters
from .faults.placement import (
    PlacementWatch,
    action_placement_for,
    covered_by_count,
    covering_agents,
    hosting_agents,
    placement_for,
    service_placement_for,
    uncovered_nodes,
)

log = logging.getLogger("faultplane.fault_set")

EventSink = Callable[[Event], None]

# An install waits this long at most for a just-created publisher of a node with an agent
# to be announced (see ``FaultSet._placement_once_announced``), asking every poll.
ANNOUNCE_WAIT_S = 0.5
ANNOUNCE_POLL_S = 0.05


class FaultControl(Protocol):
    """What the fault set needs of the control plane (``ControlPlane`` has it)."""

    def command(self, kind: str, body: dict[str, Any], expected: set[str], timeout: float, *,
                also_to: set[str] | None = None) -> CommandResult: ...

    def broadcast(self, kind: str, body: dict[str, Any], timeout: float) -> CommandResult: ...

    def agent_ids(self) -> set[str]: ...

    def agents(self) -> list[AgentInfo]: ...

    def lost_agents(self) -> dict[str, AgentInfo]: ...

    def refresh_states(self, agent_ids: Iterable[str], timeout: float) -> None: ...

    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool: ...

    def set_paused(self, agent_id: str, paused: bool) -> None: ...


class Watch(Protocol):
    """A running placement watch (``PlacementWatch``): stopped at close."""

    def stop(self) -> None: ...


class GraphPublishers(Protocol):
    """What the fault set needs of the ROS graph (``GraphView`` has it; ``service_servers``
    is asked only for faults on services)."""

    def publishers(self, topic: str) -> list[dict[str, Any]]: ...

    def publisher_count(self, topic: str) -> int: ...

    def service_servers(self, service: str) -> list[dict[str, Any]]: ...

    def action_servers(self, action: str) -> list[dict[str, Any]]: ...


# The endpoints whose faults sit at their servers or clients: how to ask the graph who
# serves one, and the placement from that (``KindRules.endpoint``).
_SERVED_PLACEMENTS: dict[str, tuple[
        Callable[[GraphPublishers, str], list[dict[str, Any]]],
        Callable[[str, list[dict[str, Any]], list[AgentInfo]], str]]] = {
    "service": (lambda graph, name: graph.service_servers(name), service_placement_for),
    "action": (lambda graph, name: graph.action_servers(name), action_placement_for),
}


@dataclass
class Installed:
    """An install barrier every agent acknowledged: the acks, when it was sent and done."""

    result: CommandResult
    requested_at: float
    at: float


@dataclass
class Removed:
    """A removal barrier's outcome: the acks, the final counters, when it was done."""

    result: CommandResult
    counters: FaultCounters
    at: float


class FaultSet:
    """The active faults of one run (see the module docstring)."""

    def __init__(self, control: FaultControl, graph: GraphPublishers, emit: EventSink,
                 ack_timeout: float, *,
                 start_watch: Callable[[Callable[[], None]], Watch] = PlacementWatch) -> None:
        """``start_watch(check)`` starts what calls ``check`` periodically (the first
        install starts it; tests pass one that does not run a thread)."""
        self._control = control
        self._graph = graph
        self._emit = emit
        self.ack_timeout = ack_timeout
        self._lock = threading.RLock()
        self._active: dict[str, tuple[protocol.FaultSpec, str | None]] = {}
        # Per fault: the agents that answered its install (a rollback waits only for them).
        self._answered: dict[str, set[str]] = {}
        # Per topic: the publishers per node the graph listed at its last full read.
        self._publishers_seen: dict[str, Counter[str]] = {}
        self._start_watch = start_watch
        self._watch: Watch | None = None
        self._closed = False

    # ------------------------------------------------------------------ reads
    def active(self) -> list[protocol.FaultSpec]:
        """The registered faults (those whose blocks are open)."""
        with self._lock:
            return [spec for spec, _ in self._active.values()]

    def snapshot(self) -> tuple[list[dict[str, Any]], dict[str, str]]:
        """What a (re)connecting agent is served: the specs on the wire, the mutators."""
        with self._lock:
            faults = [spec.to_wire() for spec, _ in self._active.values()]
            mutators = {fid: blob for fid, (_, blob) in self._active.items() if blob}
        return faults, mutators

    @property
    def watching(self) -> bool:
        """True once the placement watch runs (from the first install until close)."""
        return self._watch is not None

    def placement(self, topic: str, endpoint: str = "topic", current: str | None = None,
                  kinds: Iterable[str] = ()) -> str:
        """Where the faults on ``topic`` (a service's name for ``endpoint="service"``)
        belong now (:func:`placement_for`, :func:`service_placement_for` on the live
        graph; a topic's publishers are asked for only when their count is not the one
        the agents announce and the graph listed before, :func:`covered_by_count`). With
        ``current`` (a move's question), a graph that lists no publisher (server) of it
        keeps ``current``: a discovery glitch, or every publisher gone, is no reason to
        move (a move uninstalls the faults where they act). ``kinds``: those open on the
        topic (a publisher whose agent cannot apply one is not covered)."""
        only = rules.PLACEMENTS[endpoint]
        if len(only) == 1:  # a fault on nodes sits where its nodes are: nothing to decide
            return only[0]
        connected = self._control.agents()
        # ``AgentInfo.applies``, with the kinds asked about once, not once per agent.
        python = runs_python(kinds)

        def able(agents: Iterable[AgentInfo]) -> list[AgentInfo]:
            return [a for a in agents if a.runs_python or not python]

        if endpoint in _SERVED_PLACEMENTS:
            servers_of, placement_for_servers = _SERVED_PLACEMENTS[endpoint]
            servers = servers_of(self._graph, topic)
            if current is not None and not servers:
                return current
            # A server whose agent cannot apply a kind open here (a native process, a
            # Python mutator) is not covered: the faults sit at the clients.
            placement = placement_for_servers(topic, servers, able(self._covering(connected)))
            if placement != only[0] and current is None:
                return self._placement_once_announced(
                    topic, {s["node"] for s in servers}, only[0], able,
                    lambda agents: placement_for_servers(topic, servers, agents))
            return placement
        count = self._graph.publisher_count(topic)
        if current is not None and count == 0:
            return current
        with self._lock:
            seen: Mapping[str, int] = self._publishers_seen.get(topic, {})
        # Connected agents only: a lost one's publisher may have left the graph already,
        # and a publisher without an agent that took its place would keep the count.
        if covered_by_count(topic, count, seen, able(connected)):
            return "publisher"
        publishers = self._graph.publishers(topic)
        with self._lock:
            self._publishers_seen[topic] = Counter(p["node"] for p in publishers)
        if current is not None and not publishers:
            return current
        # A publisher whose agent cannot apply a kind open here (a native process, a
        # Python mutator) is not covered: the faults sit at the subscriptions.
        covering = able(self._covering(connected))
        placement = placement_for(topic, publishers, covering)
        if placement != only[0] and current is None:
            return self._placement_once_announced(
                topic, uncovered_nodes(topic, publishers, covering), only[0], able,
                lambda agents: placement_for(topic, publishers, agents))
        return placement

    def _placement_once_announced(self, name: str, nodes: set[str], wanted: str,
                                  able: Callable[[Iterable[AgentInfo]], list[AgentInfo]],
                                  decide: Callable[[list[AgentInfo]], str]) -> str:
        """An install's placement when an endpoint the graph lists (a publisher, a
        server) is not covered: if each of the ``nodes`` in question is hosted by an
        agent able to apply the faults, their endpoint was created a moment ago and its
        announcement is on its way (the graph can list it first). Wait for it, at most
        ``ANNOUNCE_WAIT_S``, asking those agents for their state, so that the placement
        does not depend on that race: ``wanted`` once ``decide`` (on the agents then)
        says so, else (a node without an agent, or past the wait) the other placement."""
        deadline = time.monotonic() + ANNOUNCE_WAIT_S

        def covering() -> list[AgentInfo]:
            return able(self._covering(self._control.agents()))

        placement = decide(covering())
        while placement != wanted and (remaining := deadline - time.monotonic()) > 0:
            hosts = hosting_agents(nodes, covering())
            if hosts is None:
                return placement
            self._control.refresh_states({a.agent_id for a in hosts}, remaining)
            self._control.wait(lambda: decide(covering()) == wanted,
                               min(ANNOUNCE_POLL_S, max(0.0, deadline - time.monotonic())))
            placement = decide(covering())
        if placement != wanted:
            log.info("faultplane: %s: an endpoint of a node with an agent is still not "
                     "announced after %.1f s: the faults sit at the %s placement", name,
                     ANNOUNCE_WAIT_S, placement)
        return placement

    def _covering(self, connected: list[AgentInfo]) -> list[AgentInfo]:
        """``connected`` and the agents lost within the grace period (``covering_agents``)."""
        return covering_agents(connected, self._control.lost_agents().values())

    def broadcast(self, kind: str, body: dict[str, Any],
                  timeout: float | None = None) -> CommandResult:
        """Send ``kind`` to every agent known now and wait for their acks."""
        return self._control.broadcast(kind, body,
                                       self.ack_timeout if timeout is None else timeout)

    def read_counters(self, fault_id: str, timeout: float | None = None) -> FaultCounters:
        """``fault_id``'s counters, read from every agent now."""
        return FaultCounters.from_acks(fault_id,
                                       self.broadcast(protocol.CMD_COUNTERS, {}, timeout).acks)

    def installed(self, timeout: float | None = None) -> dict[str, list[str]]:
        """Which fault ids every agent has installed now: ``{agent_id: [ids]}``."""
        result = self.broadcast(protocol.CMD_COUNTERS, {}, timeout)
        if result.missing:
            raise TimeoutError(f"agents did not answer: {sorted(result.missing)}")
        return {agent: sorted(ack.get("counters", {})) for agent, ack in result.acks.items()}

    def describe_agents(self, agent_ids: set[str]) -> str:
        """``id (pid, nodes)`` of each agent, for error messages."""
        known = {a.agent_id: a for a in self._control.agents()}
        parts = []
        for agent_id in sorted(agent_ids):
            info = known.get(agent_id)
            parts.append(f"{agent_id} (pid {info.pid}, nodes {info.nodes})" if info
                         else agent_id)
        return ", ".join(parts)

    # ------------------------------------------------------------------ install
    def install(self, spec: protocol.FaultSpec, mutator_blob: str | None = None) -> Installed:
        """Place, register and install ``spec`` on every agent: the install barrier.

        Raises FaultInstallError if an agent refused, BarrierTimeout if some did not
        answer within ``ack_timeout``. Whatever the way out but the return, the caller
        takes the fault back with :meth:`roll_back` (also after an interrupt).
        """
        with self._lock:
            if self._closed:
                raise RuntimeError("the coordinator is stopped")
            on_topic = {s.kind for s, _ in self._active.values() if s.topic == spec.topic}
            spec.placement = self.placement(spec.topic, rules.endpoint_of(spec.kind),
                                            kinds=on_topic | {spec.kind})
            spec.entered_ns = time.time_ns()
            self._active[spec.fault_id] = (spec, mutator_blob)
            if self._watch is None:
                self._watch = self._start_watch(self.check_placement)
        body = {"fault": spec.to_wire(), "mutator": mutator_blob}
        requested_at = time.time()
        result = self.broadcast(protocol.CMD_INSTALL, body)
        with self._lock:
            self._answered[spec.fault_id] = set(result.acks)
        refused = {a: ack for a, ack in result.acks.items() if not ack.get("ok", False)}
        if refused:
            agent, ack = next(iter(refused.items()))
            raise FaultInstallError(
                f"{spec.kind} on {spec.topic}: agent {agent} (pid {ack.get('pid')}) "
                f"refused: {ack.get('error')}")
        if result.missing:
            raise BarrierTimeout(
                f"{spec.kind} on {spec.topic}: no ack within {self.ack_timeout} s from "
                f"{self.describe_agents(result.missing)}", sorted(result.missing))
        at = time.time()
        self._emit(FaultInstalled(
            fault_id=spec.fault_id, kind=spec.kind, topic=spec.topic,
            params=spec.public_params(), placement=spec.placement,
            agents=sorted(result.acks), requested_at=requested_at, time=at))
        return Installed(result, requested_at, at)

    def start_schedules(self, spec: protocol.FaultSpec, origin: float) -> None:
        """Tell every agent the wall time ``spec``'s schedules count from (its entry).

        Kept in the registered spec too, so an agent that (re)connects is served it.
        Raises like :meth:`install` (the caller rolls the fault back).
        """
        with self._lock:
            spec.params[schedules.SCHEDULE_ORIGIN] = origin
        result = self.broadcast(protocol.CMD_START_SCHEDULE,
                                {"fault_id": spec.fault_id, "origin": origin})
        refused = {a: ack for a, ack in result.acks.items() if not ack.get("ok", False)}
        if refused:
            agent, ack = next(iter(refused.items()))
            raise FaultInstallError(f"{spec.kind} on {spec.topic}: agent {agent} refused the "
                                    f"schedule's start: {ack.get('error')}")
        if result.missing:
            raise BarrierTimeout(
                f"{spec.kind} on {spec.topic}: schedule start not acknowledged within "
                f"{self.ack_timeout} s by {self.describe_agents(result.missing)}",
                sorted(result.missing))

    # ------------------------------------------------------------------ removal
    def _unregister(self, spec: protocol.FaultSpec) -> tuple[int, set[str] | None]:
        """Unregister ``spec``: the generation its removal carries, who answered its install.

        Under the lock a placement move holds: no install with a newer generation than
        the removal's can be sent after this.
        """
        with self._lock:
            self._active.pop(spec.fault_id, None)
            return spec.generation, self._answered.pop(spec.fault_id, None)

    def remove(self, spec: protocol.FaultSpec) -> Removed:
        """Unregister ``spec`` and remove it from every agent: the removal barrier."""
        generation, _ = self._unregister(spec)
        result = self.broadcast(protocol.CMD_REMOVE, {"fault_id": spec.fault_id,
                                                      "generation": generation})
        counters = FaultCounters.from_acks(spec.fault_id, result.acks)
        at = time.time()
        self._emit(FaultRemoved(
            fault_id=spec.fault_id, kind=spec.kind, topic=spec.topic,
            agents=sorted(result.acks), counters=counters.total, time=at))
        return Removed(result, counters, at)

    def roll_back(self, spec: protocol.FaultSpec) -> None:
        """Take back a failed install of ``spec``.

        Every known agent is sent the removal, but only those that answered the install
        (all, if it was interrupted before its answers) are waited for: the install
        already waited ``ack_timeout`` for the silent ones. Nothing is sent once the
        set is closed (the coordinator's stop removed everything).
        """
        generation, answered_install = self._unregister(spec)
        if self._closed:
            return
        known = self._control.agent_ids()
        answered = known if answered_install is None else answered_install & known
        self._control.command(protocol.CMD_REMOVE, {"fault_id": spec.fault_id,
                                                    "generation": generation},
                              answered, self.ack_timeout, also_to=known - answered)

    # ------------------------------------------------------------------ placement
    def check_placement(self) -> None:
        """Move every open fault whose topic's placement changed (a newer generation)."""
        if self._closed:
            return
        by_topic: dict[tuple[str, str], list[tuple[protocol.FaultSpec, str | None]]] = {}
        with self._lock:
            for spec, blob in self._active.values():
                endpoint = rules.endpoint_of(spec.kind)
                by_topic.setdefault((spec.topic, endpoint), []).append((spec, blob))
        for (topic, endpoint), entries in by_topic.items():
            wanted = self.placement(topic, endpoint, current=entries[0][0].placement,
                                    kinds={s.kind for s, _ in entries})
            moved = [(s, b) for s, b in entries if s.placement != wanted]
            if moved:
                log.info("faultplane: moving %d fault(s) on %s to the %ss", len(moved),
                         topic, wanted)
            for spec, blob in moved:
                self._move(spec, blob, wanted)

    def _move(self, spec: protocol.FaultSpec, blob: str | None, placement: str) -> None:
        # Atomic with a removal's unregistration (same lock): a fault whose block ended
        # is never moved (re-registered or re-installed with a newer generation).
        with self._lock:
            if spec.fault_id not in self._active:
                return
            spec.placement = placement
            spec.generation += 1
            # A message published since the entry may have been faulted at the old place.
            spec.entered_ns = 0
            body = {"fault": spec.to_wire(), "mutator": blob}
        self.broadcast(protocol.CMD_INSTALL, body)
        self._emit(FaultMoved(fault_id=spec.fault_id, topic=spec.topic,
                              placement=placement, generation=spec.generation))

    # ------------------------------------------------------------------ paused agents
    def hold_agent(self, agent_id: str) -> list[protocol.FaultSpec]:
        """Leave ``agent_id`` out of every command from now (its process is about to be
        stopped): the faults open now, for :meth:`resume_agent`."""
        with self._lock:
            self._control.set_paused(agent_id, True)
            return [spec for spec, _ in self._active.values()]

    def release_agent(self, agent_id: str) -> None:
        """Address ``agent_id`` again (after :meth:`hold_agent`), nothing else."""
        self._control.set_paused(agent_id, False)

    def resume_agent(self, agent_id: str, held: list[protocol.FaultSpec],
                     timeout: float | None = None) -> bool:
        """Address ``agent_id`` again (its process was continued) and bring it to the
        faults open now: the faults of ``held`` that ended meanwhile are removed, the open
        ones installed (what it has already is acknowledged as such). False if it did
        not answer every command."""
        self.release_agent(agent_id)  # first: no later command skips it
        wait = self.ack_timeout if timeout is None else timeout
        with self._lock:
            open_now = dict(self._active)
        commands = [(protocol.CMD_REMOVE, {"fault_id": spec.fault_id,
                                           "generation": spec.generation})
                    for spec in held if spec.fault_id not in open_now]
        commands += [(protocol.CMD_INSTALL, {"fault": spec.to_wire(), "mutator": blob})
                     for spec, blob in open_now.values()]
        answered = True
        for kind, body in commands:
            result = self._control.command(kind, body, {agent_id}, wait)
            answered = answered and agent_id in result.acks
        return answered

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        """Forget every fault and stop the watch (the coordinator's stop removes them)."""
        with self._lock:
            self._closed = True
            self._active.clear()
            self._answered.clear()
            self._publishers_seen.clear()
            watch, self._watch = self._watch, None
        if watch is not None:
            watch.stop()
