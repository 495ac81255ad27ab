"""Fast DDS shared-memory segments left in /dev/shm by the graph's own processes.

With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, rmw_fastrtps always adds Fast DDS's
shared-memory transport (``FASTDDS_BUILTIN_TRANSPORTS`` is then overridden), and a
process that is SIGKILLed leaves its segments behind. Each segment has an ``_el`` lock
file that its owner holds (flock) while it lives, which is how ``fastdds shm clean``
tells a zombie. At stop, the coordinator removes the zombie segments that appeared during
its run: what its graph left, never a segment whose owner is alive.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import re
from pathlib import Path

log = logging.getLogger("faultplane.shm")

SHM_DIR = Path("/dev/shm")
_SEGMENT_LOCK = re.compile(r"^fastrtps_[0-9a-z]{16}_el$")


def snapshot() -> set[str]:
    """Names in the shared-memory directory now."""
    try:
        return set(os.listdir(SHM_DIR))
    except OSError:
        return set()


def _owner_alive(lock_file: Path) -> bool:
    try:
        with open(lock_file, "ab") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(fh, fcntl.LOCK_UN)
            return False
    except OSError:
        return True  # cannot tell: leave it


def remove_zombie_segments(candidates: set[str]) -> int:
    """Remove the Fast DDS segments among ``candidates`` whose owner is dead; how many."""
    removed = 0
    for name in sorted(candidates):
        if not _SEGMENT_LOCK.match(name):
            continue
        lock = SHM_DIR / name
        if not lock.exists() or _owner_alive(lock):
            continue
        for path in (SHM_DIR / name[:-3], lock):
            with contextlib.suppress(OSError):
                path.unlink()
        removed += 1
    if removed:
        log.debug("faultplane removed %d Fast DDS segment(s) left by dead processes", removed)
    return removed
