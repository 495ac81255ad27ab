"""Waiting for a signalled process to exit, and saying what state it is in.

The coordinator's children are reaped by the launcher's supervisor; the test's own
children are never reaped, so their owner keeps their exit status; foreign processes are
polled with psutil, a zombie counts as exited.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import psutil

from .lookup import HostProcess, parent_of

if TYPE_CHECKING:
    pass

log = logging.getLogger("faultplane.kill")

@dataclass(frozen=True)
class ExitInfo:
    """How a process ended: when, and its return code when known.

    ``returncode`` is negative for a signal (as in subprocess), None when the process was
    not our child (its status belongs to its own parent).
    """

    exited_at: float
    returncode: int | None

    @property
    def exit_signal(self) -> int | None:
        """The signal that ended it, if known."""
        if self.returncode is not None and self.returncode < 0:
            return -self.returncode
        return None


def wait_for_exit(host: HostProcess, timeout: float) -> ExitInfo | None:
    """Wait up to ``timeout`` s for ``host`` to exit; None if it is still alive then.

    A coordinator child is waited for through its run (its supervisor reaps it). A child
    of this process that the coordinator did not start (the test's own
    ``subprocess.Popen``) is waited for without reaping it, so its owner still gets its
    exit status. Any other process is polled with psutil; a zombie counts as exited. A
    process of another host: its host agent tells.
    """
    if host.host is not None:
        return _wait_remote(host, timeout)
    return _wait_local(host, timeout)


def _wait_local(host: HostProcess, timeout: float) -> ExitInfo | None:
    deadline = time.monotonic() + timeout
    child = host.child
    if child is not None:
        run = next((r for r in list(child.runs) if r.pid == host.pid), None)
        if run is not None:
            if not child.wait_run_end(run, deadline - time.monotonic()):
                return None
            assert run.ended_at is not None  # set before the wait returns True
            return ExitInfo(exited_at=run.ended_at, returncode=run.returncode)
    if parent_of(host.pid) == os.getpid():
        return _wait_without_reaping(host.pid, deadline)
    proc = host.process
    while True:
        remaining = deadline - time.monotonic()
        try:
            proc.wait(timeout=max(0.0, min(0.1, remaining)))
            return ExitInfo(exited_at=time.time(), returncode=None)
        except psutil.NoSuchProcess:
            return ExitInfo(exited_at=time.time(), returncode=None)
        except psutil.TimeoutExpired:
            pass
        try:
            if proc.status() == psutil.STATUS_ZOMBIE:
                return ExitInfo(exited_at=time.time(), returncode=None)  # its parent reaps it
        except psutil.NoSuchProcess:
            return ExitInfo(exited_at=time.time(), returncode=None)
        except psutil.Error:
            pass
        if remaining <= 0:
            return None


def _wait_remote(host: HostProcess, timeout: float) -> ExitInfo | None:
    """Another host's process: its host agent tells (a RemoteProcess's wait_for_exit)."""
    ended = host.process.wait_for_exit(timeout)  # type: ignore[attr-defined]
    return None if ended is None else ExitInfo(exited_at=ended[0], returncode=ended[1])


def _wait_without_reaping(pid: int, deadline: float) -> ExitInfo | None:
    """Wait for our own child ``pid`` to exit, leaving it for its owner to reap (WNOWAIT)."""
    while True:
        try:
            info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT | os.WNOHANG)
        except ChildProcessError:  # reaped meanwhile by its owner: its status is gone
            return ExitInfo(exited_at=time.time(), returncode=None)
        if info is not None:
            code = info.si_status if info.si_code == os.CLD_EXITED else -info.si_status
            return ExitInfo(exited_at=time.time(), returncode=code)
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.01)  # waitid has no timeout; a child's exit has no other notification


def describe_state(proc: psutil.Process) -> str:
    """A short account of a process's state for error messages."""
    try:
        with proc.oneshot():
            return (f"status {proc.status()}, cmdline {' '.join(proc.cmdline())!r}")
    except psutil.NoSuchProcess:
        return "exited"
    except psutil.Error as exc:
        return f"unknown ({exc})"
