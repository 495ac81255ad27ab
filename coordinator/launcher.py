"""Child processes of a coordinator: spawn, per-process logs, respawn, teardown.

Each child runs in its own session (process group), so teardown reaches whatever it
started too. Teardown escalates SIGINT, then SIGTERM, then SIGKILL, with bounded waits,
and reaps everything: no orphan survives a test, also when the test fails. When the test
process dies without its teardown (SIGKILL), the guardian (``guardian.py``) does it.
Children hold the descriptors ``hold_fds`` (the domain lock): whatever survives keeps
the domain reserved.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import psutil

from . import guardian
from .events import EventBus, ProcessExited, ProcessStarted
from .processes.start_times import boot_time_error

log = logging.getLogger("faultplane.launcher")

# Bounded waits of the teardown escalation (seconds).
SIGINT_GRACE_S = 3.0
SIGTERM_GRACE_S = 2.0
SIGKILL_GRACE_S = 2.0


# Every child's environment carries ``FAULTPLANE_LAUNCH=<launcher id>`` (and so do the
# processes it starts): how the guardian tells the coordinator's processes.
ENV_LAUNCH = "FAULTPLANE_LAUNCH"
GUARDIAN_EXIT_S = 5.0


@dataclass
class ProcessRun:
    """One run of a child: a pid, when it started and ended, how it ended."""

    pid: int
    started_at: float
    ended_at: float | None = None
    returncode: int | None = None


@dataclass(eq=False)
class ChildProcess:
    """A process started by :meth:`Coordinator.spawn`; its pid changes when it respawns."""

    name: str
    argv: list[str]
    log_path: Path
    respawn: bool = False
    respawn_delay: float = 1.0
    agent: bool = True
    runs: list[ProcessRun] = field(default_factory=list)
    _popen: subprocess.Popen[bytes] | None = None
    _changed: threading.Condition = field(default_factory=threading.Condition)

    @property
    def pid(self) -> int:
        """Pid of the current (latest) run."""
        return self.runs[-1].pid if self.runs else -1

    @property
    def process(self) -> psutil.Process:
        """psutil view of the current run."""
        return psutil.Process(self.pid)

    @property
    def returncode(self) -> int | None:
        """Exit code of the latest run (negative: killed by that signal), None if running."""
        return self.runs[-1].returncode if self.runs else None

    @property
    def restarts(self) -> int:
        return max(0, len(self.runs) - 1)

    def is_running(self) -> bool:
        return bool(self.runs) and self.runs[-1].ended_at is None

    def wait_for_run(self, count: int, timeout: float) -> bool:
        """Wait until the child has started ``count`` runs (a respawn adds one)."""
        return self._wait_until(lambda: len(self.runs) >= count, timeout)

    def wait_run_end(self, run: ProcessRun, timeout: float) -> bool:
        """Wait until ``run`` (one of ``runs``) ended; False on timeout."""
        return self._wait_until(lambda: run.ended_at is not None, timeout)

    def wait(self, timeout: float) -> int | None:
        """Wait for the current run to end; its return code, or None on timeout."""
        if not self._wait_until(lambda: not self.is_running(), timeout):
            return None
        return self.returncode

    def _wait_until(self, condition: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._changed:
            while not condition():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
            return True

    @property
    def popen(self) -> subprocess.Popen[bytes] | None:
        """The ``Popen`` of the current run (None before the first)."""
        return self._popen

    def begin_run(self, popen: subprocess.Popen[bytes]) -> None:
        """Record a run just started (the launcher calls this at each start)."""
        with self._changed:
            self._popen = popen
            self.runs.append(ProcessRun(pid=popen.pid, started_at=time.time()))
            self._changed.notify_all()

    def end_run(self, returncode: int) -> ProcessRun:
        """Record that the current run exited with ``returncode``; that run."""
        with self._changed:
            run = self.runs[-1]
            run.ended_at, run.returncode = time.time(), returncode
            self._changed.notify_all()
        return run

    def log_tail(self, lines: int = 20) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


def _open_private_log(path: Path) -> IO[bytes]:
    """``path`` opened for appending, private to the user (0600) like everything in the
    run directory, whatever the umask."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    os.fchmod(fd, 0o600)
    return os.fdopen(fd, "ab")


