"""What ``kill_node`` and ``pause_node`` share: finding the one process that hosts a node.

:class:`NodeProcessBlock` (a :class:`RunBlock`) waits for the node on the ROS graph, then
for its one live process (:func:`find_node_process`: this host's, or another's through
its host agent), and fills the :class:`NodeProcessHandle` fields both handles have. The
errors are the same for both blocks: LookupError (not on the graph, no process hosts it,
or the process is gone), an :class:`AmbiguousNodeError` (a LookupError) for two
candidates, RuntimeError for the test process itself or a host without a host agent.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from ..block_lifecycle import RunBlock
from ..coordinator import Coordinator
from ..events import Event
from ..graph import poll_graph
from ..names import validate_node_name
from ..processes import HostProcess, find_node_process
from .arguments import finite_number

log = logging.getLogger("faultplane.kill")

DEFAULT_DISCOVERY_TIMEOUT_S = 5.0


class NodeProcessHandle:
    """The process a node block acts on: ``name``, ``pid``, ``source`` (how the pid was
    found: ``agent``, ``child``, ``cmdline``, ``executable``), ``cmdline``,
    ``hosted_nodes`` (every node that process was known to host), ``whole_process``
    (True if it hosted other nodes as well: the whole process is acted on) and
    ``events`` (the block's own timeline events, as dicts)."""

    kind = ""  # the public function: kill_node, pause_node

    def __init__(self, name: str) -> None:
        self.name = name
        self.pid: int = -1
        self.source = ""
        self.cmdline: list[str] = []
        self.hosted_nodes: list[str] = []
        self.whole_process = False
        self.events: list[dict[str, Any]] = []

    @property
    def fault_id(self) -> str:
        """What names this fault on the timeline: the node (its events' ``name``)."""
        return self.name

    @property
    def entered_at(self) -> float | None:
        """When the block's entry had done its work (``time.time()``); None before.
        Each block says what that is; ``faultplane.reaction`` counts from here."""
        return None

    @property
    def left_at(self) -> float | None:
        """When the block's exit had done its work; None while it is open.
        ``faultplane.recovery`` counts from here."""
        return None


def check_coordinator(coordinator: object) -> Coordinator | None:
    """The ``coordinator=`` keyword: None or a Coordinator, else TypeError."""
    if coordinator is not None and not isinstance(coordinator, Coordinator):
        raise TypeError(f"coordinator must be a Coordinator, got {type(coordinator).__name__}")
    return coordinator


def check_discovery_timeout(value: object) -> float:
    number = finite_number("discovery_timeout", value)
    if number < 0:
        raise ValueError(f"discovery_timeout must be >= 0, got {value!r}")
    return number


def require_on_graph(coord: Coordinator, names: list[str], deadline: float,
                     waited: float) -> set[str]:
    """The nodes visible once every one of ``names`` is (waiting until ``deadline``);
    LookupError naming the missing ones and listing the visible nodes otherwise."""
    visible = poll_graph(coord.graph.node_names, lambda found: set(names) <= found, deadline)
    missing = [n for n in names if n not in visible]
    if missing:
        listed = ", ".join(sorted(visible)) or "none"
        raise LookupError(f"node {', '.join(missing)} is not on the ROS graph (waited "
                          f"{waited:.1f} s); visible nodes: {listed}")
    return visible


class NodeProcessBlock(RunBlock):
    """Base of the blocks that act on the process hosting node ``name``."""

    def __init__(self, name: str, handle: NodeProcessHandle, *,
                 coordinator: Coordinator | None, discovery_timeout: float) -> None:
        validate_node_name(name)
        self.name = name
        self.discovery_timeout = discovery_timeout
        super().__init__(coordinator)
        self.node_handle = handle

    def locate(self, coord: Coordinator, action: str) -> HostProcess:
        """The one live process hosting the node, recorded in the handle.

        ``action`` (``SIGTERM``, ``the pause``) names what goes to the whole process in
        the warning for a process that hosts other nodes too.
        """
        deadline = time.monotonic() + self.discovery_timeout
        self._require_on_graph(coord, deadline)
        host = self._lookup(coord, deadline)
        handle = self.node_handle
        handle.pid, handle.source, handle.cmdline = host.pid, host.source, host.cmdline
        handle.hosted_nodes = list(host.nodes) or [self.name]
        handle.whole_process = any(n != self.name for n in handle.hosted_nodes)
        if handle.whole_process:
            log.warning("faultplane: pid %d hosts %s: %s goes to the whole process",
                        host.pid, ", ".join(handle.hosted_nodes), action)
        return host

    def _require_on_graph(self, coord: Coordinator, deadline: float) -> None:
        require_on_graph(coord, [self.name], deadline, self.discovery_timeout)

    def _lookup(self, coord: Coordinator, deadline: float) -> HostProcess:
        while True:
            host = find_node_process(coord, self.name)
            if host is not None:
                return host
            if time.monotonic() >= deadline:
                agents = "; ".join(f"pid {a.pid} {a.nodes}" for a in coord.agents()) or "none"
                raise LookupError(
                    f"node {self.name} is on the ROS graph but no live process of this host "
                    "or of a connected host agent's host hosts it (no agent reports it, no "
                    "child or command line names it; a killed node stays listed for about "
                    "20 s). Agents: " + agents)
            time.sleep(0.1)

    def emit(self, coord: Coordinator, event: Event) -> None:
        """``event`` on the run's bus and in the handle's ``events``."""
        self.node_handle.events.append(event.to_dict())
        coord.events.emit(event)
