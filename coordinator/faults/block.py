"""The shared fault block: install barrier, acks, removal, and the handle bound by ``as``.

Entry returns only after every connected agent acknowledged the install; exit returns
only after every agent still connected acknowledged the removal. Entry is a transaction:
any way out of it but its return (a refusal, a missing ack, KeyboardInterrupt, SystemExit,
a test timeout) rolls the fault back everywhere before the error propagates, so a failed
entry leaves nothing installed. The removals (exit, rollback) run to their end even if a
Ctrl-C arrives meanwhile (it is raised after them).
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

from faultplane_agent import protocol
from faultplane_agent.chain import (
    MAX_CORRUPT_PER_TOPIC,
    MAX_DROP_DELAY_PER_TOPIC,
    FaultLimitError,
)

from ..control import CommandResult
from ..coordinator import Coordinator, resolve_coordinator
from ..errors import BarrierTimeout, FaultInstallError, RemoteMutatorError
from ..events import AgentLost, Event, FaultInstalled, FaultRemoved, MutatorError
from ..interrupts import run_to_completion
from .placement import placement_for

log = logging.getLogger("faultplane.faults")

COUNTER_NAMES = ("seen", "dropped", "mutated", "delayed", "overflowed", "errors", "drained")
# How long a block's entry waits for a topic nobody uses yet to appear (then ValueError).
UNKNOWN_TOPIC_GRACE_S = 1.0


@dataclass
class FaultCounters:
    """Counters of one fault: ``total`` over all agents, and per process (by pid).

    ``drained`` counts the messages a delay still held at exit (released paced);
    ``drain_s`` is the longest such drain of one process (0 while the block is open).
    """

    total: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTER_NAMES, 0))
    per_process: dict[int, dict[str, int]] = field(default_factory=dict)
    drain_s: float = 0.0

    def __getattr__(self, name: str) -> int:
        if name in COUNTER_NAMES:
            return self.total.get(name, 0)
        raise AttributeError(name)

    @classmethod
    def from_acks(cls, fault_id: str, acks: dict[str, dict[str, Any]]) -> FaultCounters:
        out = cls()
        for ack in acks.values():
            out.drain_s = max(out.drain_s, float(ack.get("drain_s", 0.0)))
            counters = ack.get("counters", {})
            if fault_id in counters and isinstance(counters[fault_id], dict):
                counters = counters[fault_id]
            if not isinstance(counters, dict) or not counters:
                continue
            pid = int(ack.get("pid", 0))
            row = out.per_process.setdefault(pid, dict.fromkeys(COUNTER_NAMES, 0))
            for name in COUNTER_NAMES:
                value = int(counters.get(name, 0))
                row[name] += value
                out.total[name] += value
        return out


class FaultHandle:
    """What ``with drop_messages(...) as handle:`` binds.

    ``counters`` is live while the block is open (it asks every agent) and final after
    exit. ``agents`` are the agents that acknowledged the install, ``lost_agents`` those
    that disappeared while the block was open. Once a mutator error has reached the
    coordinator, the next ``counters``, ``placement``, ``active`` or ``check()`` raises
    ``RemoteMutatorError`` (once per block; else the exit raises it).
    """

    def __init__(self, block: FaultBlock) -> None:
        self._block = block
        self.fault_id = block.spec.fault_id
        self.kind = block.spec.kind
        self.topic = block.spec.topic
        self.seed: int | None = block.spec.params.get("seed")
        self.agents: list[dict[str, Any]] = []
        self.lost_agents: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.installed_at: float | None = None
        self.removed_at: float | None = None
        self._final: FaultCounters | None = None

    @property
    def params(self) -> dict[str, Any]:
        """The fault's parameters as sent (a copy; a drop's ``salt`` is set at entry)."""
        return dict(self._block.spec.params)

    @property
    def placement(self) -> str:
        """Where the fault sits now: ``publisher`` or ``subscriber``."""
        self.check()
        return self._block.spec.placement

    @property
    def active(self) -> bool:
        self.check()
        return self._open()

    def _open(self) -> bool:
        return self.installed_at is not None and self.removed_at is None

    def check(self) -> None:
        """Raise ``RemoteMutatorError`` if a mutator failed in a node (once per block)."""
        final = self._final.total.get("errors", 0) if self._final is not None else 0
        error = self._block.take_mutator_error(final)
        if error is not None:
            raise error

    @property
    def counters(self) -> FaultCounters:
        self.check()
        if self._final is not None or not self._open():
            return self._final or FaultCounters()
        coord = self._block.coordinator
        result = coord.control.command(protocol.CMD_COUNTERS, {}, coord.control.agent_ids(),
                                       coord.ack_timeout)
        return FaultCounters.from_acks(self.fault_id, result.acks)

    def __repr__(self) -> str:
        return (f"<FaultHandle {self.kind} {self.topic} {self.params} "
                f"placement={self._block.spec.placement} active={self._open()}>")


class FaultBlock:
    """A topic fault as a ``with`` block (what drop/delay/corrupt return)."""

    def __init__(self, kind: str, topic: str, params: dict[str, Any], *,
                 coordinator: Coordinator | None, nodes: list[str] | None,
                 pids: list[int] | None, mutator_blob: str | None = None) -> None:
        self.kind = kind
        self._requested_coordinator = coordinator
        self.spec = protocol.FaultSpec(
            fault_id=secrets.token_hex(8), kind=kind, topic=topic, params=params,
            target_nodes=list(nodes or []), target_pids=list(pids or []))
        self.mutator_blob = mutator_blob
        self.handle = FaultHandle(self)
        self._entered = False
        self._errors: list[dict[str, Any]] = []
        self._error_raised = False
        self._install_answered: set[str] | None = None  # agents that answered the install
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ entry
    def __enter__(self) -> FaultHandle:
        if self._entered:
            raise RuntimeError("a fault block can be entered only once")
        self._entered = True
        coord = self.coordinator = resolve_coordinator(self._requested_coordinator)
        self._check_known_topic(coord)
        self._check_limits(coord)
        self.spec.placement = placement_for(coord, self.spec.topic)
        # From here on the fault exists somewhere. Entry is a transaction: every way out
        # but the return (a refusal, a missing ack, KeyboardInterrupt, SystemExit, a test
        # timeout raised in this thread) takes it back everywhere before it propagates.
        try:
            return self._install(coord)
        except BaseException:
            self._roll_back(coord)
            raise

    def _install(self, coord: Coordinator) -> FaultHandle:
        coord.events.subscribe(self._on_event)
        coord._register_fault(self.spec, self.mutator_blob)
        coord._ensure_placement_watch()
        body = {"fault": self.spec.to_wire(), "mutator": self.mutator_blob}
        started = time.time()
        result = coord.control.command(protocol.CMD_INSTALL, body, coord.control.agent_ids(),
                                       coord.ack_timeout)
        refused = {a: ack for a, ack in result.acks.items() if not ack.get("ok", False)}
        # The rollback waits only for these: the entry already waited for the silent ones.
        self._install_answered = set(result.acks)
        if refused:
            agent, ack = next(iter(refused.items()))
            raise FaultInstallError(
                f"{self.kind} on {self.spec.topic}: agent {agent} (pid {ack.get('pid')}) "
                f"refused: {ack.get('error')}")
        if result.missing:
            raise BarrierTimeout(
                f"{self.kind} on {self.spec.topic}: no ack within {coord.ack_timeout} s from "
                f"{self._describe_agents(coord, result.missing)}", sorted(result.missing))
        self.handle.agents = [{"agent": a, "pid": ack.get("pid"),
                               "publishers": ack.get("publishers", 0),
                               "subscriptions": ack.get("subscriptions", 0)}
                              for a, ack in sorted(result.acks.items())]
        self.handle.installed_at = time.time()
        coord.events.emit(FaultInstalled(
            fault_id=self.spec.fault_id, kind=self.kind, topic=self.spec.topic,
            params=self.spec.public_params(), placement=self.spec.placement,
            agents=[a["agent"] for a in self.handle.agents], requested_at=started,
            time=self.handle.installed_at))
        return self.handle

    def _check_known_topic(self, coord: Coordinator) -> None:
        """ValueError if no node (on the ROS graph or in an agent) uses the topic.

        A typo in a topic name would otherwise fault nothing, silently. Endpoints created
        just before the block get ``UNKNOWN_TOPIC_GRACE_S`` to be discovered.
        """
        topic = self.spec.topic
        deadline = time.monotonic() + UNKNOWN_TOPIC_GRACE_S
        while True:
            known = set(coord.graph.topics()) | {t for a in coord.agents() for t in a.topics()}
            if topic in known:
                return
            if time.monotonic() >= deadline:
                break
            time.sleep(0.05)  # graph discovery has no change notification here
        listed = sorted(known)
        more = f", ... ({len(listed) - 20} more)" if len(listed) > 20 else ""
        raise ValueError(f"topic {topic!r} is unknown: no node on the ROS graph or in an agent "
                         f"publishes or subscribes to it (known: "
                         f"{', '.join(listed[:20]) or 'none'}{more})")

    def _check_limits(self, coord: Coordinator) -> None:
        same_topic = [s for s in coord.active_faults() if s.topic == self.spec.topic]
        count = sum(1 for s in same_topic if s.kind == self.kind) + 1
        limit = MAX_CORRUPT_PER_TOPIC if self.kind == "corrupt" else MAX_DROP_DELAY_PER_TOPIC
        if count > limit:
            raise FaultLimitError(f"{count} concurrent {self.kind} blocks on "
                                  f"{self.spec.topic}: at most {limit} are allowed")
        self.check_against(same_topic)

    def check_against(self, same_topic: list[protocol.FaultSpec]) -> None:
        """Kind-specific checks against the faults already open on the topic."""

    def _describe_agents(self, coord: Coordinator, agent_ids: set[str]) -> str:
        known = {a.agent_id: a for a in coord.agents()}
        parts = []
        for agent_id in sorted(agent_ids):
            info = known.get(agent_id)
            parts.append(f"{agent_id} (pid {info.pid}, nodes {info.nodes})" if info
                         else agent_id)
        return ", ".join(parts)

    def _unregister(self, coord: Coordinator) -> int:
        """Unregister the fault; the generation its removal must carry.

        Under the coordinator's fault lock, as a placement move is: no install with a
        newer generation than the removal's can be sent after this.
        """
        with coord._faults_lock:
            coord._unregister_fault(self.spec.fault_id)
            return self.spec.generation

    def _roll_back(self, coord: Coordinator) -> None:
        """Take a failed entry's fault back everywhere; never raises over the entry's error.

        Every known agent is sent the removal, but only those that answered the install
        (all, if it was interrupted before its answers) are waited for: the entry already
        waited ``ack_timeout`` for the silent ones. A second interrupt meanwhile waits for
        the removal and is raised after it.
        """
        def remove() -> None:
            generation = self._unregister(coord)
            coord.events.unsubscribe(self._on_event)
            if coord.started:  # else the coordinator's stop removed everything
                known = coord.control.agent_ids()
                answered = known if self._install_answered is None else (
                    self._install_answered & known)
                coord.control.command(protocol.CMD_REMOVE, {
                    "fault_id": self.spec.fault_id, "generation": generation},
                    answered, coord.ack_timeout, also_to=known - answered)
            if self.handle.installed_at is not None:  # interrupted just before returning
                self.handle.removed_at = time.time()

        try:
            _, interrupt = run_to_completion(remove, f"rollback of {self.kind} on "
                                                     f"{self.spec.topic}")
        except Exception:
            log.exception("faultplane: rolling back %s on %s failed", self.kind,
                          self.spec.topic)
            return
        if interrupt is not None:
            raise interrupt

    # ------------------------------------------------------------------ events
    def _on_event(self, event: Event) -> None:
        if getattr(event, "fault_id", None) == self.spec.fault_id:
            record = event.to_dict()
            with self._lock:
                self.handle.events.append(record)
                if isinstance(event, MutatorError):
                    self._errors.append(record)
        elif isinstance(event, AgentLost):
            with self._lock:
                self.handle.lost_agents.append(event.to_dict())

    def _note_lost(self, coord: Coordinator, agent_ids: set[str]) -> None:
        """Report ``agent_ids`` as lost, also if their agent_lost event is still on its way."""
        infos = coord.control.lost_agents()
        with self._lock:
            known = {e.get("agent") for e in self.handle.lost_agents}
            for agent_id in sorted(agent_ids - known):
                info = infos.get(agent_id)
                self.handle.lost_agents.append(AgentLost(
                    agent=agent_id, pid=info.pid if info else 0,
                    nodes=info.nodes if info else [],
                    topics=sorted(info.topics()) if info else []).to_dict())

    # ------------------------------------------------------------------ exit
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        coord = self.coordinator
        try:
            result, interrupt = run_to_completion(
                lambda: self._remove(coord), f"removal of {self.kind} on {self.spec.topic}")
        except Exception:
            if not coord.started:  # stopped inside the block: its stop removed everything
                self._closed_by_stop()
                return
            if exc_type is None:
                raise
            log.exception("faultplane: removing %s on %s failed", self.kind, self.spec.topic)
            return  # never mask the body's own exception
        if interrupt is not None:
            raise interrupt  # a Ctrl-C during the removal, raised once it is complete
        if exc_type is not None:
            return  # never mask the body's own exception
        if result.missing:
            raise BarrierTimeout(
                f"{self.kind} on {self.spec.topic}: removal not acknowledged within "
                f"{coord.ack_timeout} s by {self._describe_agents(coord, result.missing)}",
                sorted(result.missing))
        final = self.handle._final or FaultCounters()  # the removal's final counters
        if final.total.get("errors", 0) and not self._errors:
            # The error event and the removal ack travel separately: give it a moment.
            deadline = time.monotonic() + 2.0
            while not self._errors and time.monotonic() < deadline:
                time.sleep(0.01)
        self.handle.check()

    def _remove(self, coord: Coordinator) -> CommandResult:
        """The removal barrier and its bookkeeping (lost agents, final counters, event)."""
        generation = self._unregister(coord)
        try:
            result = coord.control.command(
                protocol.CMD_REMOVE, {"fault_id": self.spec.fault_id,
                                      "generation": generation},
                coord.control.agent_ids(), coord.ack_timeout)
        finally:
            coord.events.unsubscribe(self._on_event)
        acked_install = {a["agent"] for a in self.handle.agents}
        self._note_lost(coord, result.lost | (acked_install - coord.control.agent_ids()))
        self.handle.removed_at = time.time()
        self.handle._final = FaultCounters.from_acks(self.spec.fault_id, result.acks)
        coord.events.emit(FaultRemoved(
            fault_id=self.spec.fault_id, kind=self.kind, topic=self.spec.topic,
            agents=sorted(result.acks), counters=self.handle._final.total,
            time=self.handle.removed_at))
        on_topic = [e for e in self.handle.lost_agents if self.spec.topic in e.get("topics", ())]
        if on_topic:  # the others' loss did not change what this fault did
            log.warning("faultplane: %s on %s: agents with endpoints on the topic lost during "
                        "the block: %s", self.kind, self.spec.topic, ", ".join(
                            f"pid {e.get('pid')} {e.get('nodes')}" for e in on_topic))
        return result

    def _closed_by_stop(self) -> None:
        self.handle.removed_at = time.time()
        self.handle._final = FaultCounters()
        log.warning("faultplane: %s on %s: the coordinator was stopped inside the block, "
                    "which removed the fault; its final counters are unknown", self.kind,
                    self.spec.topic)

    def take_mutator_error(self, final_errors: int = 0) -> RemoteMutatorError | None:
        """The ``RemoteMutatorError`` to raise, the first time one is due (else None).

        ``final_errors``: the errors counted by the agents at exit, if known.
        """
        with self._lock:
            if self._error_raised or not self._errors:
                return None
            self._error_raised = True
            first = self._errors[0]
            count = max(len(self._errors), final_errors,
                        max(int(e.get("count", 0)) for e in self._errors))
        return RemoteMutatorError(
            f"corrupt_topic mutator on {self.spec.topic} raised in pid {first.get('pid')}: "
            f"{first.get('error')} ({count} error(s) so far)",
            str(first.get("traceback", "")), int(first.get("pid", 0)))