class Guardian:
    """The launcher's side of the guardian process: its pipe, which the guardian reads.

    Started with the first child. The guardian learns each run's process group; a
    ``release`` at the launcher's teardown lets it exit, an end of file without one (the
    test process died) makes it end the children (see ``guardian.py``).
    """

    def __init__(self, log_dir: Path, mark: str, hold_fds: Sequence[int],
                 remove_after_crash: Path | None = None) -> None:
        script = Path(guardian.__file__)
        graces = ",".join(str(g) for g in (SIGINT_GRACE_S, SIGTERM_GRACE_S, SIGKILL_GRACE_S))
        remove = ["--remove", str(remove_after_crash)] if remove_after_crash else []
        # Without a mark of its own: if this process is an outer run's child, the outer
        # guardian ends this process but leaves this guardian to end our children.
        env = {k: v for k, v in os.environ.items() if k != ENV_LAUNCH}
        with _open_private_log(log_dir / "faultplane-guardian.log") as sink:
            # -S -E: no site (no agent, no ROS wheel re-exec), no PYTHON* variables.
            self._proc = subprocess.Popen(
                [sys.executable, "-S", "-E", str(script), "--mark", mark, "--graces", graces,
                 *remove],
                stdin=subprocess.PIPE, stdout=sink, stderr=subprocess.STDOUT, env=env,
                pass_fds=tuple(hold_fds), start_new_session=True)
        self._lock = threading.Lock()
        self.pid = self._proc.pid

    def _send(self, line: str) -> bool:
        with self._lock:
            pipe = self._proc.stdin
            if pipe is None or pipe.closed:
                return False
            try:
                pipe.write(line.encode() + b"\n")
                pipe.flush()
                return True
            except OSError:
                log.warning("faultplane: the guardian (pid %d) is gone: children would "
                            "outlive a crash of this process", self.pid)
                return False

    def watch_pause(self, pid: int) -> bool:
        """Announce that ``pid`` is about to be stopped (the guardian resumes it if this
        process dies); False if the guardian could not be told."""
        stat = guardian.process_stat(pid)
        return stat is not None and self._send(f"{guardian.PAUSE} {pid} {stat[2]}")

    def unwatch_pause(self, pid: int) -> None:
        """``pid`` was continued: nothing to resume any more."""
        self._send(f"{guardian.RESUME} {pid}")

    def watch_group(self, pid: int) -> None:
        """Tell the guardian about the process group a new run leads."""
        stat = guardian.process_stat(pid)
        if stat is not None:  # else it is gone already; its mark still names its children
            self._send(f"{guardian.GROUP} {stat[1]} {stat[2]}")

    def release(self) -> None:
        """The children are ended: let the guardian exit, and reap it."""
        if self._send(guardian.RELEASE):
            with self._lock:
                assert self._proc.stdin is not None
                with contextlib.suppress(OSError):
                    self._proc.stdin.close()
        try:
            self._proc.wait(GUARDIAN_EXIT_S)
        except subprocess.TimeoutExpired:
            log.warning("faultplane: the guardian (pid %d) did not exit: killing it",
                        self.pid)
            self._proc.kill()
            self._proc.wait()


