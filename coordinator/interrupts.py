"""Clean-up work that a Ctrl-C must not cut in half.

Python raises KeyboardInterrupt in the main thread, at whatever line it is on. A removal
barrier or a teardown cut there leaves faults installed in the agents, or children and
Zenoh threads alive at interpreter exit (which aborts it). :func:`run_to_completion`
runs such work in a thread of its own; an interrupt only waits for it, and is handed
back to be raised once the work is done.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TypeVar

log = logging.getLogger("faultplane.interrupts")

T = TypeVar("T")


def run_to_completion(work: Callable[[], T], what: str) -> tuple[T, KeyboardInterrupt | None]:
    """``work()``'s result, and the KeyboardInterrupt that arrived meanwhile (if any).

    In the main thread ``work`` runs in a non-daemon thread (the interpreter's exit waits
    for it as well); elsewhere, where no KeyboardInterrupt is raised, it runs in place.
    An exception of ``work`` is raised here (chained to the interrupt, if both).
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
    worker = threading.Thread(target=run, name=f"faultplane-{what.replace(' ', '-')}")
    try:
        worker.start()
    except KeyboardInterrupt as exc:  # the worker may or may not have started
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
