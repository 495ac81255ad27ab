"""Every event of a run's timeline, as typed classes, and the one bus that carries them.

This module is the one list of event names: the capture's timeline, ``kill_node``, the
fault blocks and the docs (``docs/capture.md``'s event table is checked against
:data:`EVENT_TYPES` by ``tests/test_events.py``) all take them from here.

Each class names its event (``NAME``), who emits it (``EMITTER``) and its fields; the
timeline's JSON is :meth:`Event.to_dict`: ``{"event": NAME, <fields>, "time": ...}``.
The coordinator's :class:`EventBus` carries the events of agents, processes and faults;
the capture's own events (``capture_*``, ``fault_active``, ``agent_present``) go only to
its timeline.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time as _time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

log = logging.getLogger("faultplane.events")

# Field metadata: a field left out of the JSON when it is None (an optional field).
_OMIT_NONE = {"omit_none": True}
# Field metadata: a mapping whose items are the JSON's own (what an agent sent unlisted).
_FLATTEN = {"flatten": True}


@dataclass(frozen=True, kw_only=True)
class Event:
    """One event: its kind is the class (``NAME``), ``time`` is unix seconds."""

    NAME: ClassVar[str] = ""
    EMITTER: ClassVar[str] = ""
    time: float = field(default_factory=_time.time)

    @property
    def event_name(self) -> str:
        return self.NAME

    def to_dict(self) -> dict[str, Any]:
        """The timeline's JSON object (shallow: mutable values are shared, not copied)."""
        record: dict[str, Any] = {"event": self.event_name}
        for f in dataclasses.fields(self):
            if f.name == "time" or f.metadata.get("json", "") is None:
                continue
            value = getattr(self, f.name)
            if f.metadata.get("flatten"):
                for key, item in value.items():
                    record.setdefault(key, item)
            elif value is not None or not f.metadata.get("omit_none"):
                record[f.name] = value
        record["time"] = self.time
        return record


# ---------------------------------------------------------------------- faults (blocks)


@dataclass(frozen=True, kw_only=True)
class FaultInstalled(Event):
    NAME = "fault_installed"
    EMITTER = "faults/block.py (every agent acknowledged the install)"
    fault_id: str
    kind: str
    topic: str
    params: Mapping[str, Any]
    placement: str
    agents: list[str]
    requested_at: float


@dataclass(frozen=True, kw_only=True)
class FaultRemoved(Event):
    NAME = "fault_removed"
    EMITTER = "faults/block.py (the removal barrier is done)"
    fault_id: str
    kind: str
    topic: str
    agents: list[str]
    counters: Mapping[str, int]


@dataclass(frozen=True, kw_only=True)
class FaultMoved(Event):
    NAME = "fault_moved"
    EMITTER = "faults/placement.py (a fault changed sides)"
    fault_id: str
    topic: str
    placement: str
    generation: int


# ---------------------------------------------------------------------- kill_node


@dataclass(frozen=True, kw_only=True)
class NodeKill(Event):
    NAME = "node_kill"
    EMITTER = "faults/kill.py (the signal is sent)"
    name: str
    pid: int
    signal: int
    signal_name: str
    source: str


@dataclass(frozen=True, kw_only=True)
class NodeExit(Event):
    NAME = "node_exit"
    EMITTER = "faults/kill.py (the signalled process is gone)"
    name: str
    pid: int
    returncode: int | None
    signal: int | None
    escalated: bool


@dataclass(frozen=True, kw_only=True)
class NodeRespawn(Event):
    NAME = "node_respawn"
    EMITTER = "faults/kill.py (the node is visible again)"
    name: str
    old_pid: int
    latency: float
    evidence: str
    visibility: str | None
    pid: int | None = field(default=None, metadata=_OMIT_NONE)  # unknown: only the graph


# ---------------------------------------------------------------------- pause_node


@dataclass(frozen=True, kw_only=True)
class NodePause(Event):
    NAME = "node_pause"
    EMITTER = "faults/pause.py (every thread of the process is stopped)"
    name: str
    pid: int
    hosted_nodes: list[str]
    source: str


@dataclass(frozen=True, kw_only=True)
class NodeResume(Event):
    NAME = "node_resume"
    EMITTER = "faults/pause.py (SIGCONT sent; its agent is back in sync)"
    name: str
    pid: int
    paused_s: float
    resynced: bool


