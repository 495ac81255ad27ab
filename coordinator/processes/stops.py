"""Stopping and continuing a process (SIGSTOP / SIGCONT), and telling that it is stopped.

A SIGSTOP is delivered asynchronously: :func:`stop_process` returns once every thread of
the process is in the stopped state (``T`` in ``/proc/<tid>/stat``), so that nothing it
runs after the return is still on its way.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time

import psutil

from ..guardian import process_stat

STOPPED_STATES = ("T", "t")
_POLL_S = 0.002


def threads_stopped(pid: int) -> bool:
    """True if every thread of ``pid`` is stopped (False if it is gone)."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return False
    for tid in tids:
        stat = process_stat(int(tid))
        if stat is not None and stat[0] not in STOPPED_STATES:
            return False
    return bool(tids)


def stop_process(proc: psutil.Process, timeout: float) -> bool:
    """SIGSTOP ``proc`` (psutil checks the pid was not reused) and wait until all its
    threads are stopped; False if they were not within ``timeout``. NoSuchProcess if it is
    gone."""
    proc.send_signal(signal.SIGSTOP)
    deadline = time.monotonic() + timeout
    while not threads_stopped(proc.pid):
        if time.monotonic() >= deadline or not proc.is_running():
            return False
        time.sleep(_POLL_S)
    return True


def continue_process(proc: psutil.Process) -> bool:
    """SIGCONT ``proc``; False if it is gone."""
    try:
        proc.send_signal(signal.SIGCONT)
    except psutil.NoSuchProcess:
        return False
    return True


def continue_if_stopped(proc: psutil.Process) -> None:
    """SIGCONT ``proc`` if it is stopped (a signal sent to it waits for that)."""
    with contextlib.suppress(psutil.Error):
        if proc.status() == psutil.STATUS_STOPPED:
            proc.send_signal(signal.SIGCONT)
