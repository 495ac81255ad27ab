"""Fast DDS shared-memory files left in /dev/shm by the graph's own processes.

With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, rmw_fastrtps always adds Fast DDS's
shared-memory transport (``FASTDDS_BUILTIN_TRANSPORTS`` is then overridden), and a
process that is SIGKILLed leaves its files behind:

- segments: ``fastrtps_<16 chars>`` and its lock ``fastrtps_<16 chars>_el``;
- ports: ``fastrtps_port<n>``, its lock ``fastrtps_port<n>_el`` (or ``_sl``) and its
  mutex ``sem.fastrtps_port<n>_mutex``. A port outlives its listener when a dead process
  still counted as one of its users: it is left without a lock file.

The owner of a segment or port holds its lock file (flock) while it lives, which is how
``fastdds shm clean`` tells a zombie. At stop, the coordinator removes the zombies among
the files that appeared during its run, as that command would, never one whose owner is
alive; a port without a lock file goes only if no live process maps it.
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
_SEGMENT_LOCK = re.compile(r"^fastrtps_[0-9a-z]{16}_[es]l$")
_PORT_LOCK = re.compile(r"^fastrtps_port\d{1,5}_[es]l$")
_PORT = re.compile(r"^fastrtps_port\d{1,5}$")


def snapshot() -> set[str]:
    """Names in the shared-memory directory now."""
    try:
        return set(os.listdir(SHM_DIR))
    except OSError:
        return set()


def lock_is_held(lock_file: Path) -> bool:
    """Whether some live process holds a flock on ``lock_file`` (True if it cannot tell)."""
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


def _port_mutex(port: str) -> str:
    return f"sem.{port}_mutex"


def mapped_names() -> set[str]:
    """Names in the shared-memory directory that some live (readable) process maps."""
    prefix = (str(SHM_DIR) + "/").encode()
    names: set[str] = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        # A process gone meanwhile, or one we may not read (pid 1, another user's).
        with contextlib.suppress(OSError), open(f"/proc/{entry}/maps", "rb") as maps:
            for line in maps:
                at = line.find(prefix)
                if at >= 0:
                    names.add(line[at + len(prefix):].split(b" ")[0].strip().decode(
                        errors="replace"))
    return names


def _unlink(*names: str) -> None:
    for name in names:
        with contextlib.suppress(OSError):
            (SHM_DIR / name).unlink()


def remove_zombie_segments(candidates: set[str]) -> int:
    """Remove the Fast DDS segments and ports among ``candidates`` whose owner is dead.

    Returns how many segments and ports were removed.
    """
    removed = 0
    lockless_ports = []
    for name in sorted(candidates):
        if _SEGMENT_LOCK.match(name) or _PORT_LOCK.match(name):
            lock = SHM_DIR / name
            if not lock.exists() or lock_is_held(lock):
                continue
            base = name[:-3]
            _unlink(base, name)
            if base.startswith("fastrtps_port"):
                _unlink(_port_mutex(base))
            removed += 1
        elif _PORT.match(name) and not any(
                (SHM_DIR / f"{name}{suffix}").exists() for suffix in ("_el", "_sl")):
            lockless_ports.append(name)
    if lockless_ports:
        in_use = mapped_names()
        for port in lockless_ports:
            if port not in in_use and (SHM_DIR / port).exists():
                _unlink(port, _port_mutex(port))
                removed += 1
    if removed:
        log.debug("faultplane removed %d Fast DDS segment(s)/port(s) left by dead processes",
                  removed)
    return removed
