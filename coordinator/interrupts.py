"""Clean-up work that a Ctrl-C must not cut in half.

Python raises KeyboardInterrupt in the main thread, at whatever line it is on. A removal
barrier or a teardown cut there leaves faults installed in the agents, or children and
Zenoh threads alive at interpreter exit (which aborts it). :func:`run_to_completion`
runs such work in another thread (one reused for it, :class:`CleanupWorker`); an
interrupt only waits for it, and is handed back to be raised once the work is done.
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
from collections.abc import Callable
from typing import TypeVar

log = logging.getLogger("faultplane.interrupts")

T = TypeVar("T")

# How often an idle worker looks for work it was not woken for (an interrupt between
# handing work over and the wake-up), and how often the interpreter's exit re-checks it.
_POLL_S = 1.0


class CleanupWorker:
    """One daemon thread that runs the main thread's clean-up work, one piece at a time,
    reused: a thread started for every block's exit cost more CPU than the exit's own
    Python (about 0.1 ms). The interpreter's exit waits for the piece it holds (atexit
    runs before daemon threads are stopped), as it would for a non-daemon thread.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._work: Callable[[], None] | None = None
        self._running = False
        self._thread: threading.Thread | None = None

    def offer(self, work: Callable[[], None]) -> bool:
        """Hand ``work`` over; False while the worker is busy (the caller starts a thread
        of its own). RuntimeError if no thread can be started."""
        with self._cond:
            if self._work is not None or self._running:
                return False
            if self._thread is None or not self._thread.is_alive():
                thread = threading.Thread(target=self._serve, name="faultplane-cleanup",
                                          daemon=True)
                thread.start()
                self._thread = thread
            self._work = work
            self._cond.notify()
        return True

    def wait_idle(self) -> None:
        """Until the work handed over is done (the interpreter's exit calls this)."""
        with self._cond:
            while (self._work is not None or self._running) and self._alive():
                self._cond.wait(_POLL_S)

    def forget_in_forked_child(self) -> None:
        # The parent's thread is not in the child, and may have held the condition.
        self._cond = threading.Condition()
        self._work, self._running, self._thread = None, False, None

    def _alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _serve(self) -> None:
        while True:
            with self._cond:
                while self._work is None:
                    self._cond.wait(_POLL_S)
                work, self._work = self._work, None
                self._running = True
            try:
                work()
            finally:
                with self._cond:
                    self._running = False
                    self._cond.notify_all()


_worker = CleanupWorker()
atexit.register(_worker.wait_idle)
os.register_at_fork(after_in_child=_worker.forget_in_forked_child)


def run_to_completion(work: Callable[[], T], what: str) -> tuple[T, KeyboardInterrupt | None]:
    """``work()``'s result, and the KeyboardInterrupt that arrived meanwhile (if any).

    In the main thread ``work`` runs in another thread (the interpreter's exit waits for
    it as well): the :class:`CleanupWorker`'s, or a non-daemon one of its own while that
    is busy; elsewhere, where no KeyboardInterrupt is raised, it runs in place. An
    exception of ``work`` is raised here (chained to the interrupt, if both).
    """
    if threading.current_thread() is not threading.main_thread():
        return work(), None
    # Its end is an Event of our own: a Thread.join() that an interrupt cut short marks
    # the thread as ended although it still runs (CPython 3.11). Whoever takes ``claim``
    # runs the work: the worker, or this thread if the worker could not be started.
    done, claim = threading.Event(), threading.Lock()
    outcome: list[tuple[bool, object]] = []

    def run() -> None:
        if not claim.acquire(blocking=False):
            return
        try:
            outcome.append((True, work()))
        except BaseException as exc:  # handed to the caller
            outcome.append((False, exc))
        finally:
            done.set()

    interrupt: KeyboardInterrupt | None = None
    try:
        if not _worker.offer(run):
            threading.Thread(target=run, name=f"faultplane-{what.replace(' ', '-')}").start()
    except KeyboardInterrupt as exc:  # the work may or may not have been handed over
        interrupt = exc
        run()
    except RuntimeError:  # no thread to be had
        run()
    while not done.is_set():
        try:
            done.wait()
        except KeyboardInterrupt as exc:
            interrupt = exc
            log.warning("faultplane: interrupted during %s: finishing it first", what)
    ok, value = outcome[0]
    if not ok:
        assert isinstance(value, BaseException)
        if interrupt is not None:
            raise interrupt from value
        raise value
    return value, interrupt  # type: ignore[return-value]
