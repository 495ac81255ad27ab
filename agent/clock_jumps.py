"""The jump callbacks registered on each clock of this process, and their firing.

rclpy keeps a clock's jump callbacks (``Clock.create_jump_callback``) in rcl, out of
Python's reach; the agent's patches (``patches.py``) record each one as it is created and
forget it at ``JumpHandle.unregister``, so that a skewed clock (``skew_clock``) can fire
them as rcl would when ROS time jumps: every pre-callback, then the change, then every
post-callback with a ``TimeJump`` (``ROS_TIME_NO_CHANGE``, or ``SYSTEM_TIME_NO_CHANGE`` on
a system clock) whose ``delta`` is the step, each only if the step passes its
threshold (``min_forward``, ``min_backward``), in the order they were registered.
Callbacks registered before the agent was installed (the test process's own, created
before its coordinator started) are not known and do not fire.
"""

from __future__ import annotations

import logging
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("faultplane.agent.clock_jumps")


@dataclass(eq=False)
class JumpRecord:
    threshold: Any
    pre_callback: Callable[[], None] | None
    post_callback: Callable[[Any], None] | None
    handle: weakref.ref[Any]


_lock = threading.Lock()
_records: weakref.WeakKeyDictionary[Any, list[JumpRecord]] = weakref.WeakKeyDictionary()


def record(clock: Any, threshold: Any, pre_callback: Any, post_callback: Any,
           handle: Any) -> None:
    """``handle``'s callbacks were registered on ``clock`` (``create_jump_callback``)."""
    entry = JumpRecord(threshold, pre_callback, post_callback, weakref.ref(handle))
    with _lock:
        _records.setdefault(clock, []).append(entry)


def forget(handle: Any) -> None:
    """``handle`` was unregistered: its callbacks no longer fire."""
    with _lock:
        for entries in _records.values():
            entries[:] = [e for e in entries if e.handle() is not handle]


def passes(threshold: Any, delta_ns: int) -> bool:
    """rcl's test: a forward step of at least ``min_forward``, a backward one of at least
    ``min_backward`` (a negative duration); a zero step never fires."""
    if delta_ns > 0 and threshold.min_forward is not None:
        return bool(delta_ns >= threshold.min_forward.nanoseconds)
    if delta_ns < 0 and threshold.min_backward is not None:
        return bool(delta_ns <= threshold.min_backward.nanoseconds)
    return False


def step(clock: Any, delta_ns: int, change: Callable[[], None]) -> int:
    """Run ``change`` (the clock's new reading) between the jump callbacks of ``clock``
    that a step of ``delta_ns`` passes; how many callbacks (pre or post) ran.

    A callback that raises is logged; the others still run (rcl would stop at it, but a
    fault must not leave the clock half changed).
    """
    from rclpy.clock import ClockChange, TimeJump
    from rclpy.clock_type import ClockType
    from rclpy.duration import Duration

    with _lock:
        # A handle dropped without unregister() stays registered in rcl: it fires too.
        firing = [e for e in _records.get(clock, ()) if passes(e.threshold, delta_ns)]
    ran = 0
    for entry in firing:
        if entry.pre_callback is not None:
            ran += _run(entry.pre_callback)
    change()
    kind = (ClockChange.ROS_TIME_NO_CHANGE if clock.clock_type == ClockType.ROS_TIME
            else ClockChange.SYSTEM_TIME_NO_CHANGE)
    for entry in firing:
        if entry.post_callback is not None:
            ran += _run(entry.post_callback, TimeJump(kind, Duration(nanoseconds=delta_ns)))
    return ran


def _run(callback: Callable[..., None], *args: Any) -> int:
    try:
        callback(*args)
    except Exception:
        log.exception("faultplane: a clock jump callback raised")
    return 1
