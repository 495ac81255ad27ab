"""delay: hold messages and release them later, in per-topic FIFO order.

One ``DelayScheduler`` thread per process serves every delayed topic from a heap, instead
of a ``threading.Timer`` per message (which falls behind by ~100 ms at 2 kHz). Each topic
has a ``DelayLine``: a FIFO of held messages whose release times never decrease, so jitter
never reorders a topic (a message is released no earlier than its predecessor). When the
delay is removed, the backlog drains paced (``DelayLine.close``), not in one burst.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..rules import held_ms, max_drain_s
from ..schedules import ScheduledValue
from . import CONSUMED, BaseStage, Defer, Deliver, register
from .corrupt import copy_message

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

log = logging.getLogger("faultplane.agent.delay")

MAX_IN_FLIGHT = 1024
# Released at least this many times faster than published: the backlog shrinks as fast
# as the stream comes, so a drain lasts at most as long as the backlog it sheds.
MIN_DRAIN_SPEEDUP = 2.0


class DelayScheduler:
    """A single thread that releases held messages of every topic at their due time."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, DelayLine]] = []
        self._counter = itertools.count()
        self._cond = threading.Condition(threading.Lock())
        self._thread: threading.Thread | None = None

    def wake_at(self, due: float, line: DelayLine) -> None:
        with self._cond:
            heapq.heappush(self._heap, (due, next(self._counter), line))
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="faultplane-delay",
                                                daemon=True)
                self._thread.start()
            if self._heap[0][2] is line and self._heap[0][0] == due:
                self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    if not self._heap:
                        self._cond.wait()
                        continue
                    due = self._heap[0][0]
                    wait = due - time.monotonic()
                    if wait <= 0:
                        _, _, line = heapq.heappop(self._heap)
                        break
                    self._cond.wait(wait)
            try:
                line.release_due(time.monotonic())
            except Exception:  # a failing release must not stop the other topics
                log.exception("faultplane delay release failed")


_scheduler: DelayScheduler | None = None
_scheduler_lock = threading.Lock()


def scheduler() -> DelayScheduler:
    """The process's one delay scheduler (created on first use)."""
    global _scheduler
    with _scheduler_lock:
        if _scheduler is None:
            _scheduler = DelayScheduler()
        return _scheduler


