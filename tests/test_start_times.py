"""A process's start on time.time()'s clock (coordinator/processes/start_times.py)."""

from __future__ import annotations

import subprocess
import sys
import time

import psutil

from faultplane.processes.start_times import boot_time_error, wall_create_time


def test_a_process_just_started_started_now_on_the_wall_clock() -> None:
    """psutil's create_time can read up to 1 s early (a whole-second boot time: 0.93 s
    on this machine after 20 h up, when a respawn scan missed a watchdog's new node)."""
    before = time.time()
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        after = time.time()
        started = wall_create_time(psutil.Process(child.pid), 0.0)
        # One clock tick (10 ms) of resolution, and the fork's own moment.
        assert before - 0.02 <= started <= after + 0.02, (
            f"started {started - before:+.3f} s from the spawn (psutil's error: "
            f"{boot_time_error():.3f} s)")
    finally:
        child.kill()
        child.wait()


def test_the_boot_time_error_is_under_a_second() -> None:
    assert 0.0 <= boot_time_error() < 1.0 + 0.02
