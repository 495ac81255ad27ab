"""kill_node: signal the process hosting a node, assert it exits, watch for it coming back.

See docs/kill_node.md for the behaviour, the defaults and the limits.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import signal as _signal
import time
from types import TracebackType

import psutil

from ..coordinator import Coordinator
from ..events import AgentJoined, AgentLost, Event, NodeExit, NodeKill, NodeRespawn
from ..names import validate_node_name
from ..processes import (
    HostProcess,
    Respawn,
    RespawnWatch,
    continue_if_stopped,
    describe_state,
    wait_for_exit,
)
from .arguments import finite_number
from .node_block import (
    DEFAULT_DISCOVERY_TIMEOUT_S,
    NodeProcessBlock,
    NodeProcessHandle,
    check_coordinator,
    check_discovery_timeout,
)

log = logging.getLogger("faultplane.kill")

DEFAULT_WAIT_FOR_EXIT_S = 5.0
DEFAULT_RESPAWN_TIMEOUT_S = 15.0
# With escalate=True: how long SIGKILL gets, at least (a SIGKILLed process still needs
# to be reaped, which is slow on a loaded machine).
ESCALATE_WAIT_S = 5.0


def signal_name(number: int) -> str:
    """``SIGTERM`` for 15; ``SIG<n>`` for numbers without a name (real-time signals)."""
    try:
        return _signal.Signals(number).name
    except ValueError:
        return f"SIG{number}"


def _check_signal(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"signal must be a signal number (int or signal.Signals), got "
                        f"{type(value).__name__}")
    number = int(value)
    if number not in {int(s) for s in _signal.valid_signals()} or number == 0:
        raise ValueError(f"signal must be a valid signal number, got {value!r}")
    return number


def _check_bool(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
    return value


def _positive(name: str, value: object) -> float:
    number = finite_number(name, value)
    if number <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return number


class NodeKilledHandle(NodeProcessHandle):
    """What ``with kill_node(...) as handle:`` binds; updated live during the block.

    The kill: ``name``, ``pid`` (the process signalled), ``signal``, ``started_at`` (the
    kill's ``time.time()``), ``source`` (how the pid was found: ``agent``, ``child``,
    ``cmdline``, ``executable``), ``hosted_nodes`` (every node that process was known to
    host) and ``whole_process`` (True if it hosted other nodes as well, as a component
    container does: the whole process was signalled); see :class:`NodeProcessHandle`.

    The exit: ``exited_at``, ``returncode`` (negative for a signal; None when the process
    was not a child of this test process or of its coordinator, so its status could not
    be read), ``exit_signal``, ``escalated`` (SIGKILL followed, with ``escalate=True``).

    The respawn: ``respawned`` (a new live process, with another pid, hosts the node),
    ``respawned_pid``, ``respawn_evidence`` (``agent``, ``child``, ``psutil``; or
    ``graph``, with ``respawned_pid`` None, when only a new ROS graph entry shows it),
    ``respawn_started_at`` (the new process's start), ``respawned_at`` (when the node was
    visible again), ``respawn_latency`` (``respawned_at - exited_at``, seconds; None until
    the node is visible again) and ``respawn_visibility`` (``agent`` or ``graph``).
    """

    def __init__(self, name: str, sig: int) -> None:
        super().__init__(name)
        self.signal = sig
        self.started_at: float | None = None
        self.exited_at: float | None = None
        self.returncode: int | None = None
        self.exit_signal: int | None = None
        self.escalated = False
        self.respawned = False
        self.respawned_pid: int | None = None
        self.respawn_evidence: str | None = None
        self.respawn_started_at: float | None = None
        self.respawned_at: float | None = None
        self.respawn_latency: float | None = None
        self.respawn_visibility: str | None = None
        self.closed_at: float | None = None

    kind = "kill_node"

    @property
    def signal_name(self) -> str:
        return signal_name(self.signal)

    @property
    def entered_at(self) -> float | None:
        """The entry's barrier: the signalled process is gone (``exited_at``)."""
        return self.exited_at

    @property
    def left_at(self) -> float | None:
        """The exit's return (after the wait for the respawn, with ``expect_respawn``)."""
        return self.closed_at

    @property
    def active(self) -> bool:
        """True while the block is open."""
        return self.started_at is not None and self.closed_at is None

    def __repr__(self) -> str:
        back = (f" respawned pid={self.respawned_pid} latency={self.respawn_latency}"
                if self.respawned else "")
        return (f"<NodeKilledHandle {self.name} pid={self.pid} {self.signal_name} "
                f"returncode={self.returncode}{back}>")


