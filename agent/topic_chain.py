"""A topic's chain of active faults in this process, and the subscription wrapping.

A topic's chain runs the stages of its active faults in their fixed order (drop,
corrupt, duplicate, reorder, delay: see ``faultplane_agent.interceptors``); a stage that
emits several messages for one has each passed through the stages after it. A chain
sits either at this process's publishers of the topic (placement ``publisher``) or at
its subscriptions (placement ``subscriber``, used when some publisher of the topic has
no agent); the coordinator decides, so each message is faulted once.

A fault narrowed with ``pids=`` to other processes is installed here (for its ack and
its tombstone) but never applied: only faults targeting this process are in the chain's
stages. At a publisher, a mutator gets a copy of the message (the node may reuse its
object) and a held message is a serialized snapshot. At a subscription, a message
published before the fault was installed here passes unfaulted, as it did at a
publisher (a latched sample a late joiner receives, messages in flight at entry).

At a publisher, what its publishes run through is the chain's ``PublisherPlan`` for it
(its interceptor): the stages and the faults that apply to its node, made when the chain
is attached (at every install and removal), so ``nodes=`` is not checked per message.
Its leading common stages may run in C (``faultplane_agent.fast_plan``).
"""

from __future__ import annotations

import inspect
import logging
import threading
import weakref
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from . import fast_plan, interceptors
from .atomic import STRAIGHT_LINE_ATOMIC
from .interceptors import CONSUMED, Defer, Deliver, Several, Stage, StageLifecycle
from .interceptors.corrupt import copy_message
from .interceptors.delay import DelayLine, release_safely
from .protocol import FaultSpec
from .registry import PublisherEntry, SubscriptionEntry
from .rules import COUNTER_NAMES

log = logging.getLogger("faultplane.agent.chain")

# Counts without the chain's lock where a straight-line run of bytecode is atomic.
COUNTS_UNDER_GIL = STRAIGHT_LINE_ATOMIC

StageT = TypeVar("StageT", bound=StageLifecycle)

EventSink = Callable[[dict[str, Any]], None]


@dataclass(eq=False)
class InstalledFault:
    spec: FaultSpec
    # What the kind's stage built for this fault (a drop's decider, a corrupt's mutator).
    state: Any = None
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTER_NAMES, 0))
    # False when ``pids=`` names other processes only: installed, never applied here.
    here: bool = True
    # The fault's entry (its spec's ``entered_ns``), else time.time_ns() at installation:
    # at a subscription, messages published (source timestamp) before it pass unfaulted,
    # as they did at a publisher.
    since_ns: int = 0
    overflow_warned: bool = False
    # Set (under the chain's lock) when the fault is uninstalled: a publish that read
    # the chain's stages (or its publisher's plan) before then no longer applies it, as
    # every count checks it with its increments in one atomic run (``TopicChain.count``),
    # so the counters taken at removal are final and no message is faulted after the
    # removal's ack.
    removed: bool = False

    def applies_to(self, node: str) -> bool:
        nodes = self.spec.target_nodes
        return not nodes or node in nodes

    def applies(self, node: str, source_ts: int) -> bool:
        """At a subscription: also not to a message published before the installation.

        A source timestamp of 0 (unknown) counts as after it.
        """
        return self.applies_to(node) and not 0 < source_ts < self.since_ns


# (stage, the faults of its kind applied here, whether some of them name nodes).
StageList = tuple[tuple[Stage, tuple[InstalledFault, ...], bool], ...]


def group_by_stage(faults: Iterable[InstalledFault], stages: Iterable[StageT]
                   ) -> tuple[tuple[StageT, tuple[InstalledFault, ...]], ...]:
    """Each of ``stages`` with its kind's faults that apply in this process (in order;
    stages without any left out). One pass over the faults, not one per stage: a chain
    is rebuilt on every install and removal."""
    by_kind: dict[str, list[InstalledFault]] = {}
    for fault in faults:
        if fault.here:
            by_kind.setdefault(fault.spec.kind, []).append(fault)
    if not by_kind:
        return ()
    return tuple((stage, tuple(by_kind[stage.kind])) for stage in stages
                 if stage.kind in by_kind)


def _message_info_key(info: Any) -> tuple[int, int]:
    if isinstance(info, dict):
        return int(info.get("source_timestamp", 0)), int(info.get("publication_sequence_number", 0))
    return (int(getattr(info, "source_timestamp", 0)),
            int(getattr(info, "publication_sequence_number", 0)))


