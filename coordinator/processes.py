"""Processes that host ROS nodes: node -> pid lookup, command-line remaps, exits, respawns.

This is the process side of :func:`faultplane.kill_node`:

- :func:`node_names_from_cmdline` reads the node names a command line gives its process
  (``--ros-args -r __node:=NAME``, ``--remap``, node-specific ``old:__node:=NAME``,
  ``__ns:=``, the legacy bare ``__node:=``, and the executable name as a last resort).
- :func:`find_node_process` maps a fully-qualified node name to the one live process on
  this host that hosts it: the agent registry first, then the coordinator's children,
  then a psutil scan of this host's processes (same ROS domain) whose command line names
  the node. More than one live process is an :class:`AmbiguousNodeError`, never a guess.
- :func:`wait_for_exit` waits for that process to exit (the coordinator's children are
  reaped by the launcher's supervisor; the test's own children are never reaped, so their
  owner keeps their exit status; foreign processes are polled with psutil, a zombie counts
  as exited).
- :class:`RespawnWatch` watches, after a kill, for a new process hosting the same node:
  a new agent, a new run of a spawned child, or a psutil hit. The ROS graph is never
  evidence of life (a SIGKILLed node stays listed for about 20 s, the DDS participant
  lease); it only confirms that the node is visible again when the new process has no
  agent: the node's Fast DDS GIDs name the new process (:func:`graph_pids`), or, when
  they cannot tell, the graph lists one more instance of the name than the fewest seen
  since the exit. A new process whose agent (or GIDs) says it hosts other nodes is not
  the node back.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import psutil

from .graph import fully_qualified
from .names import validate_node_name

if TYPE_CHECKING:
    from .control import AgentInfo
    from .coordinator import Coordinator
    from .launcher import ChildProcess

log = logging.getLogger("faultplane.kill")

# Respawn watch cadence (seconds): cheap checks (agents, children, graph) and psutil scans.
POLL_PERIOD_S = 0.05
SCAN_PERIOD_S = 0.25
# A process created this long before the kill may still be its respawn (clock skew
# between psutil's create_time, derived from the boot time, and time.time()).
CREATE_TIME_SLACK_S = 0.5

# ROS arguments (inside --ros-args) that take a value which is not a remap rule.
_ROS_OPTIONS_WITH_VALUE = frozenset({
    "-p", "--param", "--params-file", "-e", "--enclave", "--log-level",
    "--log-config-file", "--log-file-name",
})
_REMAP_OPTIONS = frozenset({"-r", "--remap"})
_NODE_KEYS = frozenset({"__node", "__name"})  # __name: the deprecated alias
_NS_KEY = "__ns"
_PYTHON = re.compile(r"python[0-9.]*\Z")
# Interpreter options that take a value (python -W x script.py).
_PYTHON_OPTIONS_WITH_VALUE = frozenset({"-W", "-X", "-Q"})


# ---------------------------------------------------------------------- command lines
@dataclass(frozen=True)
class Remap:
    """One remap rule of a command line: ``[node:]key:=value``."""

    node: str | None
    key: str
    value: str


@dataclass(frozen=True)
class CmdlineNames:
    """The fully-qualified node names a command line gives its process.

    ``explicit``: named by a ``__node`` remap. ``implicit``: the executable's name (with
    the ``__ns`` remap applied), used only when the command line has no ``__node`` remap:
    weak evidence, consulted only when no process names the node explicitly.
    """

    explicit: frozenset[str] = frozenset()
    implicit: frozenset[str] = frozenset()

    def __contains__(self, name: object) -> bool:
        return name in self.explicit or name in self.implicit


def _parse_remap(rule: str) -> Remap | None:
    if ":=" not in rule:
        return None
    lhs, value = rule.split(":=", 1)
    node: str | None = None
    if ":" in lhs and "://" not in lhs:
        node, lhs = lhs.split(":", 1)
    return Remap(node=node or None, key=lhs, value=value)


def ros_remaps(argv: Sequence[str]) -> list[Remap]:
    """The remap rules of ``argv``, in order.

    Rules are read after ``-r``/``--remap`` inside ``--ros-args`` sections (a ``--`` ends
    a section), and also as bare ``__node:=``/``__name:=``/``__ns:=`` tokens: inside a
    section, or anywhere in a command line without ``--ros-args`` (the older syntax some
    launchers and scripts still produce).
    """
    rules: list[Remap] = []
    in_ros_args = False
    tokens = list(argv)
    legacy = "--ros-args" not in tokens
    i = 0
    while i < len(tokens):
        token = tokens[i]
        if token == "--ros-args":
            in_ros_args = True
        elif token == "--" and in_ros_args:
            in_ros_args = False
        elif in_ros_args and token in _REMAP_OPTIONS:
            if i + 1 < len(tokens):
                rule = _parse_remap(tokens[i + 1])
                if rule is not None:
                    rules.append(rule)
            i += 1
        elif in_ros_args and token in _ROS_OPTIONS_WITH_VALUE:
            i += 1
        elif in_ros_args or legacy:
            rule = _parse_remap(token)
            if rule is not None and (rule.key in _NODE_KEYS or rule.key == _NS_KEY):
                rules.append(rule)
        i += 1
    return rules


def executable_name(argv: Sequence[str]) -> str | None:
    """The name a process is known by: its program, or for Python its script or module.

    ``/opt/ros/jazzy/lib/pkg/planner_server`` -> ``planner_server``; ``python3 -u
    talker.py`` -> ``talker``; ``python -m pkg.talker`` -> ``talker``; ``python -c ...``
    -> None.
    """
    if not argv:
        return None
    program = Path(argv[0]).name
    if not _PYTHON.match(program):
        return program.removesuffix(".py") or None
    i = 1
    while i < len(argv):
        arg = argv[i]
        if arg == "-m":
            return argv[i + 1].rsplit(".", 1)[-1] if i + 1 < len(argv) else None
        if arg.startswith("-m") and len(arg) > 2:
            return arg[2:].rsplit(".", 1)[-1]
        if arg == "-c" or arg.startswith("-c"):
            return None
        if arg in _PYTHON_OPTIONS_WITH_VALUE:
            i += 2
            continue
        if arg == "-":
            return None  # the script comes from stdin
        if not arg.startswith("-"):
            return Path(arg).name.removesuffix(".py") or None
        i += 1
    return None


def _namespace(value: str) -> str:
    value = value.strip()
    if not value.startswith("/"):
        value = "/" + value
    return value.rstrip("/")


def _valid(name: str) -> str | None:
    try:
        return validate_node_name(name)
    except (TypeError, ValueError):
        return None


def node_names_from_cmdline(argv: Sequence[str]) -> CmdlineNames:
    """The fully-qualified node names ``argv`` gives its process (see :class:`CmdlineNames`).

    As in rcl, the first matching rule wins: a node-specific rule (``talker:__node:=x``)
    names the node it targets, a global ``__node:=x`` names every other node; ``__ns``
    rules (global or node-specific) give the namespace, default ``/``.
    """
    rules = ros_remaps(argv)
    global_ns: str | None = None
    node_ns: dict[str, str] = {}
    for rule in rules:
        if rule.key != _NS_KEY:
            continue
        if rule.node is None:
            if global_ns is None:
                global_ns = _namespace(rule.value)
        else:
            node_ns.setdefault(rule.node, _namespace(rule.value))
    explicit: set[str] = set()
    seen_targets: set[str | None] = set()
    for rule in rules:
        if rule.key not in _NODE_KEYS or rule.node in seen_targets or not rule.value:
            continue
        seen_targets.add(rule.node)
        ns = node_ns.get(rule.node, global_ns) if rule.node is not None else global_ns
        name = _valid(fully_qualified(rule.value, ns or ""))
        if name is not None:
            explicit.add(name)
    implicit: set[str] = set()
    if not explicit:
        exe = executable_name(argv)
        if exe:
            name = _valid(fully_qualified(exe, global_ns or ""))
            if name is not None:
                implicit.add(name)
    return CmdlineNames(frozenset(explicit), frozenset(implicit))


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


def _parent_of(pid: int) -> int | None:
    try:
        return psutil.Process(pid).ppid()
    except psutil.Error:
        return None


# ---------------------------------------------------------------------- lookup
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

    def describe(self) -> str:
        cmd = " ".join(self.cmdline)
        if len(cmd) > 160:
            cmd = cmd[:157] + "..."
        return f"pid {self.pid} (found via {self.source}: {cmd!r})"


def _live_process(pid: int) -> psutil.Process | None:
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
        value = proc.environ().get("ROS_DOMAIN_ID", "").strip()
    except psutil.Error:
        return None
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
    for proc in psutil.process_iter(["create_time"]):
        if proc.pid in skip:
            continue
        created = proc.info.get("create_time")
        if created is None:
            continue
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
        if _live_process(proc.pid) is None:
            continue
        hits[proc.pid] = CmdlineMatch(proc, float(created), argv, names)
    kept = drop_ancestors(hits, _parent_of)
    return [hits[pid] for pid in kept]


def find_node_process(coord: Coordinator, name: str) -> HostProcess | None:
    """The live process on this host that hosts node ``name``, or None if none does.

    Sources, in this order: the agent registry (an agent reports its process's nodes),
    the coordinator's children, a psutil scan of this host (see :func:`scan_processes`).
    Every source is consulted, so that two live processes hosting the name are an
    :class:`AmbiguousNodeError` listing both, not a guess; the first source that names a
    pid is the one reported. Command lines that name the node explicitly (``__node:=``)
    are preferred to executable-name matches, which are used only if there are none.
    Processes with an agent are judged by the agent's report alone.

    Raises RuntimeError if the node lives in this very process (the test process; without
    an in-process agent the graph's GIDs tell, see :func:`graph_pids`) or only on another
    host (it cannot be signalled from here).
    """
    validate_node_name(name)
    me = os.getpid()
    host = socket.gethostname()
    explicit: dict[int, HostProcess] = {}
    implicit: dict[int, HostProcess] = {}
    agent_pids: set[int] = set()
    elsewhere: list[str] = []
    launcher = coord.launcher
    for agent in coord.agents():
        on_this_host = not agent.host or agent.host == host
        if on_this_host:
            agent_pids.add(agent.pid)
        if name not in agent.nodes:
            continue
        if not on_this_host:
            elsewhere.append(f"pid {agent.pid} on {agent.host}")
            continue
        proc = _live_process(agent.pid)
        if proc is None:
            continue  # its token is about to go: the process is gone
        explicit.setdefault(agent.pid, HostProcess(
            pid=agent.pid, create_time=_create_time(proc, 0.0), source="agent",
            cmdline=_cmdline(proc) or list(agent.argv), nodes=list(agent.nodes),
            process=proc, child=launcher.child_by_pid(agent.pid), agent_id=agent.agent_id))
    for child in coord.children():
        if not child.is_running() or child.pid in agent_pids or child.pid == me:
            continue
        names = node_names_from_cmdline(child.argv)
        if name not in names:
            continue
        proc = _live_process(child.pid)
        if proc is None:
            continue
        table = explicit if name in names.explicit else implicit
        table.setdefault(child.pid, HostProcess(
            pid=child.pid, create_time=_create_time(proc, 0.0),
            source="child" if table is explicit else "executable", cmdline=list(child.argv),
            nodes=sorted(names.explicit or names.implicit), process=proc, child=child))
    for hit in scan_processes(name, coord.domain_id, exclude=agent_pids):
        table = explicit if name in hit.names.explicit else implicit
        table.setdefault(hit.process.pid, HostProcess(
            pid=hit.process.pid, create_time=hit.create_time,
            source="cmdline" if table is explicit else "executable", cmdline=hit.cmdline,
            nodes=sorted(hit.names.explicit or hit.names.implicit), process=hit.process,
            child=launcher.child_by_pid(hit.process.pid)))
    for table in (explicit, implicit):
        if not table:
            continue
        # Wrappers repeat a command line; an agent's report is never a wrapper's.
        kept = set(drop_ancestors(table, _parent_of))
        candidates = [c for pid, c in table.items() if pid in kept or c.source == "agent"]
        if len(candidates) > 1:
            raise AmbiguousNodeError(
                f"node {name} maps to {len(candidates)} live processes, refusing to guess: "
                + "; ".join(c.describe() + (" = this test process" if c.pid == me else "")
                            for c in candidates), candidates)
        if candidates[0].pid == me:
            raise RuntimeError(f"node {name} is hosted by this (test) process, pid {me}: "
                               "faultplane will not signal itself")
        return candidates[0]
    if elsewhere:
        raise RuntimeError(f"node {name} is hosted on another host ({', '.join(elsewhere)}): "
                           "only processes of this host can be signalled")
    if me & 0xFFFF in graph_pids(coord).get(name, set()):  # a node here, and no agent
        raise RuntimeError(f"node {name} is hosted by this (test) process, pid {me}: "
                           "faultplane will not signal itself")
    return None


# ---------------------------------------------------------------------- exits
@dataclass(frozen=True)
class ExitInfo:
    """How a process ended: when, and its return code when known.

    ``returncode`` is negative for a signal (as in subprocess), None when the process was
    not our child (its status belongs to its own parent).
    """

    exited_at: float
    returncode: int | None

    @property
    def exit_signal(self) -> int | None:
        """The signal that ended it, if known."""
        if self.returncode is not None and self.returncode < 0:
            return -self.returncode
        return None


def wait_for_exit(host: HostProcess, timeout: float) -> ExitInfo | None:
    """Wait up to ``timeout`` s for ``host`` to exit; None if it is still alive then.

    A coordinator child is waited for through its run (its supervisor reaps it). A child
    of this process that the coordinator did not start (the test's own
    ``subprocess.Popen``) is waited for without reaping it, so its owner still gets its
    exit status. Any other process is polled with psutil; a zombie counts as exited.
    """
    deadline = time.monotonic() + timeout
    child = host.child
    if child is not None:
        run = next((r for r in list(child.runs) if r.pid == host.pid), None)
        if run is not None:
            with child._changed:
                while run.ended_at is None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    child._changed.wait(remaining)
            return ExitInfo(exited_at=run.ended_at, returncode=run.returncode)
    if _parent_of(host.pid) == os.getpid():
        return _wait_without_reaping(host.pid, deadline)
    proc = host.process
    while True:
        remaining = deadline - time.monotonic()
        try:
            proc.wait(timeout=max(0.0, min(0.1, remaining)))
            return ExitInfo(exited_at=time.time(), returncode=None)
        except psutil.NoSuchProcess:
            return ExitInfo(exited_at=time.time(), returncode=None)
        except psutil.TimeoutExpired:
            pass
        try:
            if proc.status() == psutil.STATUS_ZOMBIE:
                return ExitInfo(exited_at=time.time(), returncode=None)  # its parent reaps it
        except psutil.NoSuchProcess:
            return ExitInfo(exited_at=time.time(), returncode=None)
        except psutil.Error:
            pass
        if remaining <= 0:
            return None


def _wait_without_reaping(pid: int, deadline: float) -> ExitInfo | None:
    """Wait for our own child ``pid`` to exit, leaving it for its owner to reap (WNOWAIT)."""
    while True:
        try:
            info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT | os.WNOHANG)
        except ChildProcessError:  # reaped meanwhile by its owner: its status is gone
            return ExitInfo(exited_at=time.time(), returncode=None)
        if info is not None:
            code = info.si_status if info.si_code == os.CLD_EXITED else -info.si_status
            return ExitInfo(exited_at=time.time(), returncode=code)
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.01)  # waitid has no timeout; a child's exit has no other notification


def describe_state(proc: psutil.Process) -> str:
    """A short account of a process's state for error messages."""
    try:
        with proc.oneshot():
            return (f"status {proc.status()}, cmdline {' '.join(proc.cmdline())!r}")
    except psutil.NoSuchProcess:
        return "exited"
    except psutil.Error as exc:
        return f"unknown ({exc})"


# ---------------------------------------------------------------------- graph pids
EPROSIMA_VENDOR = b"\x01\x0f"
# Topics every rclpy node publishes on unless told not to.
_NODE_TOPICS = ("/rosout", "/parameter_events")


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


def _agent_of(coord: Coordinator, pid: int) -> AgentInfo | None:
    return next((a for a in coord.agents() if a.pid == pid), None)


# ---------------------------------------------------------------------- respawns
@dataclass
class Respawn:
    """A new process hosting the node, and when the node was visible again.

    ``evidence``: how the process was found (``agent``, ``child``, ``psutil``), or
    ``graph`` when no process of this host could be found but the ROS graph lists one more
    instance of the name than the fewest since the exit (a new participant: ``pid`` is
    None). ``visibility``: what showed the node is back (``agent``: its agent reports the
    node; ``graph``: that same graph rule), None while it is not confirmed.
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
    ``POLL_PERIOD_S`` and scans this host's processes every ``SCAN_PERIOD_S`` (a
    :meth:`wake` call polls at once). ``on_respawn`` is called when a new process is
    found, ``on_visible`` when the node is visible again; polling stops then.
    """

    def __init__(self, coord: Coordinator, name: str, killed: HostProcess, killed_at: float,
                 *, on_respawn: RespawnCallback, on_visible: RespawnCallback) -> None:
        self._coord = coord
        self.name = name
        self._killed = killed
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
                    and _live_process(respawn.pid) is None):
                log.info("faultplane: %s: respawned pid %d exited before the node was seen",
                         self.name, respawn.pid)
                respawn = None
            if respawn is None:
                found = self._find(scan)
                if found is None and scan and self._new_on_graph():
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

    def _visibility(self, pid: int | None) -> str | None:
        # "Visible again" means the named node in the new process, not the name anywhere.
        if pid is not None:
            agent = _agent_of(self._coord, pid)
            if agent is not None:  # its agent's report is the truth
                return "agent" if self.name in agent.nodes else None
            pids = graph_pids(self._coord).get(self.name)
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
        agent = _agent_of(self._coord, respawn.pid)
        if agent is not None:
            return None if self.name in agent.nodes else sorted(agent.nodes)
        pid = respawn.pid & 0xFFFF
        hosted = sorted(n for n, pids in graph_pids(self._coord).items() if pid in pids)
        if not hosted or self.name in hosted:
            return None
        return hosted

    def _find(self, scan: bool) -> Respawn | None:
        killed = self._killed
        me = os.getpid()
        now = time.time()
        for agent in self._coord.agents():
            if (self.name in agent.nodes and agent.pid not in (killed.pid, me)
                    and (not agent.host or agent.host == socket.gethostname())):
                proc = _live_process(agent.pid)
                if proc is not None:
                    return Respawn(agent.pid, _create_time(proc, now), now, "agent")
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
        if not scan:
            return None
        hits = scan_processes(self.name, self._coord.domain_id, exclude={killed.pid},
                              created_after=self._killed_at - CREATE_TIME_SLACK_S,
                              same_cmdline=killed.cmdline or None)
        for hit in sorted(hits, key=lambda h: h.create_time):
            if (self.name in hit.names.explicit or hit.cmdline == killed.cmdline
                    or killed.source == "executable"):
                return Respawn(hit.process.pid, hit.create_time, now, "psutil")
        return None

    def alive_and_listed(self) -> bool:
        """The new process is alive, the graph lists the node, and nothing can tell more.

        Nothing can: the process has no agent, and the graph cannot say which process
        hosts the node (see :func:`graph_pids`).
        """
        respawn = self.respawn
        return (respawn is not None and respawn.pid is not None
                and _live_process(respawn.pid) is not None and bool(self.on_graph)
                and _agent_of(self._coord, respawn.pid) is None
                and self.name not in graph_pids(self._coord))


def _create_time(proc: psutil.Process, default: float) -> float:
    with contextlib.suppress(psutil.Error):
        return float(proc.create_time())
    return default