class DelayLine:
    """The held messages of one topic (in one process), released in order.

    When delay goes away (:meth:`close`, the topic's last delay fault is removed) or
    shrinks (:meth:`ease`, a nested one is removed), the backlog is not released in one
    burst, which would overrun the KEEP_LAST queues of publishers and subscribers: it is
    released on a *pace*, the messages' own publish spacing divided by a speed-up of at
    least 2, chosen so that the line has caught up with real time within ``max_drain_s``.
    Messages published meanwhile queue behind on the same pace, so order holds.
    """

    def __init__(self, topic: str, on_overflow: Callable[[], None] | None = None,
                 on_drained: Callable[[], None] | None = None) -> None:
        self.topic = topic
        # (due, held at, release); both times monotonic, neither ever decreases.
        self._queue: deque[tuple[float, float, Callable[[], None]]] = deque()
        self._lock = threading.Lock()
        self._last_due = 0.0
        self._rng: random.Random | None = None  # made on first jitter: seeding reads urandom
        self._on_overflow = on_overflow
        # Set by close() when the topic's last delay fault goes: a publish that was
        # already under way then sends its message at once (or, while the backlog
        # drains, behind it) instead of holding it.
        self._closed = False
        # While easing or draining: (anchor due, anchor held-at, speed-up); a message
        # held at p is due no earlier than anchor_due + (p - anchor_held) / speed.
        self._pace: tuple[float, float, float] | None = None
        # Made by close() when a drain begins (most lines never drain: one fewer object
        # per install); None or set: nothing to wait for.
        self._drained: threading.Event | None = None
        # True from close() until its backlog is out: messages must still queue behind it
        # (read without the lock on the publish path). ``on_drained`` runs at its end.
        self.draining = False
        self._on_drained = on_drained
        self.lateness: deque[float] = deque(maxlen=4096)  # seconds, for benchmarks

    def in_flight(self) -> int:
        return len(self._queue)

    def hold(self, ms: float, jitter_ms: float, release: Callable[[], None]) -> bool:
        """Schedule ``release`` after ``ms ± jitter_ms/2``; False if the line is full.

        On a closed line with nothing left to drain ``release`` runs now, in the
        caller's thread (False too).
        """
        offset = ms
        if jitter_ms:
            if self._rng is None:
                self._rng = random.Random()
            offset += self._rng.uniform(-jitter_ms / 2, jitter_ms / 2)
        with self._lock:
            now = time.monotonic()
            if self._closed and not self._queue:
                closed, overflow = True, False
            elif len(self._queue) >= MAX_IN_FLIGHT:
                closed, overflow = False, True
            else:
                closed = overflow = False
                due = max(now + (0.0 if self._closed else max(offset, 0.0) / 1000.0),
                          self._last_due)
                pace = self._pace
                if pace is not None:
                    due = max(due, pace[0] + (now - pace[1]) / pace[2])
                self._last_due = due
                self._queue.append((due, now, release))
        if closed:  # after the close's drain: still in order
            release()
            return False
        if overflow:
            if self._on_overflow is not None:
                self._on_overflow()
            return False
        scheduler().wake_at(due, self)
        return True

    def release_due(self, now: float) -> None:
        with self._lock:
            while self._queue and self._queue[0][0] <= now:
                due, _, release = self._queue.popleft()
                self.lateness.append(time.monotonic() - due)
                release()
            drained = not self._queue and self._end_drain_locked()
        if drained and self._on_drained is not None:
            self._on_drained()  # outside the lock: it takes the fault table's

    def _end_drain_locked(self) -> bool:
        """The queue is empty: the pace ends; True if a drain just ended."""
        self._pace = None  # nothing left to queue behind
        if not self._closed:
            return False
        if self._drained is not None:
            self._drained.set()
        ended, self.draining = self.draining, False
        return ended

    def flush(self) -> int:
        """Release everything still held, in order, now."""
        with self._lock:
            count = self._flush_locked()
            drained = self._end_drain_locked()
        if drained and self._on_drained is not None:
            self._on_drained()
        return count

    def _flush_locked(self) -> int:
        count = len(self._queue)
        while self._queue:
            _, _, release = self._queue.popleft()
            release()
        return count

    def close(self, max_drain_s: float) -> int:
        """Hold nothing more until :meth:`reopen`; drain the backlog; how many were held.

        The held messages go out on a pace (see the class) that ends within
        ``max_drain_s`` (0: all at once, now). :meth:`wait_drained` waits for the end.
        """
        with self._lock:
            self._closed = True
            count = len(self._queue)
            if not count or max_drain_s <= 0:
                self._flush_locked()
                self._end_drain_locked()  # no drain under way: no callback
                return count
            now = time.monotonic()
            first_held = self._queue[0][1]
            speed = _speed(now - first_held, max_drain_s)
            # Each message moves to its place on the pace, never later than it was due.
            self._queue = deque((min(due, now + (held - first_held) / speed), held, release)
                                for due, held, release in self._queue)
            # The next ones pace behind the last held one where it now goes: anchored at
            # the first, a backlog already overdue (a process resumed from SIGSTOP) would
            # make the next message wait out the stop's gap on the pace.
            self._last_due, last_held, _ = self._queue[-1]
            self._pace = (self._last_due, last_held, speed)
            if self._drained is None or self._drained.is_set():  # else: a drain's waiters
                self._drained = threading.Event()  # wait on for this one's end too
            self.draining = True
            dues = [due for due, _, _ in self._queue]
        for due in dues:  # the earlier wake-ups; the old ones find nothing due
            scheduler().wake_at(due, self)
        return count

    def ease(self, shed_ms: float, max_drain_s: float) -> None:
        """The delay shrinks by ``shed_ms`` (a nested delay is removed; others remain).

        Held messages keep their release times; the next ones queue behind them on a pace
        that catches up with the smaller delay within ``max_drain_s``, instead of all
        falling due together when the last held one goes.
        """
        with self._lock:
            if not self._queue or shed_ms <= 0 or max_drain_s <= 0:
                return
            last_due, last_held, _ = self._queue[-1]
            self._pace = (last_due, last_held, _speed(shed_ms / 1000.0, max_drain_s))

    def wait_drained(self, timeout: float) -> bool:
        """Wait until a closed line has released its backlog (True), at most ``timeout``."""
        drained = self._drained
        return drained is None or drained.wait(timeout)

    def reopen(self) -> None:
        """Hold messages again (a delay fault is installed on the topic)."""
        with self._lock:
            self._closed = False
            if self._drained is not None:  # a drain under way is over: the new delay
                self._drained.set()  # holds the rest
            self.draining = False


