"""Node -> the one live process that hosts it (agents, children, psutil, host agents).

:func:`find_node_process` tries the agent registry first, then the coordinator's
children, then a psutil scan of this host's processes (same ROS domain) whose command line
names the node, then that scan on the other hosts (their host agents). More than one
live process is an :class:`AmbiguousNodeError`, never a guess. :func:`graph_pids` reads
which processes the ROS graph lists a node in (Fast DDS GIDs).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import psutil

from ..graph import fully_qualified
from ..names import validate_node_name
from .cmdline import CmdlineNames, node_names_from_cmdline
from .start_times import boot_time_error, wall_create_time

if TYPE_CHECKING:
    from ..control import AgentInfo
    from ..coordinator import Coordinator
    from ..launcher import ChildProcess

log = logging.getLogger("faultplane.kill")

def drop_ancestors(pids: Iterable[int], parent_of: Callable[[int], int | None]) -> list[int]:
    """``pids`` without those that are an ancestor of another of them.

    A wrapper (``ros2 run``, ``sh -c``, ``timeout``) repeats its child's command line: the
    node lives in the descendant, so the wrapper is not a candidate.
    """
    wanted = list(dict.fromkeys(pids))
    ancestors: set[int] = set()
    members = set(wanted)
    for pid in wanted:
        seen = {pid}
        parent = parent_of(pid)
        while parent is not None and parent > 0 and parent not in seen:
            seen.add(parent)
            if parent in members:
                ancestors.add(parent)
            parent = parent_of(parent)
    return [pid for pid in wanted if pid not in ancestors]


def parent_of(pid: int) -> int | None:
    try:
        return psutil.Process(pid).ppid()
    except psutil.Error:
        return None


class AmbiguousNodeError(LookupError):
    """A node name maps to more than one live process; ``candidates`` lists them."""

    def __init__(self, message: str, candidates: list[HostProcess]) -> None:
        super().__init__(message)
        self.candidates = candidates


@dataclass
class HostProcess:
    """The live process that hosts a node, and how it was found.

    ``source``: ``agent`` (the agent registry), ``child`` (a coordinator child whose
    command line names the node), ``cmdline`` (psutil: a command line on this host names
    it), ``executable`` (psutil or child: only the executable's name matches).
    ``nodes``: every node the process is known to host (the agent's report, else what its
    command line names).
    """

    pid: int
    create_time: float
    source: str
    cmdline: list[str]
    nodes: list[str]
    process: psutil.Process = field(repr=False)
    child: ChildProcess | None = None
    agent_id: str | None = None
    # Another host's process (its pid is that host's): reached through its host agent,
    # ``process`` is then a RemoteProcess. None: this host.
    host: str | None = None

    def describe(self) -> str:
        cmd = " ".join(self.cmdline)
        if len(cmd) > 160:
            cmd = cmd[:157] + "..."
        where = f" on {self.host}" if self.host is not None else ""
        return f"pid {self.pid}{where} (found via {self.source}: {cmd!r})"


def live_process(pid: int) -> psutil.Process | None:
    try:
        proc = psutil.Process(pid)
        if proc.status() == psutil.STATUS_ZOMBIE:
            return None
        return proc
    except psutil.Error:
        return None


def _cmdline(proc: psutil.Process) -> list[str]:
    try:
        return list(proc.cmdline())
    except psutil.Error:
        return []


def process_domain(proc: psutil.Process) -> int | None:
    """The ROS_DOMAIN_ID ``proc`` runs in (0 if unset), None if its environment is unreadable."""
    try:
        return process_domain_value(proc.environ().get("ROS_DOMAIN_ID"))
    except psutil.Error:
        return None


def process_domain_value(value: str | None) -> int | None:
    """The domain a ROS_DOMAIN_ID value means (0 if unset or empty), None if it is no number."""
    value = (value or "").strip()
    if not value:
        return 0
    try:
        return int(value)
    except ValueError:
        return None


@dataclass
class CmdlineMatch:
    """A psutil scan hit: the process and the names its command line gives it."""

    process: psutil.Process
    create_time: float
    cmdline: list[str]
    names: CmdlineNames


def scan_processes(name: str, domain_id: int, *, exclude: Iterable[int] = (),
                   created_after: float | None = None,
                   same_cmdline: Sequence[str] | None = None) -> list[CmdlineMatch]:
    """Live processes of this host whose command line names ``name`` (psutil scan).

    A process counts if ``name`` is among its explicit or implicit cmdline names, or its
    command line equals ``same_cmdline``. Processes of another ROS domain (read from
    their environment) are left out; one whose environment cannot be read is kept. Our
    own process and ``exclude`` are left out; so are wrappers of another hit (see
    :func:`drop_ancestors`).
    """
    skip = {os.getpid(), *exclude}
    same = list(same_cmdline) if same_cmdline else None
    hits: dict[int, CmdlineMatch] = {}
    late = boot_time_error()  # create_time on time.time()'s clock (start_times.py)
    for proc in psutil.process_iter(["create_time"]):
        if proc.pid in skip:
            continue
        created = proc.info.get("create_time")
        if created is None:
            continue
        created += late
        if created_after is not None and created < created_after:
            continue
        argv = _cmdline(proc)
        if not argv:
            continue
        names = node_names_from_cmdline(argv)
        if name not in names and argv != same:
            continue
        domain = process_domain(proc)
        if domain is not None and domain != domain_id:
            continue
        if live_process(proc.pid) is None:
            continue
        hits[proc.pid] = CmdlineMatch(proc, float(created), argv, names)
    kept = drop_ancestors(hits, parent_of)
    return [hits[pid] for pid in kept]


def find_node_process(coord: Coordinator, name: str) -> HostProcess | None:
    """The live process that hosts node ``name``, or None if none does.

    Sources, in this order: the agent registry (an agent reports its process's nodes; one
    on another host is reached through that host's agent), the coordinator's children, a
    psutil scan of this host (see :func:`scan_processes`), and, when this host has no
    candidate, the same scan on every host whose host agent is connected
    (``Hosts.find_node``: ``HostProcess.host`` says which).
    Every source is consulted, so that two live processes hosting the name are an
    :class:`AmbiguousNodeError` listing both, not a guess; the first source that names a
    pid is the one reported. Command lines that name the node explicitly (``__node:=``)
    are preferred to executable-name matches, which are used only if there are none.
    Processes with an agent are judged by the agent's report alone.

    Raises RuntimeError if the node lives in this very process (the test process; without
    an in-process agent the graph's GIDs tell, see :func:`graph_pids`) or only in an
    agent's process on another host without a host agent (it cannot be signalled).
    """
    validate_node_name(name)
    me = os.getpid()
    explicit: dict[int, HostProcess] = {}
    implicit: dict[int, HostProcess] = {}
    agent_pids, elsewhere = _from_agents(coord, name, explicit)
    _from_children(coord, name, explicit, implicit, skip=agent_pids | {me})
    for hit in scan_processes(name, coord.domain_id, exclude=agent_pids):
        table = explicit if name in hit.names.explicit else implicit
        table.setdefault(hit.process.pid, HostProcess(
            pid=hit.process.pid, create_time=hit.create_time,
            source="cmdline" if table is explicit else "executable", cmdline=hit.cmdline,
            nodes=sorted(hit.names.explicit or hit.names.implicit), process=hit.process,
            child=coord.launcher.child_by_pid(hit.process.pid)))
    if not any(c.host is None for table in (explicit, implicit) for c in table.values()):
        _from_host_agents(coord, name, explicit, implicit)
    for table in (explicit, implicit):
        if table:
            return _only_candidate(name, table, me)
    if elsewhere:
        raise RuntimeError(f"node {name} is hosted on another host ({', '.join(elsewhere)}) "
                           "that has no host agent: start `faultplane host` there to "
                           "signal its processes")
    if me & 0xFFFF in graph_pids(coord).get(name, set()):  # a node here, and no agent
        raise RuntimeError(f"node {name} is hosted by this (test) process, pid {me}: "
                           "faultplane will not signal itself")
    return None


# ---------------------------------------------------------------------- graph pids
EPROSIMA_VENDOR = b"\x01\x0f"
# Topics every rclpy node publishes on unless told not to.
_NODE_TOPICS = ("/rosout", "/parameter_events")


def _from_agents(coord: Coordinator, name: str,
                 explicit: dict[int, HostProcess]) -> tuple[set[int], list[str]]:
    """Add the agents that report ``name`` on this host; (every agent pid on this host,
    where else the name is hosted)."""
    host = socket.gethostname()
    agent_pids: set[int] = set()
    elsewhere: list[str] = []
    for agent in coord.agents():
        on_this_host = not agent.host or agent.host == host
        if on_this_host:
            agent_pids.add(agent.pid)
        if name not in agent.nodes:
            continue
        if not on_this_host:
            if agent.host in coord.hosts.names():  # its host agent signals it there
                explicit.setdefault(-len(explicit) - 1, remote_host_process(coord, agent))
            else:
                elsewhere.append(f"pid {agent.pid} on {agent.host}")
            continue
        proc = live_process(agent.pid)
        if proc is None:
            continue  # its token is about to go: the process is gone
        explicit.setdefault(agent.pid, HostProcess(
            pid=agent.pid, create_time=wall_create_time(proc, 0.0), source="agent",
            cmdline=_cmdline(proc) or list(agent.argv), nodes=list(agent.nodes),
            process=proc, child=coord.launcher.child_by_pid(agent.pid),
            agent_id=agent.agent_id))
    return agent_pids, elsewhere


def remote_host_process(coord: Coordinator, agent: AgentInfo) -> HostProcess:
    """The process of ``agent``, on another host whose host agent is connected."""
    remote = coord.hosts.process(agent.host, agent.pid)
    return HostProcess(pid=agent.pid, create_time=agent.joined_at, source="agent",
                       cmdline=list(agent.argv), nodes=list(agent.nodes), process=remote,
                       agent_id=agent.agent_id, host=agent.host)


def _from_host_agents(coord: Coordinator, name: str, explicit: dict[int, HostProcess],
                      implicit: dict[int, HostProcess]) -> None:
    """Add the processes of other hosts whose command line names ``name``: each connected
    host agent's psutil scan there, without the pids of that host's agents (their reports
    are the truth about them)."""
    agents = coord.agents()
    for host in coord.hosts.names():
        agent_pids = [a.pid for a in agents if a.host == host]
        for hit in coord.hosts.find_node(host, name, exclude=agent_pids):
            table = explicit if name in hit.names.explicit else implicit
            table[-len(table) - 1] = HostProcess(  # keys below 0: not this host's pids
                pid=hit.process.pid, create_time=hit.create_time,
                source="cmdline" if table is explicit else "executable",
                cmdline=hit.cmdline, nodes=sorted(hit.names.explicit or hit.names.implicit),
                process=hit.process, host=host)


def _from_children(coord: Coordinator, name: str, explicit: dict[int, HostProcess],
                   implicit: dict[int, HostProcess], skip: set[int]) -> None:
    """Add the running children whose command line names ``name`` (not in ``skip``)."""
    for child in coord.children():
        if not child.is_running() or child.pid in skip:
            continue
        names = node_names_from_cmdline(child.argv)
        if name not in names:
            continue
        proc = live_process(child.pid)
        if proc is None:
            continue
        table = explicit if name in names.explicit else implicit
        table.setdefault(child.pid, HostProcess(
            pid=child.pid, create_time=wall_create_time(proc, 0.0),
            source="child" if table is explicit else "executable", cmdline=list(child.argv),
            nodes=sorted(names.explicit or names.implicit), process=proc, child=child))


def _only_candidate(name: str, table: dict[int, HostProcess], me: int) -> HostProcess:
    """The one process of ``table`` hosting ``name``: AmbiguousNodeError for several,
    RuntimeError if it is this process."""
    # Wrappers repeat a command line; an agent's report is never a wrapper's, and a host
    # agent's scan has left out its host's wrappers. (Keys below 0 are other hosts'
    # processes: not this host's pids.)
    kept = set(drop_ancestors([pid for pid in table if pid > 0], parent_of))
    candidates = [c for pid, c in table.items()
                  if pid in kept or c.source == "agent" or c.host is not None]
    if len(candidates) > 1:
        raise AmbiguousNodeError(
            f"node {name} maps to {len(candidates)} live processes, refusing to guess: "
            + "; ".join(c.describe() + (" = this test process" if c.pid == me else "")
                        for c in candidates), candidates)
    if candidates[0].pid == me and candidates[0].host is None:
        raise RuntimeError(f"node {name} is hosted by this (test) process, pid {me}: "
                           "faultplane will not signal itself")
    return candidates[0]


def graph_pids(coord: Coordinator) -> dict[str, set[int]]:
    """Node name -> low 16 bits of the pids of the participants the ROS graph lists it in.

    Fast DDS writes the low 16 bits of its process id into bytes 4-5 of every GUID prefix,
    so the GIDs of a node's ``/rosout`` and ``/parameter_events`` publishers tell which
    process it lives in, stale entries of a killed process included. A node missing here
    cannot be told that way: it has no such publisher, or its GIDs are not Fast DDS's.
    """
    try:
        node = coord.graph.node
        infos = [info for topic in _NODE_TOPICS
                 for info in node.get_publishers_info_by_topic(topic)]
    except Exception:
        log.debug("faultplane: graph query failed", exc_info=True)
        return {}
    hosts: dict[str, set[int]] = {}
    for info in infos:
        gid = bytes(info.endpoint_gid)
        if len(gid) >= 6 and gid[:2] == EPROSIMA_VENDOR:
            name = fully_qualified(info.node_name, info.node_namespace)
            hosts.setdefault(name, set()).add(int.from_bytes(gid[4:6], "little"))
    return hosts
