"""delay: hold messages and release them later, in per-topic FIFO order.

One ``DelayScheduler`` thread per process serves every delayed topic from a heap, instead
of a ``threading.Timer`` per message (which falls behind by ~100 ms at 2 kHz). Each topic
has a ``DelayLine``: a FIFO of held messages whose release times never decrease, so jitter
never reorders a topic (a message is released no earlier than its predecessor).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable

log = logging.getLogger("faultplane.agent.delay")

MAX_IN_FLIGHT = 1024
MAX_TOTAL_DELAY_MS = 60_000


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
    """The held messages of one topic (in one process), released in order."""

    def __init__(self, topic: str, on_overflow: Callable[[], None] | None = None) -> None:
        self.topic = topic
        self._queue: deque[tuple[float, float, Callable[[], None]]] = deque()
        self._lock = threading.Lock()
        self._last_due = 0.0
        self._rng = random.Random()
        self._on_overflow = on_overflow
        # Set by close() when the topic's last delay fault goes: a publish that was
        # already under way then sends its message at once instead of holding it.
        self._closed = False
        self.lateness: deque[float] = deque(maxlen=4096)  # seconds, for benchmarks

    def in_flight(self) -> int:
        return len(self._queue)

    def hold(self, ms: float, jitter_ms: float, release: Callable[[], None]) -> bool:
        """Schedule ``release`` after ``ms ± jitter_ms/2``; False if the line is full.

        On a closed line ``release`` runs now, in the caller's thread (False too).
        """
        offset = ms + (self._rng.uniform(-jitter_ms / 2, jitter_ms / 2) if jitter_ms else 0.0)
        with self._lock:
            if self._closed:
                closed, overflow = True, False
            elif len(self._queue) >= MAX_IN_FLIGHT:
                closed, overflow = False, True
            else:
                closed = overflow = False
                due = max(time.monotonic() + max(offset, 0.0) / 1000.0, self._last_due)
                self._last_due = due
                self._queue.append((due, due, release))
        if closed:  # after the close's flush: still in order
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

    def flush(self) -> int:
        """Release everything still held, in order, now (the fault is being removed)."""
        with self._lock:
            return self._flush_locked()

    def _flush_locked(self) -> int:
        count = len(self._queue)
        while self._queue:
            _, _, release = self._queue.popleft()
            release()
        return count

    def close(self) -> int:
        """Flush, and hold nothing more until :meth:`reopen` (the last delay goes)."""
        with self._lock:
            self._closed = True
            return self._flush_locked()

    def reopen(self) -> None:
        """Hold messages again (a delay fault is installed on the topic)."""
        with self._lock:
            self._closed = False