class Launcher:
    """Starts, supervises and tears down a coordinator's children.

    ``hold_fds``: descriptors every child (and the guardian) inherits; the coordinator's
    domain lock, so that the domain stays reserved while any of them lives.
    """

    def __init__(self, log_dir: Path, *, hold_fds: Sequence[int] = (),
                 events: EventBus | None = None,
                 remove_after_crash: Path | None = None) -> None:
        self.log_dir = log_dir
        # Removed by the guardian once this process died and its children are gone.
        self._remove_after_crash = remove_after_crash
        self.events = events if events is not None else EventBus()  # every (re)start, exit
        self._children: list[ChildProcess] = []
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._hold_fds = tuple(hold_fds)
        self.mark = f"{ENV_LAUNCH}={secrets.token_hex(8)}"
        self._guardian: Guardian | None = None
        self._guardian_failed = False
        self._paused: set[int] = set()  # pids pause_node stopped and has not continued
        self._warned_sigint_ignored = False

    def children(self) -> list[ChildProcess]:
        with self._lock:
            return list(self._children)

    def child_by_pid(self, pid: int) -> ChildProcess | None:
        for child in self.children():
            if any(run.pid == pid for run in child.runs):
                return child
        return None

    def spawn(self, argv: Sequence[str], env: dict[str, str], *, name: str | None = None,
              respawn: bool = False, respawn_delay: float = 1.0,
              cwd: str | os.PathLike[str] | None = None, agent: bool = True) -> ChildProcess:
        """Start ``argv`` with exactly ``env`` (plus the launcher's mark).

        ``agent``: whether ``env`` gives it an agent (what its exit means to a wait).
        """
        if isinstance(argv, str) or not argv or not all(isinstance(a, str) for a in argv):
            raise TypeError("argv must be a non-empty sequence of strings")
        if respawn_delay < 0:
            raise ValueError(f"respawn_delay must be >= 0, got {respawn_delay!r}")
        if self._stopping.is_set():
            raise RuntimeError("the coordinator is shutting down")
        key, value = self.mark.split("=", 1)
        env = {**env, key: value}
        with self._lock:
            self._start_guardian()
            base = name or Path(argv[0]).name
            taken = {c.name for c in self._children}
            unique, n = base, 1
            while unique in taken:
                n += 1
                unique = f"{base}-{n}"
            child = ChildProcess(name=unique, argv=list(argv),
                                 log_path=self.log_dir / f"{unique}.log",
                                 respawn=respawn, respawn_delay=respawn_delay, agent=agent)
            self._start_run(child, env, cwd)
            self._children.append(child)
        threading.Thread(target=self._supervise, args=(child, env, cwd),
                         name=f"faultplane-supervise-{unique}", daemon=True).start()
        return child

    def _start_guardian(self) -> Guardian | None:
        """The guardian, started now if it is not running yet (under ``_lock``)."""
        if self._guardian is None and not self._guardian_failed:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            try:
                self._guardian = Guardian(self.log_dir, self.mark, self._hold_fds,
                                          self._remove_after_crash)
            except OSError:
                self._guardian_failed = True
                log.warning("faultplane: no guardian (children, and paused processes, "
                            "would outlive a crash of this process)", exc_info=True)
        return self._guardian

    def guard_pause(self, pid: int) -> bool:
        """Have the guardian resume ``pid`` if this process dies before :meth:`end_pause`
        (the guardian starts now if no child started it); False if it cannot."""
        if self._stopping.is_set():
            return False
        with self._lock:
            keeper = self._start_guardian()
            guarded = keeper is not None and keeper.watch_pause(pid)
            if guarded:
                self._paused.add(pid)
        return guarded

    def end_pause(self, pid: int) -> None:
        """``pid`` was continued (see :meth:`guard_pause`)."""
        with self._lock:
            keeper = self._guardian
            self._paused.discard(pid)
        if keeper is not None:
            keeper.unwatch_pause(pid)

    def _start_run(self, child: ChildProcess, env: dict[str, str],
                   cwd: str | os.PathLike[str] | None) -> None:
        self.log_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        logfile = _open_private_log(child.log_path)  # handed to the child
        try:
            header = f"--- faultplane: run {len(child.runs) + 1} of {child.argv!r}\n"
            logfile.write(header.encode())
            logfile.flush()
            self._warn_if_sigint_ignored()
            popen = subprocess.Popen(child.argv, env=env, cwd=cwd, stdin=subprocess.DEVNULL,
                                     stdout=logfile, stderr=subprocess.STDOUT,
                                     start_new_session=True, pass_fds=self._hold_fds)
        finally:
            logfile.close()
        if self._guardian is not None:
            self._guardian.watch_group(popen.pid)
        child.begin_run(popen)
        self.events.emit(ProcessStarted(name=child.name, pid=popen.pid, run=len(child.runs)))

    def _warn_if_sigint_ignored(self) -> None:
        # An ignored signal stays ignored across exec: a child of a test run started as a
        # background job of a non-interactive shell ignores Ctrl-C and the teardown's
        # SIGINT unless it installs a handler of its own (rclpy does; rcl's C API, shell
        # scripts and plain programs do not), and kill_node(..., SIGINT) misses it.
        if not self._warned_sigint_ignored and signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
            self._warned_sigint_ignored = True
            log.warning("faultplane: SIGINT is ignored in this process (a background job of a "
                        "non-interactive shell?): its children inherit that, and those that "
                        "install no SIGINT handler of their own (rclpy does; C nodes on rcl, "
                        "scripts do not) miss Ctrl-C and SIGINT; the teardown falls back to "
                        "SIGTERM after %g s", SIGINT_GRACE_S)

    def _supervise(self, child: ChildProcess, env: dict[str, str],
                   cwd: str | os.PathLike[str] | None) -> None:
        while True:
            popen = child.popen
            assert popen is not None
            code = popen.wait()
            run = child.end_run(code)
            self.events.emit(ProcessExited(name=child.name, pid=run.pid, returncode=code))
            if not child.respawn or self._stopping.wait(child.respawn_delay):
                return
            with self._lock:
                if self._stopping.is_set():
                    return
                try:
                    self._start_run(child, env, cwd)
                except OSError:
                    log.exception("faultplane could not respawn %s", child.name)
                    return

    def stop_all(self) -> None:
        """End every child: SIGINT, SIGTERM, SIGKILL with bounded waits; reap them all."""
        self._stopping.set()
        with self._lock:
            children = list(self._children)
            paused, self._paused = self._paused, set()
        for pid in paused:  # a stopped process acts on no signal but SIGKILL
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGCONT)
        for child in children:
            if child.is_running():
                _signal_group(child.pid, signal.SIGINT)
        _wait_all(children, SIGINT_GRACE_S)
        for sig, grace in ((signal.SIGTERM, SIGTERM_GRACE_S), (signal.SIGKILL, SIGKILL_GRACE_S)):
            alive = [c for c in children if c.is_running()]
            if not alive:
                break
            for child in alive:
                log.info("faultplane: %s (pid %d) still running, sending %s", child.name,
                         child.pid, sig.name)
                _signal_group(child.pid, sig)
            _wait_all(alive, grace)
        # Whatever the children left in their process groups goes too (only processes
        # created after that run started: a group id alone could have been reused).
        runs = {run.pid: run.started_at for child in children for run in child.runs}
        if runs:
            _kill_group_leftovers(runs)
        with self._lock:
            keeper, self._guardian = self._guardian, None
        if keeper is not None:
            keeper.release()


def _signal_group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def _kill_group_leftovers(runs: dict[int, float]) -> None:
    leftovers = []
    late = boot_time_error()  # create_time on time.time()'s clock (start_times.py)
    for proc in psutil.process_iter(["pid", "create_time"]):
        try:
            pgid = os.getpgid(proc.pid)
        except (ProcessLookupError, PermissionError):
            continue
        started = runs.get(pgid)
        if started is not None and proc.info["create_time"] + late >= started - 1.0:
            leftovers.append(proc)
    for proc in leftovers:
        with contextlib.suppress(psutil.Error):
            proc.kill()
    psutil.wait_procs(leftovers, timeout=SIGKILL_GRACE_S)


def _wait_all(children: list[ChildProcess], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for child in children:
        child.wait(max(0.0, deadline - time.monotonic()))