class KillNodeBlock(NodeProcessBlock):
    """``kill_node``'s ``with`` block (see :func:`kill_node`)."""

    what = "kill_node"

    def __init__(self, name: str, sig: int, wait_for_exit: float, *,
                 coordinator: Coordinator | None, expect_respawn: bool, escalate: bool,
                 respawn_timeout: float, discovery_timeout: float) -> None:
        self.signal = sig
        self.wait_for_exit = wait_for_exit
        self.expect_respawn = expect_respawn
        self.escalate = escalate
        self.respawn_timeout = respawn_timeout
        self.handle = NodeKilledHandle(name, sig)
        super().__init__(name, self.handle, coordinator=coordinator,
                         discovery_timeout=discovery_timeout)
        self._watch: RespawnWatch | None = None
        self._instead = ""  # what came back instead of the node, for the error

    # ------------------------------------------------------------------ entry
    def __enter__(self) -> NodeKilledHandle:
        coord = self.enter_once()
        handle = self.handle
        host = self.locate(coord, handle.signal_name)
        self.listen()
        try:
            self._kill(coord, host)
            assert handle.exited_at is not None
            self._watch = RespawnWatch(coord, self.name, host, handle.exited_at,
                                       on_respawn=self._on_respawn,
                                       on_visible=self._on_visible)
            self._watch.start()
        except BaseException:
            # Any way out but the return (KeyboardInterrupt included) leaves nothing
            # running: no listener, no watch. The kill itself cannot be taken back.
            if self._watch is not None:
                self._watch.stop()
            self.stop_listening()
            handle.closed_at = time.time()
            raise
        return handle

    def _kill(self, coord: Coordinator, host: HostProcess) -> None:
        handle = self.handle
        handle.started_at = time.time()
        self.emit(coord, NodeKill(name=self.name, pid=host.pid, signal=self.signal,
                                   signal_name=handle.signal_name, source=host.source,
                                   time=handle.started_at))
        log.info("faultplane: sending %s to pid %d (%s)", handle.signal_name, host.pid,
                 self.name)
        try:
            host.process.send_signal(self.signal)  # checks the pid was not reused
        except psutil.NoSuchProcess as exc:
            raise LookupError(f"node {self.name}: pid {host.pid} exited before it could be "
                              "signalled") from exc
        # A stopped process (pause_node) gets the signal only once continued, as a
        # shell's kill does for a stopped job.
        continue_if_stopped(host.process)
        info = wait_for_exit(host, self.wait_for_exit)
        if info is None and self.escalate and self.signal != _signal.SIGKILL:
            log.warning("faultplane: pid %d (%s) still alive %.1f s after %s: sending SIGKILL",
                        host.pid, self.name, self.wait_for_exit, handle.signal_name)
            handle.escalated = True
            with contextlib.suppress(psutil.NoSuchProcess):
                host.process.send_signal(_signal.SIGKILL)
            info = wait_for_exit(host, max(self.wait_for_exit, ESCALATE_WAIT_S))
        if info is None:
            state = describe_state(host.process)
            hint = "" if self.escalate else " (pass escalate=True to follow up with SIGKILL)"
            raise RuntimeError(
                f"node {self.name}: pid {host.pid} is still alive {self.wait_for_exit:.1f} s "
                f"after {handle.signal_name}{' and SIGKILL' if handle.escalated else ''}: "
                f"{state}{hint}")
        handle.exited_at, handle.returncode = info.exited_at, info.returncode
        handle.exit_signal = info.exit_signal
        self.emit(coord, NodeExit(name=self.name, pid=host.pid, returncode=info.returncode,
                                   signal=info.exit_signal, escalated=handle.escalated,
                                   time=info.exited_at))

    # ------------------------------------------------------------------ live updates
    def on_event(self, event: Event) -> None:
        if isinstance(event, AgentJoined | AgentLost) and self._watch is not None:
            self._watch.wake()

    def _on_respawn(self, respawn: Respawn) -> None:
        handle = self.handle
        handle.respawned_pid = respawn.pid
        handle.respawn_evidence = respawn.evidence
        handle.respawn_started_at = respawn.started_at
        handle.respawned = True

    def _on_visible(self, respawn: Respawn) -> None:
        handle = self.handle
        assert handle.exited_at is not None and respawn.visible_at is not None
        handle.respawned_pid = respawn.pid
        handle.respawn_visibility = respawn.visibility
        handle.respawned_at = respawn.visible_at
        handle.respawn_latency = max(0.0, respawn.visible_at - handle.exited_at)
        if self._coordinator is not None:
            self.emit(self.coordinator, NodeRespawn(
                name=self.name, old_pid=handle.pid, latency=handle.respawn_latency,
                evidence=respawn.evidence, visibility=respawn.visibility,
                pid=respawn.pid, time=respawn.visible_at))

    # ------------------------------------------------------------------ exit
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        coord, watch, handle = self.coordinator, self._watch, self.handle
        assert watch is not None
        try:
            if self.expect_respawn and exc_type is None:
                deadline = time.monotonic() + self.respawn_timeout
                watch.wake()
                while not watch.visible.wait(min(0.1, max(0.0, deadline - time.monotonic()))):
                    if time.monotonic() >= deadline:
                        break
            watch.stop()
            if coord.started:
                try:
                    watch.poll_once(scan=True)  # a respawn just before the exit counts too
                except Exception:
                    log.exception("faultplane: last respawn check of %s failed", self.name)
        finally:
            watch.stop()  # also when interrupted while waiting for the respawn
            self.stop_listening()
            handle.closed_at = time.time()
        hosts = watch.respawn_hosts_other_nodes() if coord.started else None
        if hosts is not None:
            # A new process, but not the node: respawned means the named node is back.
            log.info("faultplane: pid %s started after %s exited, but hosts %s, not %s",
                     handle.respawned_pid, self.name, ", ".join(hosts) or "no node", self.name)
            self._instead = (f"; pid {handle.respawned_pid} (via {handle.respawn_evidence}) "
                             f"started instead, hosting {', '.join(hosts) or 'no node'}")
            handle.respawned, handle.respawned_pid = False, None
            handle.respawn_evidence = handle.respawn_started_at = None
        if exc_type is not None:
            return  # never mask the body's own exception
        if self.expect_respawn:
            self._check_came_back(watch)
        elif handle.respawned:
            self._fail_came_back()

    def _check_came_back(self, watch: RespawnWatch) -> None:
        handle = self.handle
        if handle.respawn_latency is not None:
            return
        if handle.respawned and watch.alive_and_listed():
            # No agent, and the graph never dropped the old entry: it cannot tell the new
            # node from the stale one. The process is alive and the name is listed.
            log.warning("faultplane: %s came back under pid %s, but its visibility could not "
                        "be told from the stale graph entry: respawn_latency stays None",
                        self.name, handle.respawned_pid)
            return
        if handle.respawned:
            raise AssertionError(
                f"node {self.name}: a new process (pid {handle.respawned_pid}, via "
                f"{handle.respawn_evidence}) started, but the node was not visible again "
                f"within {self.respawn_timeout:.1f} s after the block")
        raise AssertionError(
            f"node {self.name} (pid {handle.pid}, {handle.signal_name}) did not come back "
            f"within {self.respawn_timeout:.1f} s after the block (expect_respawn=True)"
            f"{self._instead}")

    def _fail_came_back(self) -> None:
        handle = self.handle
        assert handle.exited_at is not None
        when = handle.respawned_at or handle.respawn_started_at or time.time()
        stamp = time.strftime("%H:%M:%S", time.localtime(when)) + f".{int(when % 1 * 1000):03d}"
        under = (f"pid {handle.respawned_pid}" if handle.respawned_pid is not None
                 else "an unknown pid (a new entry on the ROS graph)")
        raise AssertionError(
            f"node {self.name} was expected to stay down but came back during the block: "
            f"under {under} at {stamp} ({when - handle.exited_at:.2f} s "
            f"after pid {handle.pid} exited; via {handle.respawn_evidence}). Pass "
            "expect_respawn=True if the test expects a respawn")


