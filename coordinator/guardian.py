"""The guardian: ends a coordinator's children when the coordinator's process dies.

A coordinator's children run in sessions of their own, so nothing ends them when the
test process is SIGKILLed (or dies any other way without its teardown). The launcher
starts this guardian with its first child: a small process, in a session of its own, that
reads the launcher's pipe. A clean stop writes ``release`` and the guardian exits. An
end of file without it means the coordinator is gone: the guardian then ends the
coordinator's processes as the launcher's teardown would (SIGINT, SIGTERM, SIGKILL with
the same graces), removes the Fast DDS files their deaths left and, as the stop would,
the run directory (with its secret) when the coordinator was not keeping it
(``--remove``), and exits.

It also resumes what ``pause_node`` stopped: each pause is announced before its SIGSTOP
(``pause <pid> <start>``) and withdrawn after its SIGCONT (``resume <pid>``). When the
pipe closes, or at ``release``, the guardian first sends SIGCONT to every process still
announced (if its start time still matches: a pid can be reused), within milliseconds of
the test process's death; that also holds for processes the coordinator did not start
(they are resumed, not ended). Only then does it end the coordinator's children (a
stopped process would not act on SIGINT or SIGTERM before).

The coordinator's processes are those that carry the launcher's mark in their
environment (every child gets it, and their own children inherit it), and those of the
children's process groups that started after their group's leader. The guardian holds
the coordinator's domain lock (an inherited descriptor), so the ``ROS_DOMAIN_ID`` stays
reserved until they are gone.

It runs as ``python -S -E guardian.py`` (standard library only: no site, no agent) and
never imports the rest of faultplane; the launcher imports :func:`process_stat` from it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import shutil
import signal
import sys
import time
from pathlib import Path

# Messages on the launcher's pipe, one per line.
GROUP = "group"  # group <pgid> <start time in clock ticks since boot>
RELEASE = "release"  # a clean stop: the launcher ended its children itself
PAUSE = "pause"  # pause <pid> <start time in clock ticks since boot>: SIGSTOP follows
RESUME = "resume"  # resume <pid>: it was continued

_POLL_S = 0.05


def process_stat(pid: int) -> tuple[str, int, int] | None:
    """``(state, process group, start time in clock ticks)`` of ``pid``; None if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            raw = fh.read()
    except OSError:
        return None
    fields = raw[raw.rfind(b")") + 2:].split()  # the name in parentheses may hold spaces
    return fields[0].decode(), int(fields[2]), int(fields[19])


def _has_mark(pid: int, mark: bytes) -> bool:
    try:
        with open(f"/proc/{pid}/environ", "rb") as fh:
            return mark in fh.read().split(b"\0")
    except OSError:
        return False


def coordinator_processes(mark: bytes, groups: dict[int, int]) -> list[int]:
    """Live processes carrying ``mark``, or in one of ``groups`` and started after it."""
    me = os.getpid()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == me:
            continue
        pid = int(entry)
        stat = process_stat(pid)
        if stat is None or stat[0] in ("Z", "X"):
            continue
        _, pgid, started = stat
        if (pgid in groups and started >= groups[pgid]) or _has_mark(pid, mark):
            found.append(pid)
    return found


def end_processes(mark: bytes, groups: dict[int, int], graces: list[float]) -> int:
    """SIGINT, SIGTERM, SIGKILL with ``graces``; how many processes were still there."""
    first = coordinator_processes(mark, groups)
    for sig, grace in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), graces,
                          strict=True):
        alive = coordinator_processes(mark, groups)
        if not alive:
            break
        for pid in alive:
            with contextlib.suppress(OSError):
                os.kill(pid, sig)
        deadline = time.monotonic() + grace
        while coordinator_processes(mark, groups) and time.monotonic() < deadline:
            time.sleep(_POLL_S)  # their parent is gone: nothing else tells us they ended
    return len(first)


def resume_paused(paused: dict[int, int]) -> int:
    """SIGCONT every process of ``paused`` (pid -> start ticks) still the same process;
    how many were sent one."""
    count = 0
    for pid, started in paused.items():
        stat = process_stat(pid)
        if stat is None or stat[2] != started:
            continue  # gone, or the pid now names another process
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGCONT)
            count += 1
    return count


def _remove_zombie_shm(at_start: set[str]) -> None:
    # shm.py is stdlib-only too, but importing it through its package would import the
    # whole coordinator: load the file itself.
    spec = importlib.util.spec_from_file_location("faultplane_guardian_shm",
                                                  Path(__file__).with_name("shm.py"))
    if spec is None or spec.loader is None:
        return
    shm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(shm)
    shm.remove_zombie_segments(shm.snapshot() - at_start)


def _shm_snapshot() -> set[str]:
    try:
        return set(os.listdir("/dev/shm"))
    except OSError:
        return set()


class _Stop(Exception):
    """SIGTERM or SIGHUP to the guardian: act as if the coordinator were gone."""


def _raise_stop(signum: int, frame: object) -> None:
    raise _Stop


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="faultplane-guardian")
    parser.add_argument("--mark", required=True, help="NAME=VALUE every child carries")
    parser.add_argument("--graces", required=True, help="SIGINT,SIGTERM,SIGKILL seconds")
    parser.add_argument("--remove", help="the run directory to remove once they are gone")
    args = parser.parse_args(argv)
    mark = args.mark.encode()
    graces = [float(g) for g in args.graces.split(",")]
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGHUP, _raise_stop)
    at_start = _shm_snapshot()
    groups: dict[int, int] = {}
    paused: dict[int, int] = {}
    try:
        for line in sys.stdin:
            words = line.split()
            if words[:1] == [RELEASE]:
                resume_paused(paused)  # a pause block still open at the stop
                return 0
            if words[:1] == [GROUP] and len(words) == 3:
                groups[int(words[1])] = int(words[2])
            elif words[:1] == [PAUSE] and len(words) == 3:
                paused[int(words[1])] = int(words[2])
            elif words[:1] == [RESUME] and len(words) == 2:
                paused.pop(int(words[1]), None)
    except _Stop:
        pass
    resumed = resume_paused(paused)
    if resumed:
        print(f"faultplane guardian: the coordinator is gone; resumed {resumed} paused "
              "process(es)", file=sys.stderr, flush=True)
    count = end_processes(mark, groups, graces)
    print(f"faultplane guardian: the coordinator is gone; ended {count} process(es)",
          file=sys.stderr, flush=True)
    _remove_zombie_shm(at_start)
    if args.remove:
        # Last: this guardian's own log is in it (an open file outlives its name).
        shutil.rmtree(args.remove, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