def _speed(backlog_s: float, max_drain_s: float) -> float:
    """Speed-up of a drain: at least 2, enough to shed ``backlog_s`` within ``max_drain_s``.

    Released at ``speed`` times their publish rate while new messages keep coming at
    1x, a backlog shrinks by ``speed - 1`` seconds per second.
    """
    return max(MIN_DRAIN_SPEEDUP, 1.0 + backlog_s / max_drain_s)


def release_safely(publish: Callable[[Any], Any], data: Any,
                   topic: str) -> Callable[[], None]:
    """``publish(data)`` as a release that logs, never raises (in the scheduler thread)."""
    def release() -> None:
        try:
            publish(data)
        except Exception:  # e.g. the publisher was destroyed while the message was held
            log.warning("faultplane: could not release a held message on %s", topic,
                        exc_info=True)
    return release


def _total(faults: Sequence[InstalledFault]) -> tuple[float, float]:
    """Total ms and jitter of ``faults`` (nested delays add)."""
    ms = jitter = 0.0
    for f in faults:
        ms += f.state.now()  # ms in force (it may be a schedule)
        jitter += float(f.spec.params.get("jitter_ms", 0))
    return ms, jitter


def hold_on_line(chain: TopicChain, faults: Sequence[InstalledFault], data: Any,
                 send: Callable[[Any], Any]) -> Any:
    """Hold ``data`` on the chain's line for the faults' total delay, then ``send`` it."""
    ms, jitter = _total(faults)
    chain.count_each(faults, "seen")
    if chain.line.hold(ms, jitter, release_safely(send, data, chain.topic)):
        chain.count_each(faults, "delayed")
    return CONSUMED


class DelayStage(BaseStage):
    """Holds the message on the chain's line for the sum of the applicable delays."""

    kind: ClassVar[str] = "delay"
    order: ClassVar[int] = 30
    holds: ClassVar[bool] = True

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> ScheduledValue:
        return ScheduledValue(spec.params, "ms")

    def installed(self, chain: TopicChain, fault: InstalledFault) -> None:
        chain.line.reopen()

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        # With another delay left, the line eases into the smaller delay; else it
        # closes: the backlog drains paced (a burst overruns KEEP_LAST queues), and
        # a publish under way queues behind it rather than hold past the removal.
        params = fault.spec.params
        released = 0
        if remaining:
            chain.line.ease(held_ms(params), max_drain_s(params))
        else:
            released = chain.line.close(max_drain_s(params))
        fault.counters["drained"] = released
        return released

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        # A snapshot now: publishers often reuse and mutate one message object. (A copy
        # costs the publishing thread less than serializing; the release serializes, in
        # the scheduler thread.)
        data = msg if isinstance(msg, bytes) else copy_message(msg)
        return hold_on_line(chain, faults, data, publish)

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        ms, jitter = _total(faults)
        chain.count_each(faults, "seen")
        held = msg

        def release(_unused: Any) -> None:
            defer(lambda: deliver(held))

        if chain.line.hold(ms, jitter, release_safely(release, None, chain.topic)):
            chain.count_each(faults, "delayed")
        return CONSUMED


register(DelayStage())