def kill_node(name: str, signal: int = signal.SIGTERM,
              wait_for_exit: float = DEFAULT_WAIT_FOR_EXIT_S, *,
              coordinator: Coordinator | None = None, expect_respawn: bool = False,
              escalate: bool = False, respawn_timeout: float = DEFAULT_RESPAWN_TIMEOUT_S,
              discovery_timeout: float = DEFAULT_DISCOVERY_TIMEOUT_S) -> KillNodeBlock:
    """Kill the process hosting node ``name``; assert it exits; watch it during the block.

    Args:
        name: fully-qualified node name (``/nav2_planner``, ``/ns/driver``).
        signal: the signal to send (default SIGTERM); sent once, as given.
        wait_for_exit: seconds the process gets to exit after the signal (default 5.0);
            if it is still alive then, RuntimeError with its pid, the signal and its state.
        coordinator: the run (default: the current coordinator).
        expect_respawn: the test expects the node back (a supervisor or watchdog). False
            (default): a respawn during the block is an AssertionError at exit. True: the
            exit waits up to ``respawn_timeout`` for the node to be visible again and is
            an AssertionError if it is not.
        escalate: send SIGKILL if the process survives ``wait_for_exit`` (default False:
            never escalate on its own, the test is about how the node handles ``signal``).
        respawn_timeout: how long the exit waits for the respawn with
            ``expect_respawn=True`` (default 15.0 s).
        discovery_timeout: how long entry waits for the node to be on the ROS graph and
            for its process to be found (default 5.0 s).

    Entry finds the node on the ROS graph (else LookupError listing the visible nodes),
    finds its one process (agent registry, spawned children, psutil scan of this host,
    then of the hosts whose host agent is connected; two candidates are an
    AmbiguousNodeError, a LookupError), signals it and waits for
    its exit. If the process hosts several nodes (a component container), the whole
    process is signalled (``handle.whole_process``). Kill, exit and respawn are events
    on the coordinator's timeline (``node_kill``, ``node_exit``, ``node_respawn``).

    Raises TypeError/ValueError for bad arguments, before anything is signalled.
    """
    validate_node_name(name)
    sig = _check_signal(signal)
    wait = _positive("wait_for_exit", wait_for_exit)
    respawn_wait = _positive("respawn_timeout", respawn_timeout)
    discovery = check_discovery_timeout(discovery_timeout)
    expect = _check_bool("expect_respawn", expect_respawn)
    escalate_ = _check_bool("escalate", escalate)
    check_coordinator(coordinator)
    return KillNodeBlock(name, sig, wait, coordinator=coordinator, expect_respawn=expect,
                         escalate=escalate_, respawn_timeout=respawn_wait,
                         discovery_timeout=discovery)
