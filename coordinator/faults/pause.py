"""pause_node: stop the process hosting a node (SIGSTOP) for the block, continue it at exit.

See docs/kill_node.md ("pause_node") for the behaviour, what the rest of the graph sees
and the limits.
"""

from __future__ import annotations

import logging
import socket
import time
from types import TracebackType

import psutil

from faultplane_agent.protocol import FaultSpec

from ..coordinator import Coordinator
from ..events import AgentLost, Event, NodePause, NodeResume
from ..hosts import RemoteProcess
from ..interrupts import run_to_completion
from ..names import validate_node_name
from ..processes import HostProcess, continue_process, describe_state, stop_process
from .node_block import (
    DEFAULT_DISCOVERY_TIMEOUT_S,
    NodeProcessBlock,
    NodeProcessHandle,
    check_coordinator,
)

log = logging.getLogger("faultplane.pause")

# How long the entry waits for every thread of the process to be stopped.
STOP_TIMEOUT_S = 2.0
# How long the exit waits for a resumed agent to be connected again (after a pause
# longer than the 1 s lease it reconnects) before it brings it to the open faults.
RESYNC_TIMEOUT_S = 5.0


class NodePausedHandle(NodeProcessHandle):
    """What ``with pause_node(...) as handle:`` binds.

    ``name``, ``pid`` (the process stopped), ``hosted_nodes``, ``whole_process``,
    ``source`` (see :class:`NodeProcessHandle`); ``paused_at`` (``time.time()`` once every
    thread of it was stopped), ``resumed_at`` (the SIGCONT at exit; None while paused, and
    when the process was gone by then, e.g. ``kill_node`` inside the block),
    ``lease_expired`` (its agent's 1 s lease ran out during the pause: the coordinator
    saw it lost) and ``resynced`` (after the exit: its agent acknowledged the faults open
    then; False without an agent).
    """

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.agent_id: str | None = None
        self.paused_at: float | None = None
        self.resumed_at: float | None = None
        self.lease_expired = False
        self.resynced = False

    kind = "pause_node"

    @property
    def entered_at(self) -> float | None:
        """The entry's barrier: every thread of the process is stopped (``paused_at``)."""
        return self.paused_at

    @property
    def left_at(self) -> float | None:
        """The exit's SIGCONT (``resumed_at``)."""
        return self.resumed_at

    @property
    def paused(self) -> bool:
        """True while the process is stopped by the block."""
        return self.paused_at is not None and self.resumed_at is None

    def __repr__(self) -> str:
        return (f"<NodePausedHandle {self.name} pid={self.pid} paused_at={self.paused_at} "
                f"resumed_at={self.resumed_at}>")


