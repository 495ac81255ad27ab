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
from collections.abc import Iterable
from types import TracebackType
from typing import Any

from faultplane_agent import protocol, rules, schedules

from ..block_lifecycle import RunBlock
from ..control import CommandResult
from ..coordinator import Coordinator
from ..errors import BarrierTimeout, RemoteMutatorError
from ..events import AgentLost, Event
from ..events import MutatorError as MutatorErrorEvent
from ..fault_set import Installed
from ..graph import poll_graph
from ..interrupts import run_to_completion
from .arguments import targets
from .counters import FaultCounters

log = logging.getLogger("faultplane.faults")

# How long a block's entry waits for a topic nobody uses yet to appear (then ValueError).
UNKNOWN_TOPIC_GRACE_S = 1.0
# How long an exit whose final counters report mutator errors waits for their event (it
# travels apart from the removal's ack), to raise it.
ERROR_EVENT_GRACE_S = 2.0


class UnknownTopicError(LookupError, ValueError):
    """A fault or a watch names a topic no node publishes or subscribes to."""


def require_known_topic(coord: Coordinator, topic: str) -> None:
    """UnknownTopicError (a ValueError) if no node (on the ROS graph or in an agent) uses
    ``topic``, listing the topics that are there.

    A typo in a topic name would otherwise fault (or watch) nothing, silently. Endpoints
    created just before get ``UNKNOWN_TOPIC_GRACE_S`` to be discovered.
    """
    if any(topic in a.topics() for a in coord.agents()):
        return  # an agent's own report: no graph cache read on the barrier's path

    def known_topics() -> set[str]:
        return set(coord.graph.topics()) | {t for a in coord.agents() for t in a.topics()}

    known = poll_graph(known_topics, lambda names: topic in names,
                       time.monotonic() + UNKNOWN_TOPIC_GRACE_S)
    if topic in known:
        return
    listed = sorted(known)
    more = f", ... ({len(listed) - 20} more)" if len(listed) > 20 else ""
    raise UnknownTopicError(f"topic {topic!r} is unknown: no node on the ROS graph or in an "
                            f"agent publishes or subscribes to it (known: "
                            f"{', '.join(listed[:20]) or 'none'}{more})")


