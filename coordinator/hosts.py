"""The coordinator's side of the host agents (``faultplane host`` on other machines).

:class:`Hosts` sends a host agent its commands (signed, addressed to the host by name;
see coordinator/host_agent.py for what each does there), retrying while the host agent is
not connected yet, and measures each host's clock offset. :class:`RemoteChild` is a process
a host agent started for ``Coordinator.spawn(argv, host=...)``; :class:`RemoteProcess` is
a process of another host as ``kill_node`` and ``pause_node`` act on it: the psutil calls
they make, answered by that host's agent (with psutil there); :meth:`Hosts.find_node` is
the psutil scan for a node without an agent, run there.

Clocks: a host agent stamps every reply with its ``time.time()``; :meth:`Hosts.clock`
takes the reply of the shortest round trip of a few probes, and its offset (host clock
minus coordinator clock, at the probe's midpoint) is within half that round trip. Times a
host reports (a process's exit) are converted to the coordinator's clock with it.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import psutil

from faultplane_agent import protocol

from .control import ControlPlane

if TYPE_CHECKING:
    from .processes.lookup import CmdlineMatch

log = logging.getLogger("faultplane.hosts")

# How long a command waits for its host agent to be connected and answer.
DEFAULT_HOST_TIMEOUT_S = 10.0
CLOCK_PROBES = 5
# The process-state polling of a remote exit wait (one round trip per poll).
EXIT_POLL_S = 0.05


class HostUnavailable(RuntimeError):
    """No host agent of that name answered (not started, or its link is down)."""


@dataclass(frozen=True)
class HostClock:
    """A host's clock against the coordinator's: ``offset`` (host minus coordinator,
    seconds) is within ``uncertainty`` (half the probe's round trip)."""

    host: str
    offset: float
    uncertainty: float
    measured_at: float

    def to_coordinator(self, host_time: float) -> float:
        """A ``time.time()`` of the host, on the coordinator's clock."""
        return host_time - self.offset


class Hosts:
    """The host agents of a run, reached through its control plane."""

    def __init__(self, control: ControlPlane) -> None:
        self._control = control
        self._clocks: dict[str, HostClock] = {}
        self._used: set[str] = set()  # hosts this run started processes on
        self._lock = threading.Lock()

    def names(self, timeout: float = 2.0) -> list[str]:
        """The host agents connected now (their liveliness tokens)."""
        prefix = protocol.host_token_key(self._control.session_id, "")
        return sorted(key[len(prefix):] for key in
                      self._control.live_tokens(protocol.host_token_key(
                          self._control.session_id), timeout) if key.startswith(prefix))

    def command(self, host: str, kind: str, body: dict[str, Any], *,
                timeout: float = DEFAULT_HOST_TIMEOUT_S) -> dict[str, Any]:
        """Send ``kind`` to host agent ``host`` and return its ack's body.

        Retried until ``timeout`` while no host agent of that name answers (not connected
        yet, or a link coming back): then :class:`HostUnavailable`. An ack with ``ok``
        false is returned as it is (the caller says what it means).
        """
        protocol.check_host_name(host)
        key = protocol.host_command_key(self._control.session_id, host)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            for env in self._control.request(key, kind, body, to=[host],
                                             timeout=min(max(remaining, 0.05), 2.0)):
                if env.body.get("host") == host:
                    return env.body
            if time.monotonic() >= deadline:
                raise HostUnavailable(
                    f"no host agent {host!r} answered {kind} within {timeout:.1f} s: start "
                    f"`faultplane host --session-file session.json --name {host}` there "
                    f"(connected now: {', '.join(self.names(0.5)) or 'none'})")
            time.sleep(0.05)  # not connected yet: a get then returns no reply at once

    def nodes(self, host: str) -> list[str]:
        """The nodes the agents on ``host`` report now: narrow a topic fault to one host's
        nodes with ``nodes=coord.hosts.nodes("robot1")`` (their publishers, or their
        subscriptions at subscriber placement)."""
        protocol.check_host_name(host)
        return sorted({n for a in self._control.agents() if a.host == host for n in a.nodes})

    # ------------------------------------------------------------------ clocks
    def clock(self, host: str, *, refresh: bool = False) -> HostClock:
        """``host``'s clock offset (measured once, on first use, unless ``refresh``)."""
        with self._lock:
            known = self._clocks.get(host)
        if known is not None and not refresh:
            return known
        best: HostClock | None = None
        for _ in range(CLOCK_PROBES):
            sent = time.time()
            reply = self.command(host, protocol.CMD_CLOCK, {})
            back = time.time()
            half = (back - sent) / 2
            measured = HostClock(host, float(reply["time"]) - (sent + half), half, back)
            if best is None or measured.uncertainty < best.uncertainty:
                best = measured
        assert best is not None
        with self._lock:
            self._clocks[host] = best
        return best

    def clocks(self) -> dict[str, HostClock]:
        """The offsets measured so far, by host."""
        with self._lock:
            return dict(self._clocks)

    # ------------------------------------------------------------------ processes
    def spawn(self, host: str, argv: Sequence[str], *, name: str | None, respawn: bool,
              respawn_delay: float, agent: bool, env: Mapping[str, str] | None,
              cwd: str | None, timeout: float = DEFAULT_HOST_TIMEOUT_S) -> RemoteChild:
        if isinstance(argv, str) or not argv or not all(isinstance(a, str) for a in argv):
            raise TypeError("argv must be a non-empty sequence of strings")
        if respawn_delay < 0:
            raise ValueError(f"respawn_delay must be >= 0, got {respawn_delay!r}")
        with self._lock:
            self._used.add(host)
        reply = self.command(host, protocol.CMD_SPAWN, {
            "argv": list(argv), "name": name, "respawn": respawn,
            "respawn_delay": respawn_delay, "agent": agent, "env": dict(env or {}),
            "cwd": cwd}, timeout=timeout)
        if not reply.get("ok"):
            raise RuntimeError(f"host {host} could not start {argv[0]}: {reply.get('error')}")
        return RemoteChild(self, host, str(reply["name"]), int(reply["pid"]), list(argv),
                           str(reply.get("log", "")))

    def find_node(self, host: str, name: str, *, exclude: Iterable[int] = (),
                  created_after: float | None = None,
                  same_cmdline: Sequence[str] | None = None) -> list[CmdlineMatch]:
        """``scan_processes`` on ``host``, by its host agent: the live processes there whose
        command line names node ``name`` (in the run's domain; ``exclude``: pids of that
        host). ``created_after`` and the hits' ``create_time`` are on the coordinator's
        clock; each hit's ``process`` is a :class:`RemoteProcess`."""
        # Imported here: the processes package imports this module (HostUnavailable).
        from .processes.cmdline import CmdlineNames
        from .processes.lookup import CmdlineMatch

        clock = self.clock(host) if created_after is not None else None
        reply = self.command(host, protocol.CMD_FIND_NODE, {
            "name": name, "exclude": sorted(exclude),
            "created_after": None if clock is None or created_after is None
            else created_after + clock.offset,
            "same_cmdline": None if same_cmdline is None else list(same_cmdline)})
        if not reply.get("ok"):
            raise RuntimeError(f"host {host} could not look for node {name}: "
                               f"{reply.get('error')}")
        clock = clock or self.clock(host)
        return [CmdlineMatch(self.process(host, int(hit["pid"])),
                             clock.to_coordinator(float(hit["create_time"])),
                             [str(a) for a in hit["cmdline"]],
                             CmdlineNames(frozenset(hit["explicit"]),
                                          frozenset(hit["implicit"])))
                for hit in reply.get("processes", [])]

    def process(self, host: str, pid: int) -> RemoteProcess:
        return RemoteProcess(self, host, pid)

    def stop_children(self, timeout: float = 15.0) -> None:
        """End what this run started on every host (the coordinator's stop)."""
        with self._lock:
            used, self._used = sorted(self._used), set()
        for host in used:
            try:
                self.command(host, protocol.CMD_STOP_CHILDREN, {}, timeout=timeout)
            except HostUnavailable:
                log.warning("faultplane: host %s did not answer the stop: its host agent "
                            "ends its processes when it exits", host)


class RemoteProcess(psutil.Process):
    """A process of another host, as the node blocks use a ``psutil.Process``: the calls
    they make (signals, status, exit), answered by that host's agent.

    A subclass so that the blocks' code stays the one path; nothing of psutil's own state
    is used (``psutil.Process.__init__`` is not called: the pid is not of this host).
    """

    def __init__(self, hosts: Hosts, host: str, pid: int) -> None:
        self.hosts = hosts
        self.host = host
        self.remote_pid = pid

    @property
    def pid(self) -> int:
        return self.remote_pid

    def __repr__(self) -> str:
        return f"<RemoteProcess pid={self.remote_pid} host={self.host}>"

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, RemoteProcess) and other.host == self.host
                and other.remote_pid == self.remote_pid)

    def __hash__(self) -> int:
        return hash((self.host, self.remote_pid))

    def state(self) -> dict[str, Any]:
        return self.hosts.command(self.host, protocol.CMD_PROCESS, {"pid": self.remote_pid})

    def send_signal(self, sig: int) -> None:
        reply = self.hosts.command(self.host, protocol.CMD_SIGNAL,
                                   {"pid": self.remote_pid, "signal": int(sig)})
        if reply.get("gone"):
            raise psutil.NoSuchProcess(self.remote_pid)
        if not reply.get("ok"):
            raise psutil.Error(str(reply.get("error")))

    def status(self) -> Any:  # psutil's status literal, as the host's psutil gave it
        state = self.state()
        if not state.get("alive"):
            raise psutil.NoSuchProcess(self.remote_pid)
        return str(state["status"])

    def is_running(self) -> bool:
        return bool(self.state().get("alive"))

    def cmdline(self) -> list[str]:
        state = self.state()
        if not state.get("alive"):
            raise psutil.NoSuchProcess(self.remote_pid)
        return list(state.get("cmdline", []))

    def create_time(self) -> float:
        state = self.state()
        if not state.get("alive"):
            raise psutil.NoSuchProcess(self.remote_pid)
        return self.hosts.clock(self.host).to_coordinator(float(state["create_time"]))

    @contextlib.contextmanager
    def oneshot(self) -> Iterator[None]:
        yield

    def stop(self, timeout: float) -> bool:
        """SIGSTOP it and wait until every thread of it is stopped (its host agent reads
        its threads there, and continues it if this coordinator goes); False if they were
        not within ``timeout``. NoSuchProcess if it is gone."""
        self.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + timeout
        while True:
            state = self.state()
            if not state.get("alive"):
                raise psutil.NoSuchProcess(self.remote_pid)
            if state.get("threads_stopped"):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(EXIT_POLL_S)

    def wait_for_exit(self, timeout: float) -> tuple[float, int | None] | None:
        """(exit time on the coordinator's clock, return code if known), None if it is
        still alive after ``timeout``."""
        deadline = time.monotonic() + timeout
        clock = self.hosts.clock(self.host)
        while True:
            state = self.state()
            if not state.get("alive"):
                code = state.get("returncode")
                return (clock.to_coordinator(float(state["exited_at"])),
                        None if code is None else int(code))
            if state.get("status") == psutil.STATUS_ZOMBIE:
                return clock.to_coordinator(float(state["time"])), None
            if time.monotonic() >= deadline:
                return None
            time.sleep(EXIT_POLL_S)


class RemoteChild:
    """A process a host agent started for this run (``Coordinator.spawn(host=...)``)."""

    def __init__(self, hosts: Hosts, host: str, name: str, pid: int, argv: list[str],
                 log_path: str) -> None:
        self.hosts = hosts
        self.host = host
        self.name = name
        self.pid = pid  # of its first run, as its host numbers it
        self.argv = argv
        self.log_path = log_path  # on its host

    def __repr__(self) -> str:
        return f"<RemoteChild {self.name} pid={self.pid} host={self.host}>"

    def is_running(self) -> bool:
        return bool(self.hosts.command(self.host, protocol.CMD_PROCESS,
                                       {"pid": self.pid}).get("alive"))