class PauseNodeBlock(NodeProcessBlock):
    """``pause_node``'s ``with`` block (see :func:`pause_node`)."""

    what = "pause_node"

    def __init__(self, name: str, *, coordinator: Coordinator | None) -> None:
        self.handle = NodePausedHandle(name)
        super().__init__(name, self.handle, coordinator=coordinator,
                         discovery_timeout=DEFAULT_DISCOVERY_TIMEOUT_S)
        self._host: HostProcess | None = None
        self._held: list[FaultSpec] = []  # the faults open when its agent was left out

    # ------------------------------------------------------------------ entry
    def __enter__(self) -> NodePausedHandle:
        coord = self.enter_once()
        host = self.locate(coord, "the pause")
        handle = self.handle
        # A pid names a process of one host: only this host's agents can be that one.
        here = socket.gethostname()
        handle.agent_id = host.agent_id or next(
            (a.agent_id for a in coord.agents()
             if a.pid == host.pid and host.host is None and a.host in ("", here)), None)
        # Another host's process: its host agent continues it if this process dies.
        if host.host is None and not coord.launcher.guard_pause(host.pid):
            raise RuntimeError(f"node {self.name}: no guardian process to resume pid "
                               f"{host.pid} if this test process dies: not paused")
        self._host = host
        self.listen()
        try:
            if handle.agent_id is not None:
                self._held = coord.fault_set.hold_agent(handle.agent_id)
            self._stop(host)
        except BaseException:
            # Any way out but the return leaves the process running and addressed.
            run_to_completion(lambda: self._resume(coord), f"resume of {self.name}")
            raise
        handle.paused_at = time.time()
        self.emit(coord, NodePause(name=self.name, pid=host.pid,
                                   hosted_nodes=handle.hosted_nodes, source=host.source,
                                   time=handle.paused_at))
        log.info("faultplane: paused pid %d (%s)", host.pid, self.name)
        return handle

    def _stop(self, host: HostProcess) -> None:
        try:
            if isinstance(host.process, RemoteProcess):  # its threads are read there
                stopped = host.process.stop(STOP_TIMEOUT_S)
            else:
                stopped = stop_process(host.process, STOP_TIMEOUT_S)
        except psutil.NoSuchProcess as exc:
            raise LookupError(f"node {self.name}: pid {host.pid} exited before it could be "
                              "paused") from exc
        if not stopped:
            raise RuntimeError(f"node {self.name}: pid {host.pid} was not stopped "
                               f"{STOP_TIMEOUT_S:.1f} s after SIGSTOP: "
                               f"{describe_state(host.process)}")

    def on_event(self, event: Event) -> None:
        if (isinstance(event, AgentLost) and self.handle.paused
                and event.agent == self.handle.agent_id):
            self.handle.lease_expired = True

    # ------------------------------------------------------------------ exit
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        coord = self.coordinator
        _, interrupt = run_to_completion(lambda: self._resume(coord),
                                         f"resume of {self.name}")
        if interrupt is not None and exc_type is None:
            raise interrupt

    def _resume(self, coord: Coordinator) -> None:
        """SIGCONT, then bring its agent to the faults open now; runs to its end."""
        handle, host = self.handle, self._host
        assert host is not None
        try:
            continued = continue_process(host.process)
            if continued and handle.paused_at is not None:  # not after a failed entry
                handle.resumed_at = time.time()
                log.info("faultplane: resumed pid %d (%s)", host.pid, self.name)
            if coord.started and host.host is None:  # else the stop released the guardian
                coord.launcher.end_pause(host.pid)
            if handle.agent_id is not None:
                self._resync(coord, handle.agent_id, continued)
        finally:
            self.stop_listening()
        if handle.resumed_at is not None and handle.paused_at is not None:
            self.emit(coord, NodeResume(
                name=self.name, pid=host.pid, paused_s=handle.resumed_at - handle.paused_at,
                resynced=handle.resynced, time=handle.resumed_at))

    def _resync(self, coord: Coordinator, agent_id: str, continued: bool) -> None:
        fault_set = coord.fault_set
        if not continued or not coord.started:
            fault_set.release_agent(agent_id)  # the process is gone (or the run is)
            return

        def connected() -> bool:
            return any(a.agent_id == agent_id for a in coord.agents())

        if not coord.control.wait(connected, RESYNC_TIMEOUT_S):
            fault_set.release_agent(agent_id)
            log.warning("faultplane: the agent of pid %d (%s) did not reconnect within "
                        "%.1f s of its resume", self.handle.pid, self.name, RESYNC_TIMEOUT_S)
            return
        self.handle.resynced = fault_set.resume_agent(agent_id, self._held)


def pause_node(name: str, *, coordinator: Coordinator | None = None) -> PauseNodeBlock:
    """Stop the process hosting node ``name`` (SIGSTOP) for the block; SIGCONT at exit.

    Args:
        name: fully-qualified node name (``/nav2_planner``, ``/ns/driver``).
        coordinator: the run (default: the current coordinator).

    Entry finds the node's one process as :func:`kill_node` does (LookupError when it is
    not on the ROS graph or no process of this host hosts it, AmbiguousNodeError for two
    candidates), tells the guardian process to resume it if the test process dies, sends
    SIGSTOP and returns once every thread of it is stopped. A process hosting several
    nodes is paused whole (``handle.whole_process``). While it is paused, fault blocks
    neither address nor wait for its agent; at exit the process gets SIGCONT and its agent
    is brought to the faults open then (those that ended during the pause removed, those
    opened installed) before the exit returns. Pause and resume are events on the
    coordinator's timeline (``node_pause``, ``node_resume``).

    Raises TypeError/ValueError for bad arguments, before anything is signalled.
    """
    validate_node_name(name)
    check_coordinator(coordinator)
    return PauseNodeBlock(name, coordinator=coordinator)
