"""watch: what a topic carried, seen from the test, without the test creating a node.

::

    with faultplane.watch("/cmd_vel") as cmd:          # any type: looked up on the graph
        with drop_messages("/scan", 1.0) as lost:
            faultplane.reaction(cmd, stopped, to=lost, within=0.5)
        print(cmd.rate(lost.entered_at, lost.left_at))  # msgs/s over the whole block

A :class:`TopicWatch` is a subscription of a node in the coordinator's private rclpy
context (the one of :class:`~faultplane.graph.GraphView`), spun by a thread of its own.
Every message is kept as a :class:`Sample`: its arrival time, its source time and the
message. All times are unix seconds (``time.time()``), the clock of the run's timeline
(:mod:`faultplane.events`) and of the fault handles (``entered_at``, ``left_at``).

Unfaulted by default: the node's name starts with ``_faultplane``, which the in-process
agent does not register, so no fault placed at the subscriptions reaches it. A fault
placed at the publishers (the publishing process drops or delays before sending) reaches
every subscriber, this one too. ``faulted=True`` names the node like a user node: the
in-process agent faults it like any subscriber, and it sees what the graph's subscribers
see.
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from .capture.recorder import qos_matching
from .coordinator import Coordinator, resolve_coordinator
from .faults.block import UNKNOWN_TOPIC_GRACE_S, require_known_topic
from .faults.node_block import check_coordinator
from .graph import poll_graph
from .msgdefs import message_class
from .names import validate_topic_name

log = logging.getLogger("faultplane.watch")

# Samples kept per watch (the oldest go first): 1000 s of a 100 Hz topic.
HISTORY = 100_000
# QoS history depth of the watch's subscription: a backlog cap while its thread is starved.
QOS_DEPTH = 1000
# How long the start waits for the subscription to match the publishers the graph lists.
MATCH_TIMEOUT_S = 3.0
SPIN_PERIOD_S = 0.05
_names = itertools.count(1)

Predicate = Callable[[Any], object]


@dataclass(frozen=True)
class Sample:
    """One message as the watch received it.

    ``time``: its arrival (``time.time()``, the timeline's clock; the samples are kept in
arrival order, which a step of the system clock would disturb). ``source_time``: the
    message's ``header.stamp`` when it has one (non-zero), else the publisher's source
    timestamp from the middleware, else ``time``; in seconds (a node on simulated time
    stamps its headers with that clock). ``message``: the deserialised message.
    """

    time: float
    source_time: float
    message: Any


@dataclass
class PredicateError:
    """The first exception a predicate raised, with its traceback, and how often."""

    predicate: str
    error: str
    traceback: str
    count: int = 1


def private_node(coord: Coordinator, purpose: str, *, faulted: bool) -> Any:
    """A node of the test's own in the coordinator's private rclpy context (the graph
    view's): named ``_faultplane_<purpose>_...`` (the in-process agent leaves it alone),
    or ``faultplane_<purpose>_...`` with ``faulted`` (it registers it like a user node, so
    faults placed at subscriptions or clients reach it). Destroy it when done."""
    import rclpy

    prefix = "faultplane" if faulted else "_faultplane"
    name = f"{prefix}_{purpose}_{coord.session_id[:8]}_{next(_names)}"
    return rclpy.create_node(name, context=coord.graph.node.context, enable_rosout=False,
                             start_parameter_services=False)


def describe_predicate(predicate: object) -> str:
    """A predicate's name for messages and the timeline (its ``__name__``, else repr)."""
    name = getattr(predicate, "__name__", None)
    if isinstance(name, str) and name != "<lambda>":
        return name
    return repr(predicate)


def _check_time(name: str, value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
        raise TypeError(f"{name} must be a unix time in seconds (time.time()), got {value!r}")
    return float(value)


def _check_predicate(predicate: object) -> None:
    if predicate is not None and not callable(predicate):
        raise TypeError(f"predicate must be callable (message -> bool), got "
                        f"{type(predicate).__name__}")


def _arrival(sample: Sample) -> float:
    return sample.time


def _stamp_of(message: Any) -> float | None:
    header = getattr(message, "header", None)
    stamp = getattr(header, "stamp", None)
    sec, nanosec = getattr(stamp, "sec", None), getattr(stamp, "nanosec", None)
    if isinstance(sec, int) and isinstance(nanosec, int) and (sec or nanosec):
        return sec + nanosec * 1e-9
    return None


class TopicWatch:
    """The messages of one topic since the watch started; see :func:`watch`.

    ``topic``, ``type`` (``pkg/msg/Name``), ``faulted``, ``node`` (its node's name),
    ``started_at``; ``count`` (messages received), ``samples()`` (a copy), ``closed``.
    Thread-safe: the messages arrive in the watch's own thread.
    """

    def __init__(self, topic: str, *, coordinator: Coordinator | None = None,
                 faulted: bool = False) -> None:
        validate_topic_name(topic)
        if not isinstance(faulted, bool):
            raise TypeError(f"faulted must be a bool, got {type(faulted).__name__}")
        self.topic = topic
        self.faulted = faulted
        self.coordinator = resolve_coordinator(check_coordinator(coordinator))
        self.type = self._find_type()
        self._lock = threading.Condition()
        # In arrival order (so bisected by time); the oldest are cut in batches, and
        # _cut counts them, so that count - len(_samples) == _cut.
        self._samples: list[Sample] = []
        self._cut = 0
        self._count = 0
        self._errors: dict[int, PredicateError] = {}
        self._stop = threading.Event()
        self.closed = False
        self.node = ""
        self.started_at = time.time()
        self._open()
        self.coordinator.close_at_stop(self.close)

    # ------------------------------------------------------------------ start
    def _find_type(self) -> str:
        coord = self.coordinator
        require_known_topic(coord, self.topic)
        types = poll_graph(lambda: coord.graph.topics().get(self.topic, []), bool,
                           time.monotonic() + UNKNOWN_TOPIC_GRACE_S)
        if not types:
            raise LookupError(f"topic {self.topic!r}: an agent reports it but the ROS graph "
                              f"lists no type for it yet (waited {UNKNOWN_TOPIC_GRACE_S} s)")
        if len(types) > 1:
            log.warning("faultplane watch: %s has several types %s: watching %s", self.topic,
                        types, types[0])
        return str(types[0])

    def _open(self) -> None:
        from rclpy.executors import SingleThreadedExecutor

        context = self.coordinator.graph.node.context
        try:
            msg_type = message_class(self.type)
        except (ValueError, ImportError, AttributeError) as exc:
            raise TypeError(f"topic {self.topic!r}: its type {self.type} cannot be imported "
                            f"in this process ({type(exc).__name__}: {exc})") from None
        node = private_node(self.coordinator, "watch", faulted=self.faulted)
        self.node = str(node.get_fully_qualified_name())
        try:
            publishers = [p for p in node.get_publishers_info_by_topic(self.topic)
                          if not str(p.node_name).startswith("_faultplane")]
            self._subscription = node.create_subscription(
                msg_type, self.topic, self._on_message,  # type: ignore[arg-type]
                qos_matching(publishers, QOS_DEPTH))
            self._executor = SingleThreadedExecutor(context=context)
            self._executor.add_node(node)
        except BaseException:
            node.destroy_node()  # type: ignore[no-untyped-call]
            raise
        self._node = node
        self._thread = threading.Thread(target=self._spin, daemon=True,
                                        name=f"faultplane-watch{self.topic}")
        self._thread.start()
        deadline = time.monotonic() + MATCH_TIMEOUT_S
        while self._subscription.get_publisher_count() < len(publishers):
            if time.monotonic() >= deadline:
                log.warning("faultplane watch: %s not matched with every publisher after "
                            "%.1f s; watching anyway", self.topic, MATCH_TIMEOUT_S)
                break
            self._stop.wait(0.01)

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self._executor.spin_once(timeout_sec=SPIN_PERIOD_S)
            except Exception:
                if self._stop.is_set() or not self._node.context.ok():
                    return
                log.exception("faultplane watch: spinning %s failed", self.topic)

    def _on_message(self, message: Any, info: Any) -> None:
        now = time.time()
        stamp = _stamp_of(message)
        if stamp is None:
            source = info.get("source_timestamp") if isinstance(info, dict) else None
            stamp = source * 1e-9 if source else now
        with self._lock:
            self._samples.append(Sample(now, stamp, message))
            self._count += 1
            if len(self._samples) > HISTORY + HISTORY // 10:
                excess = len(self._samples) - HISTORY
                del self._samples[:excess]
                self._cut += excess
            self._lock.notify_all()

    # ------------------------------------------------------------------ reading
    @property
    def count(self) -> int:
        """Messages received since the start (also those the history forgot)."""
        with self._lock:
            return self._count

    def samples(self, start: float | None = None, end: float | None = None) -> list[Sample]:
        """The samples that arrived in ``[start, end]`` (default: all kept), oldest first."""
        low, high = _check_time("start", start), _check_time("end", end)
        with self._lock:
            first = 0 if low is None else bisect.bisect_left(self._samples, low, key=_arrival)
            last = len(self._samples) if high is None else \
                bisect.bisect_right(self._samples, high, key=_arrival)
            return self._samples[first:last]

    def latest(self) -> Sample | None:
        """The last sample received, or None."""
        with self._lock:
            return self._samples[-1] if self._samples else None

    def _window(self, start: float | None, end: float | None) -> tuple[float, float]:
        low = _check_time("start", start)
        high = _check_time("end", end)
        low = self.started_at if low is None else low
        high = time.time() if high is None else high
        if high < low:
            raise ValueError(f"end ({high}) is before start ({low})")
        return low, high

    def rate(self, start: float | None = None, end: float | None = None) -> float:
        """Messages per second that arrived in ``[start, end]`` (default: the watch's
        start, now); 0.0 for an empty window."""
        low, high = self._window(start, end)
        if high == low:
            return 0.0
        return len(self.samples(low, high)) / (high - low)

    def gap_max(self, start: float | None = None, end: float | None = None) -> float:
        """The longest time without a message in ``[start, end]``, in seconds, counting
        from ``start`` to the first arrival and from the last one to ``end`` (a topic that
        went silent has the silence as its gap)."""
        low, high = self._window(start, end)
        times = [low, *(s.time for s in self.samples(low, high)), high]
        return max(b - a for a, b in itertools.pairwise(times))

    def all(self, predicate: Predicate | None = None, start: float | None = None,
            end: float | None = None) -> list[Sample]:
        """The samples in ``[start, end]`` whose message satisfies ``predicate`` (all
        with None). A predicate that raises counts as False (see :meth:`first`)."""
        _check_predicate(predicate)
        window = self.samples(start, end)
        if predicate is None:
            return window
        return [s for s in window if self._holds(predicate, s)]

    def first(self, predicate: Predicate | None = None, *, after: float | None = None,
              timeout: float = 5.0) -> Sample:
        """The first sample that arrived at or after ``after`` (default: the watch's
        start) whose message satisfies ``predicate`` (any message with None), waiting up
        to ``timeout`` seconds for it (``0``: only what arrived already).

        Raises TimeoutError saying what was seen instead. A predicate that raises counts
        as False for that message and the watch keeps working: the first error is logged
        once with its traceback, and is in the TimeoutError.
        """
        _check_predicate(predicate)
        since = _check_time("after", after)
        since = self.started_at if since is None else since
        if isinstance(timeout, bool) or not isinstance(timeout, int | float) or \
                not timeout >= 0:
            raise ValueError(f"timeout must be a number of seconds >= 0, got {timeout!r}")
        deadline = time.monotonic() + timeout
        with self._lock:  # the number (since the start) of the next sample to evaluate
            position = self._cut + bisect.bisect_left(self._samples, since, key=_arrival)
        while True:
            with self._lock:
                fresh = self._samples[max(0, position - self._cut):]
                position = self._count
            for sample in fresh:  # evaluated outside the lock: a predicate may be slow
                if sample.time < since:  # ``after`` is still to come: arrivals before it
                    continue
                if predicate is None or self._holds(predicate, sample):
                    return sample
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.closed:
                raise TimeoutError(self.describe_miss(predicate, since, timeout))
            with self._lock:
                if self._count == position:
                    self._lock.wait(min(remaining, SPIN_PERIOD_S))

    def _holds(self, predicate: Predicate, sample: Sample) -> bool:
        try:
            return bool(predicate(sample.message))
        except Exception as exc:
            key = id(predicate)
            with self._lock:
                known = self._errors.get(key)
                if known is not None:
                    known.count += 1
                    return False
                self._errors[key] = PredicateError(
                    describe_predicate(predicate), f"{type(exc).__name__}: {exc}",
                    traceback.format_exc())
            log.error("faultplane watch %s: predicate %s raised (counted as False; logged "
                      "once):\n%s", self.topic, describe_predicate(predicate),
                      traceback.format_exc())
            return False

    def predicate_error(self, predicate: Predicate) -> PredicateError | None:
        """The first exception ``predicate`` raised on this watch, if it did."""
        with self._lock:
            return self._errors.get(id(predicate))

    def describe_miss(self, predicate: Predicate | None, since: float, waited: float) -> str:
        """What was seen instead of a message satisfying ``predicate`` since ``since``."""
        now = time.time()
        seen = self.samples(since, now)
        what = "message" if predicate is None else \
            f"message satisfying {describe_predicate(predicate)}"
        lines = [f"{self.topic}: no {what} within {waited:.3f} s: {len(seen)} message(s) "
                 f"arrived, longest gap {self.gap_max(since, max(since, now)):.3f} s"]
        for sample in seen[-3:]:
            text = repr(sample.message)
            text = text if len(text) <= 300 else text[:297] + "..."
            lines.append(f"  last at +{sample.time - since:.3f} s: {text}")
        if not seen:
            latest = self.latest()
            lines.append("  nothing since; the last before: "
                         + (f"{latest.time - since:+.3f} s" if latest else "none ever"))
        error = self.predicate_error(predicate) if predicate is not None else None
        if error is not None:
            lines.append(f"  the predicate raised {error.count} time(s), first: {error.error}"
                         f"\n{error.traceback}")
        return "\n".join(lines)

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        """Stop watching (idempotent); what was received stays readable."""
        if self.closed:
            return
        self.closed = True
        self._stop.set()
        self.coordinator.forget_at_stop(self.close)
        self._thread.join(5.0)
        with contextlib.suppress(Exception):
            self._executor.shutdown(timeout_sec=1.0)
        with contextlib.suppress(Exception):
            self._node.destroy_node()  # type: ignore[no-untyped-call]
        with self._lock:
            self._lock.notify_all()

    def __enter__(self) -> TopicWatch:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"<TopicWatch {self.topic} {self.type} faulted={self.faulted} "
                f"count={self.count}{' closed' if self.closed else ''}>")


def watch(topic: str, *, coordinator: Coordinator | None = None,
          faulted: bool = False) -> TopicWatch:
    """Watch ``topic`` from the test: a :class:`TopicWatch`, receiving from now on.

    The type is the one the ROS graph lists (any message type). ``coordinator``: the run
    (default: the current one). ``faulted``: see the module's docstring (default False:
    faults placed at the subscriptions do not reach the watch). Close it with
    ``close()`` or use it as a context manager; the coordinator's stop closes it too.

    Raises UnknownTopicError (a ValueError) for a topic no node uses, listing the
    topics there are; ValueError/TypeError for a bad name or argument.
    """
    return TopicWatch(topic, coordinator=coordinator, faulted=faulted)
