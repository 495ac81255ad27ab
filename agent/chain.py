"""Per-topic fault chains and the agent's fault table.

A topic's chain applies its active faults in a fixed order: drop, then corrupt, then
delay (so a dropped message is never mutated or held, and a held message is already
corrupted). A chain sits either at this process's publishers of the topic (placement
``publisher``) or at its subscriptions (placement ``subscriber``, used when some publisher
of the topic has no agent); the coordinator decides, so each message is faulted once.

A fault narrowed with ``pids=`` to other processes is installed here (for its ack and
its tombstone) but never applied: only faults targeting this process are in the chain's
stages. At a publisher, a mutator gets a copy of the message (the node may reuse its
object) and a held message is a serialized snapshot. At a subscription, a message
published before the fault was installed here passes unfaulted, as it did at a
publisher (a latched sample a late joiner receives, messages in flight at entry).

Idle cost: every publisher gets an instance-level ``publish`` that numbers the message
and, when no fault is active on its topic, calls the original at once.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .interceptors.corrupt import Corruptor, MutatorError, copy_message, load_mutator
from .interceptors.delay import DEFAULT_MAX_DRAIN_MS, MAX_TOTAL_DELAY_MS, DelayLine
from .interceptors.drop import DropDecider
from .protocol import FaultSpec
from .registry import PublisherEntry, Registry, SubscriptionEntry

log = logging.getLogger("faultplane.agent.chain")

KINDS = ("drop", "corrupt", "delay")
MAX_DROP_DELAY_PER_TOPIC = 8
MAX_CORRUPT_PER_TOPIC = 4
# corrupt_topic(on_error=): a failing mutator's message is not published (the node goes
# on), or the exception propagates in the node's publish()/callback.
ON_ERROR_DROP = "drop"
ON_ERROR_RAISE_IN_NODE = "raise_in_node"
ON_ERROR_CHOICES = (ON_ERROR_DROP, ON_ERROR_RAISE_IN_NODE)
# Mutator errors sent as events per fault and process (with their traceback); every
# error is counted, but a mutator failing at 1 kHz must not flood the control plane.
MAX_ERROR_EVENTS = 10
# How much longer than its max_drain_ms a delay's removal waits for the drain to end.
DRAIN_SLACK_S = 1.0

EventSink = Callable[[dict[str, Any]], None]


class FaultLimitError(ValueError):
    """More concurrent faults on one topic than the documented limits allow."""


# ---------------------------------------------------------------------- publishers

# Set by tap.py while a capture taps the published stream (before the faults); else None.
publish_tap: Callable[[PublisherEntry, int, Any], None] | None = None


def attach_publisher(publisher: Any, entry: PublisherEntry) -> None:
    """Give ``publisher`` its numbered ``publish`` (an instance attribute; idempotent)."""
    if "publish" in vars(publisher):
        return
    original = type(publisher).publish.__get__(publisher)
    next_seq = entry.next_seq

    def publish(msg: Any) -> None:
        seq = next_seq()
        if publish_tap is not None:
            publish_tap(entry, seq, msg)
        chain = entry.interceptor
        if chain is None:
            return original(msg)  # type: ignore[no-any-return]
        return chain.on_publish(entry, seq, msg, original)  # type: ignore[no-any-return]

    publish.__doc__ = original.__doc__
    publish.__faultplane__ = True  # type: ignore[attr-defined]
    publisher.publish = publish


def detach_publisher(publisher: Any) -> None:
    """Restore the class's ``publish`` on ``publisher``."""
    bound = vars(publisher).get("publish")
    if bound is not None and getattr(bound, "__faultplane__", False):
        del publisher.publish


