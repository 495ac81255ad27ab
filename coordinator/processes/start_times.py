"""When a process started, on ``time.time()``'s clock (what the coordinator stamps with).

psutil's ``create_time`` adds the process's start, in clock ticks since boot, to the boot
time of ``/proc/stat``, a whole second (truncated): it reads up to a second early, by an
amount that moves as NTP slews the wall clock (seen: 0.99 s after 20 h up, which made a
respawn started after a kill look 0.5 s older than the kill). The boot time measured
here from ``CLOCK_BOOTTIME`` (the clock of those ticks) puts it within one tick (10 ms).
"""

from __future__ import annotations

import contextlib
import time

import psutil


def boot_time_error() -> float:
    """How much later than ``psutil.boot_time()`` this host booted, in seconds [0, 1)."""
    return (time.time() - time.clock_gettime(time.CLOCK_BOOTTIME)) - psutil.boot_time()


def wall_create_time(proc: psutil.Process, default: float) -> float:
    """``proc``'s start on ``time.time()``'s clock; ``default`` when it is gone."""
    with contextlib.suppress(psutil.Error):
        return float(proc.create_time()) + boot_time_error()
    return default