@dataclass(eq=False)
class WrappedSubscription:
    """A subscription whose callback this chain replaced, and how to put it back."""

    ref: weakref.ReferenceType[Any]
    original: Any
    deferred: Any

    def restore(self, *, now: bool = False) -> None:
        """The original callback again, through rclpy's setter (it sets the callback type).

        rclpy reads the callback type when it takes a message and the callback when it
        runs it: a message taken under the wrapper (with its info) may run after the
        swap. A one-argument original is therefore first given a bridge that takes
        either form, and restored itself from the node's executor (where no take of the
        subscription is half done); ``now`` (a forked child) restores at once. While
        released messages wait for the executor (a removed delay's drain), the bridge
        queues what it takes behind them, so no newer message overtakes one of them.
        """
        subscription = self.ref()
        if subscription is None:
            return
        original, deferred = self.original, self.deferred
        with_info = takes_message_info(original)
        if now or deferred is None or (with_info and not deferred.pending):
            subscription.callback = original
            return
        # Messages released but not delivered yet (a delay's drain) go first: what the
        # bridge takes meanwhile queues behind them (not for a coroutine: as before).
        queues = not inspect.iscoroutinefunction(original)

        def bridge(msg: Any, info: Any = None) -> Any:
            if queues and deferred.pending:
                deferred(lambda: original(msg, info) if with_info else original(msg))
                return None
            return original(msg, info) if with_info else original(msg)

        bridge.__signature__ = _WITH_INFO  # type: ignore[attr-defined]
        bridge.faultplane_original = original  # type: ignore[attr-defined]
        subscription.callback = bridge

        def finish() -> None:
            if subscription.callback is bridge:
                subscription.callback = original

        self.deferred(finish)


