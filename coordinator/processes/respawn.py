"""After a kill: watching for a new process hosting the same node (:class:`RespawnWatch`).

Evidence is a new agent, a new run of a spawned child, or a psutil hit (on another host:
a new agent there, or, for a node without one, that host agent's psutil scan). The ROS
graph is never evidence of life (a SIGKILLed node stays listed for about 20 s, the DDS
participant lease); it only confirms that the node is visible again when the new process
has no agent: the node's Fast DDS GIDs name the new process (:func:`~.lookup.graph_pids`;
this host's processes only), or, when they cannot tell, the graph lists one more instance
of the name than the fewest seen since the exit. That count alone is a respawn only when no
process can be found; when the killed process had an agent it waits ``AGENT_GRACE_S`` for
the new agent's report first. A new process whose agent (or GIDs) says it hosts other
nodes is not the node back.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..graph import fully_qualified
from ..hosts import HostUnavailable
from .cmdline import node_names_from_cmdline
from .lookup import HostProcess, graph_pids, live_process, scan_processes
from .start_times import wall_create_time

if TYPE_CHECKING:
    from ..control import AgentInfo
    from ..coordinator import Coordinator

log = logging.getLogger("faultplane.kill")

# Respawn watch cadence (seconds): cheap checks (agents, children, graph) and psutil scans.
POLL_PERIOD_S = 0.05
SCAN_PERIOD_S = 0.25
# A process created this long before the kill may still be its respawn (a supervisor's
# child started within the kill's moment; start times are on time.time()'s clock to a
# tick, start_times.py).
CREATE_TIME_SLACK_S = 0.5
# A killed process with an agent is expected back with one: its new participant may reach
# the graph before its agent's report does (the agent joins in the background, over
# another network), so a graph-only respawn waits this long for that better evidence.
AGENT_GRACE_S = 2.0


def _on_host(agent: AgentInfo, host: str | None) -> bool:
    """Whether ``agent`` runs on ``host`` (None: this host)."""
    if host is None:
        return not agent.host or agent.host == socket.gethostname()
    return agent.host == host


def _agent_of(coord: Coordinator, pid: int, host: str | None = None) -> AgentInfo | None:
    # Pids are per host (another host's PID namespace numbers its own): match both.
    return next((a for a in coord.agents() if a.pid == pid and _on_host(a, host)), None)


@dataclass
class Respawn:
    """A new process hosting the node, and when the node was visible again.

    ``evidence``: how the process was found (``agent``, ``child``, ``psutil``), or
    ``graph`` when no process of this host could be found but the ROS graph lists one more
    instance of the name than the fewest since the exit (a new participant: ``pid`` is
    None; when the killed process had an agent, only after ``AGENT_GRACE_S`` of that
    without the new agent's report). ``visibility``: what showed the node is back
    (``agent``: its agent reports the node; ``graph``: that same graph rule), None while
    it is not confirmed.
    """

    pid: int | None
    started_at: float
    detected_at: float
    evidence: str
    visible_at: float | None = None
    visibility: str | None = None


RespawnCallback = Callable[[Respawn], None]


class RespawnWatch:
    """After a kill, watch for a new live process (new pid) hosting the same node.

    Polls the agent registry, the coordinator's children and the ROS graph every
    ``POLL_PERIOD_S`` and scans the killed process's host every ``SCAN_PERIOD_S`` (this
    host's processes, or, for another host's process without an agent, that host's,
    through its host agent); a :meth:`wake` call polls at once. ``on_respawn`` is called
    when a new process is found, ``on_visible`` when the node is visible again; polling
    stops then.
    """

    def __init__(self, coord: Coordinator, name: str, killed: HostProcess, killed_at: float,
                 *, on_respawn: RespawnCallback, on_visible: RespawnCallback) -> None:
        self._coord = coord
        self.name = name
        self._killed = killed
        self._host = killed.host  # None: this host; else through that host's agents only
        self._killed_at = killed_at
        self._on_respawn = on_respawn
        self._on_visible = on_visible
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.visible = threading.Event()
        self.respawn: Respawn | None = None
        self.fewest_on_graph: int | None = None
        self.on_graph: int | None = None
        self._new_on_graph_since: float | None = None  # monotonic
        self._last_scan = 0.0
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"faultplane-respawn-{self.name}",
                                        daemon=True)
        self._thread.start()

    def wake(self) -> None:
        self._wake.set()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _run(self) -> None:
        while not self._stop.is_set() and not self.visible.is_set():
            try:
                self.poll_once()
            except Exception:
                if self._stop.is_set() or not self._coord.started:
                    return
                log.exception("faultplane respawn watch of %s failed", self.name)
            self._wake.wait(POLL_PERIOD_S)
            self._wake.clear()

    def poll_once(self, *, scan: bool | None = None) -> Respawn | None:
        """One round of checks (``scan``: also scan processes; default: when it is due)."""
        with self._lock:
            if not self._coord.started:
                return self.respawn
            now = time.monotonic()
            if scan is None:
                scan = now - self._last_scan >= SCAN_PERIOD_S
            if scan:
                self._last_scan = now
            self._count_on_graph()
            respawn = self.respawn
            if (respawn is not None and respawn.pid is not None and respawn.visible_at is None
                    and not self._alive(respawn.pid)):
                log.info("faultplane: %s: respawned pid %d exited before the node was seen",
                         self.name, respawn.pid)
                respawn = None
            if respawn is None:
                found = self._find(scan)
                if found is None and scan and self._graph_evidence_due(now):
                    # No process of this host names it, but a new participant does.
                    stamp = time.time()
                    found = Respawn(None, stamp, stamp, "graph")
                if found is not None:
                    self.respawn = respawn = found
                    log.info("faultplane: %s came back under pid %s (%s)", self.name,
                             found.pid, found.evidence)
                    self._on_respawn(found)
            if respawn is not None and respawn.visible_at is None:
                visibility = self._visibility(respawn.pid)
                if visibility is not None:
                    respawn.visible_at, respawn.visibility = time.time(), visibility
                    self.visible.set()
                    self._on_visible(respawn)
            return self.respawn

    def _count_on_graph(self) -> None:
        try:
            names = self._coord.graph.node.get_node_names_and_namespaces()
        except Exception:
            log.debug("faultplane: graph query failed", exc_info=True)
            return
        count = sum(1 for n, ns in names if fully_qualified(n, ns) == self.name)
        self.on_graph = count
        if self.fewest_on_graph is None or count < self.fewest_on_graph:
            self.fewest_on_graph = count

    def _new_on_graph(self) -> bool:
        return (self.on_graph is not None and self.fewest_on_graph is not None
                and self.on_graph > self.fewest_on_graph)

    def _graph_evidence_due(self, now: float) -> bool:
        """A new graph instance, seen long enough when an agent's report is expected."""
        if not self._new_on_graph():
            self._new_on_graph_since = None
            return False
        if self._new_on_graph_since is None:
            self._new_on_graph_since = now
        return self._killed.agent_id is None or now - self._new_on_graph_since >= AGENT_GRACE_S

    def _visibility(self, pid: int | None) -> str | None:
        # "Visible again" means the named node in the new process, not the name anywhere.
        if pid is not None:
            agent = _agent_of(self._coord, pid, self._host)
            if agent is not None:  # its agent's report is the truth
                return "agent" if self.name in agent.nodes else None
            # Another host's pid: GIDs of every host carry their own host's pids, so only
            # the count of the name on the graph can tell.
            pids = graph_pids(self._coord).get(self.name) if self._host is None else None
            if pids is not None:
                return "graph" if pid & 0xFFFF in pids else None
        return "graph" if self._new_on_graph() else None

    def respawn_hosts_other_nodes(self) -> list[str] | None:
        """What the new process is known to host, if that is known and lacks the node.

        Known from its agent's report, or from the graph (Fast DDS GIDs carry the pid).
        None when the new process hosts the node, or when that cannot be told.
        """
        respawn = self.respawn
        if respawn is None or respawn.pid is None or respawn.visible_at is not None:
            return None
        agent = _agent_of(self._coord, respawn.pid, self._host)
        if agent is not None:
            return None if self.name in agent.nodes else sorted(agent.nodes)
        if self._host is not None:
            return None
        pid = respawn.pid & 0xFFFF
        hosted = sorted(n for n, pids in graph_pids(self._coord).items() if pid in pids)
        if not hosted or self.name in hosted:
            return None
        return hosted

    def _find(self, scan: bool) -> Respawn | None:
        killed = self._killed
        now = time.time()
        by_agent = self._find_agent(now)
        if by_agent is not None:
            return by_agent
        if self._host is None:
            by_child = self._find_child(now)
            if by_child is not None:
                return by_child
        elif killed.agent_id is not None:
            return None  # its new process has an agent too: that agent is the evidence
        if not scan:
            return None
        # Newer than the killed process too: a supervisor started just before it (a
        # watchdog whose command line names the node) is within the slack of the kill.
        created_after = max(self._killed_at - CREATE_TIME_SLACK_S, killed.create_time)
        same_cmdline = killed.cmdline or None
        if self._host is None:
            hits = scan_processes(self.name, self._coord.domain_id, exclude={killed.pid},
                                  created_after=created_after, same_cmdline=same_cmdline)
        else:  # that host's processes, scanned there by its host agent
            hits = self._coord.hosts.find_node(self._host, self.name, exclude={killed.pid},
                                               created_after=created_after,
                                               same_cmdline=same_cmdline)
        for hit in sorted(hits, key=lambda h: h.create_time):
            if (self.name in hit.names.explicit or hit.cmdline == killed.cmdline
                    or killed.source == "executable"):
                return Respawn(hit.process.pid, hit.create_time, now, "psutil")
        return None

    def _find_child(self, now: float) -> Respawn | None:
        """A new run of the killed child, or of a child whose command line names the node."""
        killed = self._killed
        for child in self._coord.children():
            related = child is killed.child or self.name in node_names_from_cmdline(
                child.argv).explicit
            if not related:
                continue
            for run in reversed(list(child.runs)):
                if run.pid == killed.pid or run.ended_at is not None:
                    continue
                if child is not killed.child and run.started_at < self._killed_at:
                    continue
                return Respawn(run.pid, run.started_at, now, "child")
        return None

    def _find_agent(self, now: float) -> Respawn | None:
        """A new agent on the killed process's host reporting the node."""
        killed, me = self._killed, os.getpid()
        for agent in self._coord.agents():
            if (self.name in agent.nodes and _on_host(agent, self._host)
                    and agent.pid != killed.pid and (self._host is not None or agent.pid != me)):
                if self._host is not None:  # its agent is there: so is its process
                    return Respawn(agent.pid, agent.joined_at, now, "agent")
                proc = live_process(agent.pid)
                if proc is not None:
                    return Respawn(agent.pid, wall_create_time(proc, now), now, "agent")
        return None

    def _alive(self, pid: int) -> bool:
        if self._host is None:
            return live_process(pid) is not None
        if _agent_of(self._coord, pid, self._host) is not None:
            return True
        try:  # no agent (yet): its host agent tells
            return self._coord.hosts.process(self._host, pid).is_running()
        except HostUnavailable:
            return True  # cannot tell now: keep what was found

    def alive_and_listed(self) -> bool:
        """The new process is alive, the graph lists the node, and nothing can tell more.

        Nothing can: the process has no agent, and the graph cannot say which process
        hosts the node (see :func:`graph_pids`; never for another host's process).
        """
        respawn = self.respawn
        return (respawn is not None and respawn.pid is not None
                and self._alive(respawn.pid) and bool(self.on_graph)
                and _agent_of(self._coord, respawn.pid, self._host) is None
                and (self._host is not None or self.name not in graph_pids(self._coord)))
