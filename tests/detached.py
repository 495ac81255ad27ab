"""Processes a test starts outside any coordinator (a coordinator process of its own, nodes
given a session by hand), ended and reaped however the test ends, and the Fast DDS
shared-memory files they leave removed (no coordinator's teardown does it for them)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

from faultplane import shm


class Detached:
    """Processes started in sessions of their own (outside any coordinator), output in
    ``logs/<name>.log``; the context manager SIGKILLs what is still running at its end."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.started: list[subprocess.Popen[bytes]] = []

    def popen(self, argv: list[str], name: str,
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        with open(self.logs / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.started.append(proc)
        return proc


@contextlib.contextmanager
def detached_processes(logs: Path) -> Iterator[Detached]:
    """Start processes with :meth:`Detached.popen`; every one is ended and reaped after,
    and the shared-memory segments of those that died without closing them removed."""
    detached = Detached(logs)
    before = shm.snapshot()
    try:
        yield detached
    finally:
        for proc in detached.started:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        shm.remove_zombie_segments(shm.snapshot() - before)