class TopicChain:
    """The active faults of one topic at one placement, in this process."""

    def __init__(self, topic: str, placement: str, events: EventSink,
                 on_drained: Callable[[TopicChain], None] | None = None) -> None:
        self.topic = topic
        self.placement = placement
        self.emit = events
        self._lock = threading.Lock()
        self._acquire = self._lock.acquire
        self._release = self._lock.release
        self.faults: list[InstalledFault] = []
        # In chain order; only stages with faults.
        self.stages: StageList = ()
        # Stage order -> the stages after it (for a stage that passes on several messages).
        self._following: dict[int, StageList] = {}
        # The topic's ordered release line, for the stages that hold messages. While a
        # removed delay's backlog drains, the chain stays attached (with or without
        # faults) so that new messages queue behind it.
        self.line = DelayLine(topic, on_overflow=self._overflowed,
                              on_drained=(lambda: on_drained(self)) if on_drained else None)
        self.wrapped_subscriptions: dict[int, WrappedSubscription] = {}

    def rebuild(self) -> None:
        stages = tuple((stage, faults, any(f.spec.target_nodes for f in faults))
                       for stage, faults in group_by_stage(self.faults, interceptors.stages()))
        self._following = {s[0].order: stages[i + 1:] for i, s in enumerate(stages)}
        self.stages = stages

    def others_of_kind(self, fault: InstalledFault) -> list[InstalledFault]:
        """The faults of ``fault``'s kind applied here, ``fault`` left out."""
        return [f for f in self.faults
                if f.spec.kind == fault.spec.kind and f.here and f is not fault]

    # -- counting (the stages' only way to change a fault's counters)
    #
    # Without a lock where CPython makes it atomic (``faultplane_agent.atomic``): from the
    # ``removed`` check to the last increment there is no call and no backward jump, the
    # only places where CPython (3.11+, with the GIL) switches threads, so a count and a
    # removal (``mark_removed``) are ordered as with a lock: the counters taken at the
    # removal are final. Keep these bodies straight-line (tests/test_counting.py checks).
    def _count_unlocked(self, fault: InstalledFault, name: str, second: str | None = None,
                        *more: str) -> bool:
        if more:  # three names or more (nested duplicates): a loop, so under the lock
            return self._count_locked(fault, name, second, *more)
        if fault.removed:
            return False
        counters = fault.counters
        counters[name] += 1
        if second is not None:
            counters[second] += 1
        return True

    def _count_locked(self, fault: InstalledFault, name: str, second: str | None = None,
                      *more: str) -> bool:
        names = (name,) if second is None else (name, second, *more)
        # acquire/release, not ``with``: a third of the cost on this per-message path.
        self._acquire()
        try:
            if fault.removed:
                return False
            counters = fault.counters
            for each in names:
                counters[each] += 1
            return True
        finally:
            self._release()

    def _count_choice_unlocked(self, fault: InstalledFault, chosen: object, name: str) -> bool:
        if fault.removed:
            return False
        counters = fault.counters
        counters["seen"] += 1
        if chosen:
            counters[name] += 1
            return True
        return False

    def _count_choice_locked(self, fault: InstalledFault, chosen: object, name: str) -> bool:
        self._acquire()
        try:
            return self._count_choice_unlocked(fault, chosen, name)
        finally:
            self._release()

    if COUNTS_UNDER_GIL:
        count = _count_unlocked
        count_choice = _count_choice_unlocked
    else:
        count = _count_locked
        count_choice = _count_choice_locked
    count.__doc__ = ("Count one event per name of ``fault`` (one to three and more names); "
                     "False once it is removed.")
    count_choice.__doc__ = ("One ``seen`` of ``fault``, and one ``name`` if ``chosen``: whether "
                            "the chosen action is to be taken (False when not chosen, or once "
                            "``fault`` is removed).")

    def count_each(self, faults: Iterable[InstalledFault], name: str) -> None:
        for f in faults:
            self.count(f, name)

    def move_count(self, fault: InstalledFault, source: str, target: str) -> int:
        """Move one count of ``fault`` from ``source`` to ``target``; the new ``target``."""
        with self._lock:
            fault.counters[source] -= 1
            fault.counters[target] += 1
            return fault.counters[target]

    def mark_removed(self, fault: InstalledFault) -> None:
        """From now on nothing counts for ``fault`` (see ``InstalledFault.removed``)."""
        with self._lock:
            fault.removed = True

    def _overflowed(self) -> None:
        holding = next((faults for stage, faults, _ in self.stages if stage.holds), ())
        if not holding:
            return
        first = holding[0]
        self.count(first, "overflowed")
        if not first.overflow_warned:
            first.overflow_warned = True
            log.warning("faultplane: more than %d messages held on %s; dropping the excess",
                        self.line.in_flight(), self.topic)
            self.emit({"event": "delay_overflow", "topic": self.topic,
                       "fault_id": first.spec.fault_id})

    def stages_after(self, stage: Stage, stages: StageList | None = None) -> StageList:
        """The stages that come after ``stage`` (of ``stages``, default the chain's)."""
        if stages is None:
            following = self._following.get(stage.order)
            if following is not None:
                return following
            stages = self.stages
        return tuple(s for s in stages if s[0].order > stage.order)

    # -- at a publisher
    def plan_for(self, entry: PublisherEntry) -> Any:
        """What ``entry``'s publishes run through until the next rebuild (its interceptor):
        a ``PublisherPlan``, or a C plan of its leading stages (``fast_plan``)."""
        node = entry.node
        planned = []
        last = None
        for stage, faults, narrowed in self.stages:
            applicable = tuple(f for f in faults if f.applies_to(node)) if narrowed else faults
            if applicable:
                planned.append((stage, applicable))
                last = stage
        return fast_plan.plan(self, entry, tuple((stage, faults, stage.holds and stage is not last)
                                                 for stage, faults in planned), PublisherPlan)

    def on_publish(self, entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None], stages: StageList | None = None) -> None:
        """Run ``msg`` through ``stages`` (default: the chain's), then publish it.

        A stage that ``holds`` is given, as its ``publish``, what sends a message it held
        through the stages after it (those of the moment it is released), then out.
        """
        stages = self.stages if stages is None else stages
        for stage, faults, narrowed in stages:
            applicable = [f for f in faults if f.applies_to(entry.node)] if narrowed else faults
            if applicable:
                onward = (self.publish_onward(stage, entry, seq, publish)
                          if stage.holds and stage is not stages[-1][0] else publish)
                msg = stage.on_publish(self, applicable, entry, seq, msg, onward)
                if msg is CONSUMED:
                    return
                if type(msg) is Several:
                    rest = self.stages_after(stage, stages)
                    for item, _ in msg.items:
                        self.on_publish(entry, seq, item, publish, rest)
                    return
        if self.line.draining:  # behind the backlog a removed delay is draining
            data = msg if isinstance(msg, bytes) else copy_message(msg)
            self.line.hold(0.0, 0.0, release_safely(publish, data, self.topic))
            return
        publish(msg)

    def publish_onward(self, stage: Stage, entry: PublisherEntry, seq: int,
                       publish: Callable[[Any], None]) -> Callable[[Any], None]:
        """What a holding ``stage`` publishes a held message with: the stages after it,
        then ``publish``."""
        return lambda held: self.pass_on(stage, entry, seq, held, publish)

    def pass_on(self, stage: Stage, entry: PublisherEntry, seq: int, msg: Any,
                publish: Callable[[Any], None]) -> None:
        """``msg`` through the stages after ``stage``, then published (a held message)."""
        self.on_publish(entry, seq, msg, publish, self.stages_after(stage))

    # -- at a subscription
    def on_receive(self, entry: SubscriptionEntry, msg: Any, info: Any,
                   deliver: Callable[[Any], Any], defer: Defer, msg_type: Any) -> Any:
        return self.receive(self.stages, entry.node, _message_info_key(info), msg, deliver,
                            defer, msg_type)

    def pass_on_received(self, stage: Stage, key: tuple[int, int], msg: Any, deliver: Deliver,
                         defer: Defer, msg_type: Any) -> Any:
        """``msg`` through the stages after ``stage``, then delivered (a held message)."""
        return self.receive(self.stages_after(stage), defer.entry.node, key, msg, deliver,
                            defer, msg_type)

    def receive(self, stages: StageList, node: str, key: tuple[int, int], msg: Any,
                deliver: Deliver, defer: Defer, msg_type: Any) -> Any:
        """Run ``stages`` on a received message, then deliver what is left of it (a holding
        stage's ``deliver`` sends what it held through the stages after it)."""
        source_ts = key[0]
        for stage, faults, _ in stages:
            applicable = [f for f in faults if f.applies(node, source_ts)]
            if applicable:
                onward = (self._receive_onward(stage, key, deliver, defer, msg_type)
                          if stage.holds and stage is not stages[-1][0] else deliver)
                msg = stage.on_receive(self, applicable, key, msg, onward, defer, msg_type)
                if msg is CONSUMED:
                    return None
                if type(msg) is Several:
                    rest = self.stages_after(stage, stages)
                    return in_order([self.receive(rest, node, key, item, own or deliver, defer,
                                                  msg_type) for item, own in msg.items])
        if self.line.draining:  # behind the backlog a removed delay is draining
            behind = msg
            self.line.hold(0.0, 0.0, release_safely(
                lambda _m: defer(lambda: deliver(behind)), None, self.topic))
            return None
        if defer.pending:  # behind released messages the executor has not delivered yet
            last = msg
            defer(lambda: deliver(last))
            return None
        return deliver(msg)

    def _receive_onward(self, stage: Stage, key: tuple[int, int], deliver: Deliver,
                        defer: Defer, msg_type: Any) -> Deliver:
        return lambda held: self.pass_on_received(stage, key, held, deliver, defer, msg_type)