class StartupGate:
    """Holds a new process's first publishes until the agent has synced the fault set.

    A process that starts while a fault block is open should not get messages through
    unfaulted before its agent learnt of the block. Each new publisher starts behind
    this gate; it waits at most until ``deadline`` (so a process whose coordinator is
    unreachable is delayed once, boundedly), then gets out of the way for good.
    """

    def __init__(self, synced: threading.Event, deadline: float) -> None:
        self.synced = synced
        self.deadline = deadline

    def on_publish(self, entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> None:
        import time

        remaining = self.deadline - time.monotonic()
        if remaining > 0 and not self.synced.is_set():
            self.synced.wait(remaining)
        current = entry.interceptor
        if current is self:
            entry.interceptor = None
            publish(msg)
            return
        if current is None:
            publish(msg)
            return
        current.on_publish(entry, seq, msg, publish)


# ---------------------------------------------------------------------- faults


# A failing mutator's message under on_error="drop": not published, not delivered.
_REFUSED: Any = object()


@dataclass(eq=False)
class InstalledFault:
    spec: FaultSpec
    drop: DropDecider | None = None
    corrupt: Corruptor | None = None
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("seen", "dropped", "mutated", "delayed", "overflowed", "errors", "drained"), 0))
    # False when ``pids=`` names other processes only: installed, never applied here.
    here: bool = True
    # time.time_ns() at installation: at a subscription, messages published (source
    # timestamp) before it pass unfaulted, as they did at a publisher.
    since_ns: int = 0
    overflow_warned: bool = False
    # Set (under the chain's lock) when the fault is uninstalled: a publish that read
    # the chain's stages before then no longer applies it, so the counters taken at
    # removal are final and no message is faulted after the removal's ack.
    removed: bool = False

    def applies_to(self, node: str) -> bool:
        nodes = self.spec.target_nodes
        return not nodes or node in nodes

    def applies(self, node: str, source_ts: int) -> bool:
        """At a subscription: also not to a message published before the installation.

        A source timestamp of 0 (unknown) counts as after it.
        """
        return self.applies_to(node) and not 0 < source_ts < self.since_ns


def _message_info_key(info: Any) -> tuple[int, int]:
    if isinstance(info, dict):
        return int(info.get("source_timestamp", 0)), int(info.get("publication_sequence_number", 0))
    return (int(getattr(info, "source_timestamp", 0)),
            int(getattr(info, "publication_sequence_number", 0)))