class FaultHandle:
    """What ``with drop_messages(...) as handle:`` binds.

    ``read_counters()`` asks every agent for the fault's counters while the block is
    open (a network round trip, bounded by the coordinator's ``ack_timeout``);
    ``counters`` is the last values received, without asking: the final ones after
    exit. ``agents`` are the agents that acknowledged the install, ``lost_agents`` those
    that disappeared while the block was open. Once a mutator error has reached the
    coordinator, the next ``counters``, ``read_counters()``, ``placement``, ``active``
    or ``check()`` raises ``RemoteMutatorError`` (once per block; else the exit raises
    it).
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
        self._last = FaultCounters()
        self._final: FaultCounters | None = None

    @property
    def entered_at(self) -> float | None:
        """When the entry's install barrier returned (``time.time()``): every agent
        acknowledged, the fault is in force. None before. ``faultplane.reaction``
        counts from here."""
        return self.installed_at

    @property
    def left_at(self) -> float | None:
        """When the exit's removal barrier returned (``time.time()``); None while the
        block is open. ``faultplane.recovery`` counts from here."""
        return self.removed_at

    @property
    def params(self) -> dict[str, Any]:
        """The fault's parameters as sent (a copy; a drop's ``salt`` is set at entry)."""
        return dict(self._block.spec.params)

    @property
    def in_force(self) -> dict[str, Any]:
        """The parameters in force now: each schedule's value at this instant.

        A schedule counts from the entry's return (its first value before; after exit,
        its value at the exit); other parameters are as sent.
        """
        spec = self._block.spec
        origin = self.installed_at
        now = time.time() if self.removed_at is None else self.removed_at
        return {name: schedules.value_at(value, origin, now) if schedules.is_schedule(value)
                else value for name, value in spec.public_params().items()}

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
        """The counters last received (by ``read_counters()``, or the exit's final ones)."""
        self.check()
        return self._final or self._last

    def read_counters(self, timeout: float | None = None) -> FaultCounters:
        """Ask every agent for the counters now (``timeout``: default ``ack_timeout``).

        After exit (or before the install) nothing is asked: the final counters (zeros).
        """
        self.check()
        if self._final is not None or not self._open():
            return self._final or self._last
        self._last = self._block.coordinator.fault_set.read_counters(self.fault_id, timeout)
        return self._last

    def installed(self, installed: Installed) -> None:
        """Record the install barrier's outcome (the block's entry calls it)."""
        self.agents = [{"agent": a, "pid": ack.get("pid"),
                        "publishers": ack.get("publishers", 0),
                        "subscriptions": ack.get("subscriptions", 0)}
                       for a, ack in sorted(installed.result.acks.items())]
        self.installed_at = installed.at

    def closed(self, counters: FaultCounters, at: float) -> None:
        """Record the end of the fault: its final counters (the block's exit calls it)."""
        self.removed_at = at
        self._final = counters

    @property
    def final_counters(self) -> FaultCounters | None:
        """The counters the removal returned; None while the block is open."""
        return self._final

    def __repr__(self) -> str:
        return (f"<FaultHandle {self.kind} {self.topic} {self.params} "
                f"placement={self._block.spec.placement} active={self._open()}>")


class FaultBlock(RunBlock):
    """A topic fault as a ``with`` block (what drop/delay/corrupt return)."""

    what = "fault"
    # The public function whose mutator a RemoteMutatorError names.
    mutator_function = "corrupt_topic"

    def __init__(self, kind: str, topic: str, params: dict[str, Any], *,
                 coordinator: Coordinator | None, nodes: Iterable[str] | None = None,
                 pids: Iterable[int] | None = None, mutator_blob: str | None = None) -> None:
        super().__init__(coordinator)
        self.kind = kind
        node_list, pid_list = targets(nodes, pids)  # the narrowing keywords every kind takes
        self.spec = protocol.FaultSpec(
            fault_id=secrets.token_hex(8), kind=kind, topic=topic, params=params,
            target_nodes=node_list or [], target_pids=pid_list or [])
        self.mutator_blob = mutator_blob
        self.handle = FaultHandle(self)
        self._errors: list[dict[str, Any]] = []
        self._error_arrived = threading.Event()
        self._error_raised = False
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ entry
    def __enter__(self) -> FaultHandle:
        coord = self.enter_once()
        self.check_target(coord)
        self._check_pids_on_one_host(coord)
        self._check_limits(coord)
        # From here on the fault exists somewhere. Entry is a transaction: every way out
        # but the return (a refusal, a missing ack, KeyboardInterrupt, SystemExit, a test
        # timeout raised in this thread) takes it back everywhere before it propagates.
        try:
            self.listen()
            installed = coord.fault_set.install(self.spec, self.mutator_blob)
            self.check_installed(coord, installed)
            if any(schedules.is_schedule(v) for v in self.spec.params.values()):
                # Schedules count from the barrier's return, the same instant everywhere.
                coord.fault_set.start_schedules(self.spec, installed.at)
            self.handle.installed(installed)
            return self.handle
        except BaseException:
            self._roll_back(coord)
            raise

    def _check_pids_on_one_host(self, coord: Coordinator) -> None:
        """ValueError for ``pids=`` while agents are on several hosts: each host numbers
        its own processes, so a pid would name a process on every one of them."""
        if not self.spec.target_pids:
            return
        hosts = sorted({a.host for a in coord.agents() if a.host})
        if len(hosts) > 1:
            raise ValueError(f"pids= names processes by one host's numbering, and the run's "
                             f"agents are on several hosts ({', '.join(hosts)}): narrow "
                             f"with nodes= instead (coord.hosts.nodes(host))")

    def check_installed(self, coord: Coordinator, installed: Installed) -> None:
        """At entry, after the install barrier: raise (FaultInstallError) if what the
        acks say makes the fault unable to act; the entry then rolls it back."""

    def check_target(self, coord: Coordinator) -> None:
        """At entry: the fault's target exists (a topic here; a kind on services overrides)."""
        self._check_known_topic(coord)

    def _check_known_topic(self, coord: Coordinator) -> None:
        require_known_topic(coord, self.spec.topic)

    def _check_limits(self, coord: Coordinator) -> None:
        same_topic = [s for s in coord.active_faults() if s.topic == self.spec.topic]
        rules.check_against(self.spec, same_topic)  # the agents check the same on install
        self.check_against(same_topic)

    def check_against(self, same_topic: list[protocol.FaultSpec]) -> None:
        """Coordinator-only checks against the faults already open on the topic."""

    def _roll_back(self, coord: Coordinator) -> None:
        """Take a failed entry's fault back everywhere; never raises over the entry's error.

        A second interrupt meanwhile waits for the removal and is raised after it.
        """
        def remove() -> None:
            self.stop_listening()
            coord.fault_set.roll_back(self.spec)
            if self.handle.installed_at is not None:  # interrupted just before returning
                self.handle.closed(FaultCounters(), time.time())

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
    def on_event(self, event: Event) -> None:
        if getattr(event, "fault_id", None) == self.spec.fault_id:
            record = event.to_dict()
            with self._lock:
                self.handle.events.append(record)
                if isinstance(event, MutatorErrorEvent):
                    self._errors.append(record)
                    self._error_arrived.set()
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
        try:
            self._exit(exc_type)
        finally:
            # Only now: the exit may be waiting for an error event (see _exit).
            self.stop_listening()

    def _exit(self, exc_type: type[BaseException] | None) -> None:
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
                f"{coord.ack_timeout} s by {coord.fault_set.describe_agents(result.missing)}",
                sorted(result.missing))
        final = self.handle.final_counters or FaultCounters()
        if final.total.get("errors", 0):
            # The error event and the removal ack travel separately: give it a moment.
            self._error_arrived.wait(ERROR_EVENT_GRACE_S)
        self.handle.check()

    def _remove(self, coord: Coordinator) -> CommandResult:
        """The removal barrier and its bookkeeping (lost agents, final counters)."""
        removed = coord.fault_set.remove(self.spec)
        result = removed.result
        acked_install = {a["agent"] for a in self.handle.agents}
        self._note_lost(coord, result.lost | (acked_install - coord.control.agent_ids()))
        self.handle.closed(removed.counters, removed.at)
        on_topic = [e for e in self.handle.lost_agents if self.spec.topic in e.get("topics", ())]
        if on_topic:  # the others' loss did not change what this fault did
            log.warning("faultplane: %s on %s: agents with endpoints on the topic lost during "
                        "the block: %s", self.kind, self.spec.topic, ", ".join(
                            f"pid {e.get('pid')} {e.get('nodes')}" for e in on_topic))
        return result

    def _closed_by_stop(self) -> None:
        self.handle.closed(FaultCounters(), time.time())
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
            f"{self.mutator_function} mutator on {self.spec.topic} raised in pid "
            f"{first.get('pid')}: "
            f"{first.get('error')} ({count} error(s) so far)",
            str(first.get("traceback", "")), int(first.get("pid", 0)))
