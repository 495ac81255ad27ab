"""The agent's fault table: every fault installed in this process, and its commands.

Installs are checked by the rulebook (``faultplane_agent.rules``) and built by their
kind's stage (``faultplane_agent.interceptors``); this module names no kind. A fault's
chain is the one of its kind's endpoint (``rules.endpoint_of``: a topic's or a
service's), attached to the endpoints its placement names (``_attach``).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from . import interceptors, rules
from .action_chain import ActionChain
from .action_chain import attach as attach_action
from .instance_override import restore_all_in_forked_child
from .interceptors.delay import DelayLine
from .node_chain import NodeChain
from .node_chain import attach as attach_nodes
from .protocol import FaultSpec
from .publish_hook import StartupGate
from .registry import Registry, SubscriptionEntry
from .schedules import SCHEDULE_ORIGIN
from .service_chain import ServiceChain
from .service_chain import attach as attach_service
from .topic_chain import (
    EventSink,
    InstalledFault,
    TopicChain,
    is_plan_of,
    wrap_subscription,
)

# The chain of each kind of endpoint (``KindRules.endpoint``).
CHAIN_TYPES: dict[str, type[TopicChain]] = {"topic": TopicChain, "service": ServiceChain,
                                            "action": ActionChain, "node": NodeChain}

log = logging.getLogger("faultplane.agent.chain")

DRAIN_SLACK_S = rules.DRAIN_SLACK_S


# Not carried to a fault's newer generation: what its removal still held is the exit's
# figure alone (``drained``, set by the removal).
_COUNTS_OF_ONE_INSTALL = frozenset({"drained"})


def _carry_counts(old: InstalledFault, new: InstalledFault) -> None:
    """``new`` (not attached yet) starts from what ``old`` (uninstalled: final) counted."""
    for name, value in old.counters.items():
        if name not in _COUNTS_OF_ONE_INSTALL:
            new.counters[name] = new.counters.get(name, 0) + value


class FaultTable:
    """Every fault installed in this process, keyed by fault id; idempotent operations.

    Removed fault ids are remembered (with their generation), so an install that arrives
    after its removal (reordered or replayed) is refused: no fault outlives its block.
    """

    def __init__(self, registry: Registry, events: EventSink) -> None:
        self._registry = registry
        self._events = events
        self._lock = threading.RLock()
        self._faults: dict[str, InstalledFault] = {}
        # Bumped on every install and removal: a description carries it, so the
        # coordinator keeps the newest of an ack and a state publication in flight.
        self._revision = 0
        self._removed: OrderedDict[str, int] = OrderedDict()
        self._chains: dict[tuple[str, str], TopicChain] = {}
        # Per placement: attach a chain to (or detach it from) its endpoints here, and
        # count the endpoints a fault matches.
        self._attach: dict[str, Callable[[TopicChain, bool], None]] = {
            "publisher": self._attach_publishers,
            "subscriber": self._attach_subscriptions,
            "server": lambda chain, active: attach_service(registry, chain, "server", active),
            "client": lambda chain, active: attach_service(registry, chain, "client", active),
            "action_server": lambda chain, active: attach_action(registry, chain, "server",
                                                                 active),
            "action_client": lambda chain, active: attach_action(registry, chain, "client",
                                                                 active),
            "node": lambda chain, active: attach_nodes(registry, chain, active),
        }

    # ------------------------------------------------------------------ commands
    def install(self, spec: FaultSpec, mutator_blob: str | None = None) -> dict[str, Any]:
        with self._lock:
            if spec.fault_id in self._removed and self._removed[spec.fault_id] >= spec.generation:
                return {"fault_id": spec.fault_id, "status": "already_removed"}
            current = self._faults.get(spec.fault_id)
            if current is not None:
                if current.spec.generation >= spec.generation:
                    return dict(self._matches(current), status="already_installed")
                self._uninstall(current)  # newer generation: e.g. a new placement
            key = (spec.topic, spec.placement)
            chain = self._chains.get(key)
            rules.validate(spec, [f.spec for f in chain.faults] if chain else [])
            fault = self._build(spec, mutator_blob)
            if current is not None:  # moved: it goes on counting from what it counted
                _carry_counts(current, fault)
            if chain is None:
                chain_type = CHAIN_TYPES[rules.endpoint_of(spec.kind)]
                chain = self._chains[key] = chain_type(
                    spec.topic, spec.placement, self._events, on_drained=self._drained)
            if fault.here:
                interceptors.stage_for(spec.kind).installed(chain, fault)
            chain.faults.append(fault)
            chain.rebuild()
            self._faults[spec.fault_id] = fault
            self._revision += 1
            self._apply(chain)
            return dict(self._matches(fault), status="installed")

    def remove(self, fault_id: str, generation: int = 0) -> dict[str, Any]:
        """Remove a fault; a delay's removal returns once its backlog has drained.

        The wait (at most the delay's ``max_drain_ms`` plus ``DRAIN_SLACK_S``) is outside
        the table's lock: publishes, new endpoints and other commands go on meanwhile.
        """
        result, drain = self._remove(fault_id, generation)
        if drain is not None:
            line, max_drain_s = drain
            started = time.monotonic()
            if not line.wait_drained(max_drain_s + DRAIN_SLACK_S):
                log.warning("faultplane: %s still held messages %.1f s after its delay "
                            "was removed", line.topic, max_drain_s + DRAIN_SLACK_S)
            result["drain_s"] = round(time.monotonic() - started, 4)
        return result

    def _remove(self, fault_id: str,
                generation: int) -> tuple[dict[str, Any], tuple[DelayLine, float] | None]:
        with self._lock:
            previous = self._removed.get(fault_id, -1)
            self._removed[fault_id] = max(previous, generation)
            self._removed.move_to_end(fault_id)
            while len(self._removed) > 10_000:
                self._removed.popitem(last=False)
            fault = self._faults.get(fault_id)
            if fault is None:
                return {"fault_id": fault_id, "status": "absent"}, None
            released, line = self._uninstall(fault)
            counters = dict(fault.counters)  # final: nothing counts once it is uninstalled
            result = {"fault_id": fault_id, "status": "removed", "counters": counters,
                      "released": released, "drain_s": 0.0}
            drain = ((line, rules.max_drain_s(fault.spec.params))
                     if released and line is not None else None)
            return result, drain

    def start_schedule(self, fault_id: str, origin: object) -> dict[str, Any]:
        """The fault's schedules count from wall time ``origin`` (its entry's return).

        Kept in its parameters, where its stages' ``ScheduledValue`` reads it.
        """
        if isinstance(origin, bool) or not isinstance(origin, int | float) \
                or not math.isfinite(origin):
            raise ValueError(f"schedule origin must be a finite number, got {origin!r}")
        with self._lock:
            fault = self._faults.get(fault_id)
            if fault is None:
                return {"fault_id": fault_id, "status": "absent"}
            fault.spec.params[SCHEDULE_ORIGIN] = float(origin)
            return {"fault_id": fault_id, "status": "started"}

    def sync(self, specs: list[FaultSpec], mutators: dict[str, str],
             removable: set[str] | None = None) -> dict[str, Any]:
        """Converge to exactly ``specs`` (a coordinator's active set after a (re)connect).

        With ``removable``, only those fault ids may be removed: the ones installed when
        ``specs`` was asked for (a fault installed since is newer than ``specs``).
        """
        wanted = {s.fault_id: s for s in specs}
        removed, installed, failed = [], [], {}
        with self._lock:
            for fault_id in [f for f in self._faults if f not in wanted
                             and (removable is None or f in removable)]:
                self._remove(fault_id, self._faults[fault_id].spec.generation)  # drains unwaited
                removed.append(fault_id)
            for spec in specs:
                try:
                    result = self.install(spec, mutators.get(spec.fault_id))
                except Exception as exc:
                    failed[spec.fault_id] = f"{type(exc).__name__}: {exc}"
                    continue
                if result.get("status") == "installed":
                    installed.append(spec.fault_id)
        return {"removed": removed, "installed": installed, "failed": failed}

    def clear(self) -> int:
        """Remove every fault (the fail-safe when the coordinator is lost)."""
        with self._lock:
            ids = list(self._faults)
            for fault_id in ids:
                fault = self._faults.get(fault_id)
                if fault is not None:
                    self._uninstall(fault)
            return len(ids)

    # ------------------------------------------------------------------ queries
    def describe(self) -> dict[str, Any]:
        """``{"faults": [...], "faults_revision": n}``: every installed fault (its spec
        and matched endpoints), and the table's revision at that moment. No counters: a
        state's would be as old as the state, and whoever needs them reads them live
        (``CMD_COUNTERS``); leaving them out halves every install's ack."""
        with self._lock:
            return {"faults": [dict(f.spec.to_wire(), **self._matches(f))
                               for f in self._faults.values()],
                    "faults_revision": self._revision}

    def counters(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {fid: dict(f.counters) for fid, f in self._faults.items()}

    def active_ids(self) -> list[str]:
        with self._lock:
            return list(self._faults)

    # ------------------------------------------------------------------ endpoints
    def endpoint_added(self) -> None:
        """A node, publisher, subscription, server or client appeared: give it the active
        faults of its topic (service, node)."""
        with self._lock:
            for chain in list(self._chains.values()):
                self._apply(chain)

    def subscription_removed(self, subscription: Any) -> None:
        with self._lock:
            for chain in self._chains.values():
                chain.wrapped_subscriptions.pop(id(subscription), None)

    def forget_in_forked_child(self) -> None:
        """Drop every fault in a forked child (it cannot talk to the coordinator)."""
        # One thread left, no locks: threads that held them did not survive the fork.
        for entry in self._registry.publishers_in_forked_child():
            entry.interceptor = None
        for service_entry in [*self._registry.services_in_forked_child(),
                              *self._registry.actions_in_forked_child()]:
            service_entry.interceptor = None
        for chain in list(self._chains.values()):
            for wrapped in chain.wrapped_subscriptions.values():
                wrapped.restore(now=True)
        restore_all_in_forked_child()  # the faults on nodes: no jump callbacks here
        self._faults.clear()
        self._chains.clear()

    def release_gate(self, gate: StartupGate) -> None:
        """The fault set is synced: publishers still behind ``gate`` go straight through."""
        for entry in self._registry.publishers():
            if entry.interceptor is gate:
                entry.interceptor = None

    # ------------------------------------------------------------------ internals
    def _build(self, spec: FaultSpec, mutator_blob: str | None) -> InstalledFault:
        state = interceptors.stage_for(spec.kind).build(spec, mutator_blob)
        now = time.time_ns()
        # Since the entry (messages a late joiner queued before its sync), never later
        # than now (a coordinator on a clock ahead); a moved fault: since now.
        since = min(spec.entered_ns, now) if spec.entered_ns else now
        return InstalledFault(spec, state=state, here=self._pid_targeted(spec), since_ns=since)

    def _pid_targeted(self, spec: FaultSpec) -> bool:
        return not spec.target_pids or os.getpid() in spec.target_pids

    def _drained(self, chain: TopicChain) -> None:
        """A removed delay's backlog is out: a chain left without faults detaches now."""
        with self._lock:
            if chain.faults or chain.line.draining:
                return
            self._apply(chain)
            key = (chain.topic, chain.placement)
            if self._chains.get(key) is chain:
                del self._chains[key]

    def _apply(self, chain: TopicChain) -> None:
        active = any(f.here for f in chain.faults) or chain.line.draining
        attach = self._attach.get(chain.placement)
        if attach is None:
            raise ValueError(f"unknown placement {chain.placement!r}")
        attach(chain, active)

    def _attach_publishers(self, chain: TopicChain, active: bool) -> None:
        for entry in self._registry.publishers(chain.topic):
            current = entry.interceptor
            if active:
                entry.interceptor = chain.plan_for(entry)  # the chain's faults, resolved anew
            elif is_plan_of(current, chain):
                entry.interceptor = None

    def _attach_subscriptions(self, chain: TopicChain, active: bool) -> None:
        for sub_entry in self._registry.subscriptions(chain.topic):
            sub = sub_entry.ref()
            if sub is None:
                continue
            key = id(sub)
            if active and key not in chain.wrapped_subscriptions:
                node = self._node_of(sub_entry)
                chain.wrapped_subscriptions[key] = wrap_subscription(sub, sub_entry, chain, node)
            elif not active and key in chain.wrapped_subscriptions:
                chain.wrapped_subscriptions.pop(key).restore()

    def _node_of(self, entry: SubscriptionEntry) -> Any:
        return self._registry.node_object(entry.node)

    def _uninstall(self, fault: InstalledFault) -> tuple[int, DelayLine | None]:
        """Detach ``fault``; how many held messages its removal drains, and their line."""
        spec = fault.spec
        self._faults.pop(spec.fault_id, None)
        self._revision += 1
        chain = self._chains.get((spec.topic, spec.placement))
        if chain is None:
            fault.removed = True
            return 0, None
        chain.mark_removed(fault)
        released = 0
        if fault.here:
            released = interceptors.stage_for(spec.kind).removed(
                chain, fault, chain.others_of_kind(fault))
        chain.faults = [f for f in chain.faults if f is not fault]
        chain.rebuild()
        self._apply(chain)
        if not chain.faults and not chain.line.draining:
            del self._chains[(spec.topic, spec.placement)]
        return released, chain.line

    def _matches(self, fault: InstalledFault) -> dict[str, Any]:
        spec = fault.spec
        if not fault.here:
            return {"publishers": 0, "subscriptions": 0}
        if spec.placement in rules.PLACEMENTS["node"]:
            return {"nodes": sum(1 for name in self._registry.nodes() if fault.applies_to(name))}
        if spec.placement in rules.PLACEMENTS["service"]:
            return {f"{spec.placement}s": sum(
                1 for e in self._registry.services(spec.topic, spec.placement)
                if fault.applies_to(e.node))}
        if spec.placement in rules.PLACEMENTS["action"]:
            role = spec.placement.removeprefix("action_")
            return {f"{spec.placement}s": sum(
                1 for e in self._registry.actions(spec.topic, role) if fault.applies_to(e.node))}
        if spec.placement == "publisher":
            return {"publishers": sum(1 for e in self._registry.publishers(spec.topic)
                                      if fault.applies_to(e.node)), "subscriptions": 0}
        return {"publishers": 0, "subscriptions": sum(
            1 for e in self._registry.subscriptions(spec.topic) if fault.applies_to(e.node))}