class TopicChain:
    """The active faults of one topic at one placement, in this process."""

    def __init__(self, topic: str, placement: str, events: EventSink,
                 on_drained: Callable[[TopicChain], None] | None = None) -> None:
        self.topic = topic
        self.placement = placement
        self._events = events
        self._lock = threading.Lock()
        self.faults: list[InstalledFault] = []
        self.stages: tuple[tuple[InstalledFault, ...], ...] = ((), (), ())
        # While a removed delay's backlog drains, the chain stays attached (with or
        # without faults) so that new messages queue behind it: see ``_pass``.
        self.line = DelayLine(topic, on_overflow=self._overflowed,
                              on_drained=(lambda: on_drained(self)) if on_drained else None)
        self.wrapped_subscriptions: dict[int, tuple[Any, Any]] = {}

    def rebuild(self) -> None:
        self.stages = tuple(tuple(f for f in self.faults if f.spec.kind == k and f.here)
                            for k in KINDS)

    def _count(self, fault: InstalledFault, name: str) -> bool:
        """Count one event of ``fault``; False (nothing counted) once it is removed."""
        with self._lock:
            if fault.removed:
                return False
            fault.counters[name] += 1
            return True

    def _count_drop(self, fault: InstalledFault) -> bool:
        """Count one seen-and-dropped message under one lock; False once removed."""
        with self._lock:
            if fault.removed:
                return False
            fault.counters["seen"] += 1
            fault.counters["dropped"] += 1
            return True

    def _overflowed(self) -> None:
        delays = self.stages[2]
        if not delays:
            return
        first = delays[0]
        self._count(first, "overflowed")
        if not first.overflow_warned:
            first.overflow_warned = True
            log.warning("faultplane: more than %d messages held on %s; dropping the excess",
                        self.line.in_flight(), self.topic)
            self._events({"event": "delay_overflow", "topic": self.topic,
                          "fault_id": first.spec.fault_id})

    def _corrupt(self, fault: InstalledFault, msg: Any) -> Any:
        """The mutated message; ``_REFUSED`` if the mutator failed (unless it must raise)."""
        assert fault.corrupt is not None
        if not self._count(fault, "mutated"):  # removed since this message came in
            return msg
        try:
            return fault.corrupt.apply(msg)
        except Exception as exc:
            with self._lock:
                fault.counters["mutated"] -= 1
                fault.counters["errors"] += 1
                errors = fault.counters["errors"]
            raise_in_node = fault.spec.params.get("on_error") == ON_ERROR_RAISE_IN_NODE
            if errors == 1:
                log.warning("faultplane: the corrupt_topic mutator on %s raised %s: %s; %s",
                            self.topic, type(exc).__name__, exc,
                            "raising it here (on_error=raise_in_node)" if raise_in_node
                            else "its messages are not delivered while it fails")
            if errors <= MAX_ERROR_EVENTS:
                self._events({"event": "mutator_error", "topic": self.topic,
                              "fault_id": fault.spec.fault_id, "count": errors,
                              "error": f"{type(exc).__name__}: {exc}",
                              "traceback": traceback.format_exc()})
            if raise_in_node:
                raise
            return _REFUSED

    def _delays(self, node: str, source_ts: int = 0) -> tuple[float, float,
                                                                list[InstalledFault]]:
        """Total ms and jitter of the delays that apply, and those delays."""
        ms = jitter = 0.0
        applicable = []
        for f in self.stages[2]:
            if f.applies(node, source_ts):
                ms += float(f.spec.params.get("ms", 0))
                jitter += float(f.spec.params.get("jitter_ms", 0))
                applicable.append(f)
        return ms, jitter, applicable

    def _count_delay(self, delays: list[InstalledFault], name: str) -> None:
        for f in delays:
            self._count(f, name)

    # -- at a publisher
    def on_publish(self, entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> None:
        drops, corrupts, delays = self.stages
        node = entry.node
        for f in drops:
            if f.applies_to(node):
                assert f.drop is not None
                if f.drop.drops_published(entry.identity, seq):
                    if self._count_drop(f):
                        return
                else:
                    self._count(f, "seen")
        if corrupts:
            applicable = [f for f in corrupts if f.applies_to(node)]
            if applicable:
                if isinstance(msg, bytes):
                    publisher = entry.ref()
                    if publisher is not None:
                        from rclpy.serialization import deserialize_message
                        msg = deserialize_message(msg, publisher.msg_type)
                else:  # the node may reuse this object: the mutator must not edit it
                    msg = copy_message(msg)
                for f in applicable:
                    self._count(f, "seen")
                    msg = self._corrupt(f, msg)
                    if msg is _REFUSED:
                        return
        if delays:
            ms, jitter, held_by = self._delays(node)
            if held_by:
                self._count_delay(held_by, "seen")
                # A snapshot now: publishers often reuse and mutate one message object.
                # (A copy costs the publishing thread less than serializing; the release
                # serializes, in the scheduler thread.)
                data = msg if isinstance(msg, bytes) else copy_message(msg)
                if self.line.hold(ms, jitter, _safe_release(publish, data, self.topic)):
                    self._count_delay(held_by, "delayed")
                return
        if self.line.draining:  # behind the backlog a removed delay is draining
            data = msg if isinstance(msg, bytes) else copy_message(msg)
            self.line.hold(0.0, 0.0, _safe_release(publish, data, self.topic))
            return
        publish(msg)

    # -- at a subscription
    def on_receive(self, entry: SubscriptionEntry, msg: Any, info: Any,
                   deliver: Callable[[Any], Any], defer: Callable[[Callable[[], None]], None],
                   msg_type: Any) -> Any:
        drops, corrupts, delays = self.stages
        node = entry.node
        source_ts, pub_seq = _message_info_key(info)
        for f in drops:
            if f.applies(node, source_ts):
                assert f.drop is not None
                if f.drop.drops_received(source_ts, pub_seq):
                    if self._count_drop(f):
                        return None
                else:
                    self._count(f, "seen")
        applicable = [f for f in corrupts if f.applies(node, source_ts)]
        if applicable:
            raw = isinstance(msg, bytes)
            if raw:
                from rclpy.serialization import deserialize_message
                msg = deserialize_message(msg, msg_type)
            for f in applicable:  # msg is this callback's own object: no copy needed
                self._count(f, "seen")
                msg = self._corrupt(f, msg)
                if msg is _REFUSED:
                    return None
            if raw:
                from rclpy.serialization import serialize_message
                msg = serialize_message(msg)
        if delays:
            ms, jitter, held_by = self._delays(node, source_ts)
            if held_by:
                self._count_delay(held_by, "seen")
                held = msg

                def release() -> None:
                    defer(lambda: deliver(held))

                if self.line.hold(ms, jitter, _safe_release(lambda _m: release(), None,
                                                            self.topic)):
                    self._count_delay(held_by, "delayed")
                return None
        if self.line.draining:  # behind the backlog a removed delay is draining
            behind = msg
            self.line.hold(0.0, 0.0, _safe_release(
                lambda _m: defer(lambda: deliver(behind)), None, self.topic))
            return None
        return deliver(msg)


def _safe_release(publish: Callable[[Any], Any], data: Any, topic: str) -> Callable[[], None]:
    def release() -> None:
        try:
            publish(data)
        except Exception:  # e.g. the publisher was destroyed while the message was held
            log.warning("faultplane: could not release a held message on %s", topic,
                        exc_info=True)
    return release


# ---------------------------------------------------------------------- subscriptions


class _Deferred:
    """Runs released callbacks of one subscription in its node's executor thread."""

    def __init__(self, node: Any) -> None:
        from collections import deque

        self._ready: Any = deque()
        self._guard = node.create_guard_condition(self._drain)

    def __call__(self, fn: Callable[[], None]) -> None:
        self._ready.append(fn)
        self._guard.trigger()

    def _drain(self) -> None:
        while self._ready:
            fn = self._ready.popleft()
            try:
                fn()
            except Exception:
                log.exception("faultplane: a delayed subscription callback failed")


def _wrap_subscription(subscription: Any, entry: SubscriptionEntry, chain: TopicChain,
                       node: Any) -> tuple[Any, Any]:
    import inspect

    from rclpy.subscription import Subscription

    original = subscription.callback
    takes_info = subscription._callback_type == Subscription.CallbackType.WithMessageInfo
    deferred = _Deferred(node) if node is not None else None

    def deliver(msg: Any, info: Any) -> Any:
        return original(msg, info) if takes_info else original(msg)

    def defer(fn: Callable[[], None]) -> None:
        if deferred is not None:
            deferred(fn)
        else:
            fn()

    if inspect.iscoroutinefunction(original):
        async def faulted_async(msg: Any, info: Any) -> Any:
            result = chain.on_receive(entry, msg, info, lambda m: deliver(m, info), defer,
                                      subscription.msg_type)
            if inspect.isawaitable(result):
                return await result
            return result
        subscription.callback = faulted_async
    else:
        def faulted(msg: Any, info: Any) -> Any:
            return chain.on_receive(entry, msg, info, lambda m: deliver(m, info), defer,
                                    subscription.msg_type)
        subscription.callback = faulted
    return original, deferred


# ---------------------------------------------------------------------- the table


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
        self._removed: OrderedDict[str, int] = OrderedDict()
        self._chains: dict[tuple[str, str], TopicChain] = {}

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
            fault = self._build(spec, mutator_blob)
            chain = self._chains.get((spec.topic, spec.placement))
            if chain is None:
                chain = self._chains[(spec.topic, spec.placement)] = TopicChain(
                    spec.topic, spec.placement, self._events, on_drained=self._drained)
            self._check_limits(chain, spec)
            if spec.kind == "delay" and fault.here:
                chain.line.reopen()
            chain.faults.append(fault)
            chain.rebuild()
            self._faults[spec.fault_id] = fault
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
            drain = (line, _max_drain_s(fault.spec)) if released and line is not None else None
            return result, drain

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
    def describe(self) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(f.spec.to_wire(), counters=dict(f.counters), **self._matches(f))
                    for f in self._faults.values()]

    def counters(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {fid: dict(f.counters) for fid, f in self._faults.items()}

    def active_ids(self) -> list[str]:
        with self._lock:
            return list(self._faults)

    # ------------------------------------------------------------------ endpoints
    def endpoint_added(self) -> None:
        """A publisher or subscription appeared: give it the active faults of its topic."""
        with self._lock:
            for chain in list(self._chains.values()):
                self._apply(chain)

    def subscription_removed(self, subscription: Any) -> None:
        with self._lock:
            for chain in self._chains.values():
                chain.wrapped_subscriptions.pop(id(subscription), None)

    def forget_in_forked_child(self) -> None:
        # Called in a forked child with one thread: no locks (they may be held forever).
        for entry in self._registry._publishers.values():
            entry.interceptor = None
        for chain in list(self._chains.values()):
            for sub_id, (original, _) in list(chain.wrapped_subscriptions.items()):
                for entry_key, sub_entry in self._registry._subscriptions.items():
                    sub = sub_entry.ref()
                    if entry_key == sub_id and sub is not None:
                        sub._callback = original
        self._faults.clear()
        self._chains.clear()

    # ------------------------------------------------------------------ internals
    def _build(self, spec: FaultSpec, mutator_blob: str | None) -> InstalledFault:
        fault = self._build_kind(spec, mutator_blob)
        fault.here = self._pid_targeted(spec)
        fault.since_ns = time.time_ns()
        return fault

    def _build_kind(self, spec: FaultSpec, mutator_blob: str | None) -> InstalledFault:
        params = spec.params
        if spec.kind == "drop":
            rate = float(params["rate"])
            if not 0.0 <= rate <= 1.0:
                raise ValueError(f"drop rate must be within [0, 1], got {rate!r}")
            return InstalledFault(spec, drop=DropDecider(rate, int(params["seed"]), spec.topic,
                                                         int(params.get("salt", 0))))
        if spec.kind == "corrupt":
            if not mutator_blob:
                raise MutatorError("corrupt command carries no mutator")
            on_error = params.get("on_error", ON_ERROR_DROP)
            if on_error not in ON_ERROR_CHOICES:
                raise ValueError(f"unknown on_error {on_error!r}")
            return InstalledFault(spec, corrupt=Corruptor(load_mutator(mutator_blob)))
        if spec.kind == "delay":
            ms, jitter = float(params["ms"]), float(params.get("jitter_ms", 0))
            if ms < 0 or jitter < 0 or jitter > 2 * ms or ms + jitter / 2 > MAX_TOTAL_DELAY_MS:
                raise ValueError(f"invalid delay ms={ms} jitter_ms={jitter}")
            if _max_drain_s(spec) < 0:
                raise ValueError(f"invalid max_drain_ms {params.get('max_drain_ms')!r}")
            return InstalledFault(spec)
        raise ValueError(f"unknown fault kind {spec.kind!r}")

    def _check_limits(self, chain: TopicChain, spec: FaultSpec) -> None:
        kinds = [f.spec.kind for f in chain.faults] + [spec.kind]
        if kinds.count("corrupt") > MAX_CORRUPT_PER_TOPIC:
            raise FaultLimitError(f"more than {MAX_CORRUPT_PER_TOPIC} corrupt faults on "
                                  f"{spec.topic}")
        for kind in ("drop", "delay"):
            if kinds.count(kind) > MAX_DROP_DELAY_PER_TOPIC:
                raise FaultLimitError(f"more than {MAX_DROP_DELAY_PER_TOPIC} {kind} faults on "
                                      f"{spec.topic}")
        total_ms = sum(float(f.spec.params.get("ms", 0)) + float(f.spec.params.get(
            "jitter_ms", 0)) / 2 for f in [*chain.faults, InstalledFault(spec)]
            if f.spec.kind == "delay")
        if total_ms > MAX_TOTAL_DELAY_MS:
            raise ValueError(f"total delay on {spec.topic} would exceed "
                             f"{MAX_TOTAL_DELAY_MS} ms")

    def _pid_targeted(self, spec: FaultSpec) -> bool:
        return not spec.target_pids or os.getpid() in spec.target_pids

    def release_gate(self, gate: StartupGate) -> None:
        """The fault set is synced: publishers still behind ``gate`` go straight through."""
        for entry in self._registry.publishers():
            if entry.interceptor is gate:
                entry.interceptor = None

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
        if chain.placement == "publisher":
            for entry in self._registry.publishers(chain.topic):
                if active:
                    entry.interceptor = chain
                elif entry.interceptor is chain:
                    entry.interceptor = None
            return
        for sub_entry in self._registry.subscriptions(chain.topic):
            sub = sub_entry.ref()
            if sub is None:
                continue
            key = id(sub)
            if active and key not in chain.wrapped_subscriptions:
                node = self._node_of(sub_entry)
                chain.wrapped_subscriptions[key] = _wrap_subscription(sub, sub_entry, chain, node)
            elif not active and key in chain.wrapped_subscriptions:
                original, _ = chain.wrapped_subscriptions.pop(key)
                sub.callback = original

    def _node_of(self, entry: SubscriptionEntry) -> Any:
        return self._registry.node_object(entry.node)

    def _uninstall(self, fault: InstalledFault) -> tuple[int, DelayLine | None]:
        """Detach ``fault``; how many held messages its removal drains, and their line."""
        spec = fault.spec
        self._faults.pop(spec.fault_id, None)
        chain = self._chains.get((spec.topic, spec.placement))
        if chain is None:
            fault.removed = True
            return 0, None
        with chain._lock:
            fault.removed = True
        released = 0
        if spec.kind == "delay" and fault.here:
            # With another delay left, the line eases into the smaller delay; else it
            # closes: the backlog drains paced (a burst overruns KEEP_LAST queues), and
            # a publish under way queues behind it rather than hold past the removal.
            others = any(f.spec.kind == "delay" and f.here and f is not fault
                         for f in chain.faults)
            if others:
                chain.line.ease(float(spec.params.get("ms", 0))
                                + float(spec.params.get("jitter_ms", 0)) / 2,
                                _max_drain_s(spec))
            else:
                released = chain.line.close(_max_drain_s(spec))
            fault.counters["drained"] = released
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
        pubs = [e for e in self._registry.publishers(spec.topic) if fault.applies_to(e.node)]
        subs = [e for e in self._registry.subscriptions(spec.topic) if fault.applies_to(e.node)]
        if spec.placement == "publisher":
            return {"publishers": len(pubs), "subscriptions": 0}
        return {"publishers": 0, "subscriptions": len(subs)}


def _max_drain_s(spec: FaultSpec) -> float:
    return float(spec.params.get("max_drain_ms", DEFAULT_MAX_DRAIN_MS)) / 1000.0