# ---------------------------------------------------------------------- agents


@dataclass(frozen=True, kw_only=True)
class AgentJoined(Event):
    NAME = "agent_joined"
    EMITTER = "control.py (an agent's first state arrived)"
    agent: str
    pid: int
    nodes: list[str]


@dataclass(frozen=True, kw_only=True)
class AgentLost(Event):
    NAME = "agent_lost"
    EMITTER = "control.py (an agent's liveliness token went away)"
    agent: str
    pid: int
    nodes: list[str]
    topics: list[str]


@dataclass(frozen=True, kw_only=True)
class AgentEvent(Event):
    """An event an agent sent (``agent``, ``pid`` added by its session); what else it
    carries beyond the listed fields stays in ``extra``."""

    agent: str = ""
    pid: int = 0
    extra: Mapping[str, Any] = field(default_factory=dict, metadata=_FLATTEN)


@dataclass(frozen=True, kw_only=True)
class DelayOverflow(AgentEvent):
    NAME = "delay_overflow"
    EMITTER = "agent (a delay line dropped its excess)"
    topic: str = ""
    fault_id: str = ""


@dataclass(frozen=True, kw_only=True)
class MutatorError(AgentEvent):
    NAME = "mutator_error"
    EMITTER = "agent (a corrupt_topic mutator raised)"
    topic: str = ""
    fault_id: str = ""
    count: int = 0
    error: str = ""
    traceback: str = ""


@dataclass(frozen=True, kw_only=True)
class UnlistedAgentEvent(AgentEvent):
    """An agent event of a kind not listed here (a newer agent): recorded as it came."""

    EMITTER = "agent"
    unlisted_name: str = field(default="", metadata={"json": None})

    @property
    def event_name(self) -> str:
        return self.unlisted_name


# ---------------------------------------------------------------------- processes


@dataclass(frozen=True, kw_only=True)
class ProcessStarted(Event):
    NAME = "process_started"
    EMITTER = "launcher.py (a child's run started)"
    name: str
    pid: int
    run: int


@dataclass(frozen=True, kw_only=True)
class ProcessExited(Event):
    NAME = "process_exited"
    EMITTER = "launcher.py (a child's run ended)"
    name: str
    pid: int
    returncode: int | None


# ---------------------------------------------------------------------- verdicts


@dataclass(frozen=True, kw_only=True)
class Measured(Event):
    """A verdict of ``faultplane.reaction`` / ``faultplane.recovery``: the seconds from a
    fault block's entry (exit) to the first message on ``topic`` (the watched one)
    satisfying ``predicate``; ``seconds`` None (and ``ok`` False) when none came
    ``within``. ``fault_id`` and ``kind`` are the fault's; ``requirement`` the ID the
    test confirms, if given; ``detail`` what was seen."""

    fault_id: str
    kind: str
    topic: str
    predicate: str
    seconds: float | None
    within: float
    ok: bool
    requirement: str | None
    detail: str


@dataclass(frozen=True, kw_only=True)
class ReactionMeasured(Measured):
    NAME = "reaction"
    EMITTER = "judging.py (faultplane.reaction measured, or gave up)"


@dataclass(frozen=True, kw_only=True)
class RecoveryMeasured(Measured):
    NAME = "recovery"
    EMITTER = "judging.py (faultplane.recovery measured, or gave up)"


# ---------------------------------------------------------------------- the capture's own


@dataclass(frozen=True, kw_only=True)
class CaptureStarted(Event):
    NAME = "capture_started"
    EMITTER = "capture (first event of its timeline)"
    path: str
    session: str
    test_id: str | None
    topics: list[str] | None
    active_faults: int


@dataclass(frozen=True, kw_only=True)
class FaultActive(Event):
    NAME = "fault_active"
    EMITTER = "capture (a fault open when it started)"
    fault_id: str
    kind: str
    topic: str
    params: Mapping[str, Any]
    placement: str


@dataclass(frozen=True, kw_only=True)
class AgentPresent(Event):
    NAME = "agent_present"
    EMITTER = "capture (an agent connected when it started)"
    agent: str
    pid: int
    nodes: list[str]