class PublisherPlan:
    """One publisher's view of a topic chain, resolved once per rebuild of the chain (per
    revision of the fault table): the stages with the faults that apply to its node
    (``nodes=`` checked here, not per message), and whether each passes held messages
    on. It is the publisher's ``interceptor`` while the chain is attached."""

    __slots__ = ("chain", "stages")

    def __init__(self, chain: TopicChain,
                 stages: tuple[tuple[Stage, tuple[InstalledFault, ...], bool], ...]) -> None:
        self.chain = chain
        # (stage, its faults that apply to this publisher, whether it holds messages that
        # go through stages after it).
        self.stages = stages

    def on_publish(self, entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> None:
        """``TopicChain.on_publish`` with this publisher's stages (the same outcome)."""
        chain = self.chain
        for stage, faults, onward in self.stages:
            msg = stage.on_publish(chain, faults, entry, seq, msg,
                                   chain.publish_onward(stage, entry, seq, publish)
                                   if onward else publish)
            if msg is CONSUMED:
                return
            if type(msg) is Several:
                rest = chain.stages_after(stage)
                if rest or chain.line.draining:
                    for item, _ in msg.items:
                        chain.on_publish(entry, seq, item, publish, rest)
                else:  # the last stage (a duplicate, a reorder's release): out in order
                    for item, _ in msg.items:
                        publish(item)
                return
        if chain.line.draining:
            chain.on_publish(entry, seq, msg, publish, ())  # queues it behind the backlog
            return
        publish(msg)


def is_plan_of(interceptor: Any, chain: TopicChain) -> bool:
    """Whether ``interceptor`` (a publisher's) is a plan of ``chain`` (in Python or in C)."""
    return (isinstance(interceptor, (PublisherPlan, *fast_plan.PLAN_TYPES))
            and getattr(interceptor, "chain", None) is chain)


def in_order(results: list[Any]) -> Any:
    """What a callback delivered several times returns: an awaitable of all, if async."""
    awaitables = [r for r in results if inspect.isawaitable(r)]
    if not awaitables:
        return results[-1] if results else None

    async def each() -> Any:
        last = None
        for awaitable in awaitables:
            last = await awaitable
        return last
    return each()


# ---------------------------------------------------------------------- subscriptions


class Deferred:
    """Runs released callbacks of one subscription in its node's executor thread."""

    def __init__(self, node: Any) -> None:
        self._ready: deque[Callable[[], None]] = deque()
        # Deferred and not yet run to the end (the one running counts: with a
        # multi-threaded executor a take may happen meanwhile).
        self._outstanding = 0
        self._count_lock = threading.Lock()
        self._guard = node.create_guard_condition(self._drain)

    def __call__(self, fn: Callable[[], None]) -> None:
        with self._count_lock:
            self._outstanding += 1
        self._ready.append(fn)
        self._guard.trigger()

    @property
    def pending(self) -> bool:
        return self._outstanding > 0

    def _drain(self) -> None:
        while self._ready:
            fn = self._ready.popleft()
            try:
                fn()
            except Exception:
                log.exception("faultplane: a delayed subscription callback failed")
            finally:
                with self._count_lock:
                    self._outstanding -= 1


class _DeferTo:
    """A subscription's ``Defer``: into its node's executor (or now, without a node)."""

    def __init__(self, entry: SubscriptionEntry, deferred: Deferred | None) -> None:
        self.entry = entry
        self._deferred = deferred

    def __call__(self, fn: Callable[[], None]) -> None:
        if self._deferred is not None:
            self._deferred(fn)
        else:
            fn()

    @property
    def pending(self) -> bool:
        return self._deferred is not None and self._deferred.pending


def takes_message_info(callback: Any) -> bool:
    """Whether rclpy calls ``callback`` with ``(msg, info)``: as its callback setter decides."""
    try:
        inspect.signature(callback).bind(object())
        return False
    except TypeError:
        pass
    try:
        inspect.signature(callback).bind(object(), object())
        return True
    except TypeError:
        return False


# What rclpy's callback setter must see of a wrapper: two arguments (it then takes each
# message with its info), though the wrapper also takes a message alone (below).
_WITH_INFO = inspect.Signature([
    inspect.Parameter("msg", inspect.Parameter.POSITIONAL_OR_KEYWORD),
    inspect.Parameter("info", inspect.Parameter.POSITIONAL_OR_KEYWORD)])

# One Deferred (one guard condition on the node) per subscription, however often it is
# wrapped: a guard condition per wrap would grow the node's wait set with every block.
_deferreds: weakref.WeakKeyDictionary[Any, Deferred] = weakref.WeakKeyDictionary()


def wrap_subscription(subscription: Any, entry: SubscriptionEntry, chain: TopicChain,
                      node: Any) -> WrappedSubscription:
    """Route ``subscription``'s messages through ``chain``; how to undo it.

    A message rclpy took just before the swap (without its info, for a one-argument
    callback) runs the wrapper with the message alone: it was taken before the fault,
    and goes to the original as it is.
    """
    # A bridge still waiting to be replaced by its original (see restore) stands for it.
    original = getattr(subscription.callback, "faultplane_original", subscription.callback)
    takes_info = takes_message_info(original)
    deferred = _deferreds.get(subscription)
    if deferred is None and node is not None:
        deferred = _deferreds[subscription] = Deferred(node)

    def deliver(msg: Any, info: Any) -> Any:
        return original(msg, info) if takes_info else original(msg)

    defer = _DeferTo(entry, deferred)

    if inspect.iscoroutinefunction(original):
        async def faulted_async(msg: Any, info: Any = None) -> Any:
            if info is None:
                return await original(msg)
            result = chain.on_receive(entry, msg, info, lambda m: deliver(m, info), defer,
                                      subscription.msg_type)
            if inspect.isawaitable(result):
                return await result
            return result
        faulted_async.__signature__ = _WITH_INFO  # type: ignore[attr-defined]
        subscription.callback = faulted_async
    else:
        def faulted(msg: Any, info: Any = None) -> Any:
            if info is None:
                return original(msg)
            return chain.on_receive(entry, msg, info, lambda m: deliver(m, info), defer,
                                    subscription.msg_type)
        faulted.__signature__ = _WITH_INFO  # type: ignore[attr-defined]
        subscription.callback = faulted
    return WrappedSubscription(weakref.ref(subscription), original, deferred)