@dataclass(frozen=True, kw_only=True)
class CaptureTopic(Event):
    NAME = "capture_topic"
    EMITTER = "capture (recording of a topic started)"
    topic: str
    type: str
    publishers: int
    reliability: str
    durability: str


@dataclass(frozen=True, kw_only=True)
class CaptureQosMismatch(Event):
    NAME = "capture_qos_mismatch"
    EMITTER = "capture (a publisher with an incompatible QoS joined)"
    topic: str
    policies: list[str]
    publishers: int
    reliability: str
    durability: str
    subscriptions: int


@dataclass(frozen=True, kw_only=True)
class CaptureWarning(Event):
    NAME = "capture_warning"
    EMITTER = "capture (a topic not recorded, several types on a topic...)"
    topic: str
    error: str


@dataclass(frozen=True, kw_only=True)
class CaptureTap(Event):
    NAME = "capture_tap"
    EMITTER = "capture (include_published switched on/off)"
    enable: bool
    agents: list[str]
    missing: list[str]
    refused: list[str]
    # At the disable: agent -> tapped messages it could not queue (a native process's
    # bounded tap queue; Python agents never drop).
    dropped: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class CaptureStopped(Event):
    NAME = "capture_stopped"
    EMITTER = "capture (always its last event)"
    counts: dict[str, int]  # filled in when it is written: shared with the record
    exception: str | None = field(default=None, metadata=_OMIT_NONE)


EVENT_TYPES: tuple[type[Event], ...] = (
    CaptureStarted, FaultActive, AgentPresent, CaptureTopic, FaultInstalled, FaultMoved,
    FaultRemoved, NodeKill, NodeExit, NodeRespawn, NodePause, NodeResume, AgentJoined,
    AgentLost, ProcessStarted, ProcessExited, ReactionMeasured, RecoveryMeasured,
    DelayOverflow, MutatorError, CaptureTap,
    CaptureQosMismatch, CaptureWarning, CaptureStopped,
)
"""Every listed event, in the order of docs/capture.md's table."""

EVENT_NAMES: tuple[str, ...] = tuple(cls.NAME for cls in EVENT_TYPES)
_BY_NAME: dict[str, type[Event]] = {cls.NAME: cls for cls in EVENT_TYPES}


def event_fields(cls: type[Event]) -> list[str]:
    """The JSON field names of ``cls`` (besides ``event`` and ``time``)."""
    names = []
    for f in dataclasses.fields(cls):
        if f.name == "time" or f.metadata.get("flatten") or f.metadata.get("json", "") is None:
            continue
        names.append(f.name)
    return names


def agent_event(body: Mapping[str, Any]) -> AgentEvent:
    """The typed event of an agent's (verified) event message."""
    body = dict(body)
    name = str(body.pop("event", ""))
    when = body.pop("time", None)
    cls = _BY_NAME.get(name)
    kwargs: dict[str, Any] = {}
    if isinstance(when, int | float) and not isinstance(when, bool):
        kwargs["time"] = float(when)
    if cls is None or not issubclass(cls, AgentEvent):
        return UnlistedAgentEvent(unlisted_name=name, agent=str(body.pop("agent", "")),
                                  pid=_int(body.pop("pid", 0)), extra=body, **kwargs)
    listed = {f.name: f for f in dataclasses.fields(cls)}
    for key in list(body):
        if key in listed and key not in ("extra", "time"):
            kwargs[key] = body.pop(key)
    return cls(extra=body, **kwargs)


def _int(value: Any) -> int:
    return value if isinstance(value, int) else 0


Listener = Callable[[Event], None]


class EventBus:
    """The run's one event bus: ``emit`` calls every subscriber in the emitter's thread.

    A subscriber that raises is logged, not propagated: an observer never breaks the
    thing it observes.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._listeners: tuple[Listener, ...] = ()

    def subscribe(self, listener: Listener) -> None:
        with self._lock:
            self._listeners = (*self._listeners, listener)

    def unsubscribe(self, listener: Listener) -> None:
        """Remove ``listener`` (once); a listener not subscribed is ignored."""
        with self._lock:
            listeners = list(self._listeners)
            if listener in listeners:
                listeners.remove(listener)
            self._listeners = tuple(listeners)

    def emit(self, event: Event) -> None:
        for listener in self._listeners:
            try:
                listener(event)
            except Exception:
                log.exception("faultplane event listener failed on %s", event.event_name)
