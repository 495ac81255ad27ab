"""partition: the topic edges between two sets of nodes, cut (one way or both).

``partition(side_a, side_b)`` cuts every topic edge from a node of one side to a node of
the other, and leaves every other edge alone: between nodes of the same side, and to or
from nodes on neither side, on the same topics too. It is a fault on nodes (the rulebook
entry says ``endpoint="node"``) whose targets are the receiving side's nodes: it acts
where they take messages, on rmw_faultplane, which sees the publisher GID of each
message and maps it to its node from the process's own graph (so a publisher that
appears on a side during the block, a respawned node, is cut too). See
docs/topic_faults.md, "partition".
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

from faultplane_agent import rules

from ..coordinator import Coordinator
from ..errors import FaultInstallError
from ..fault_set import Installed
from .node_block import DEFAULT_DISCOVERY_TIMEOUT_S, require_on_graph
from .node_fault_block import NodeFaultBlock, NodeFaultHandle, node_list

# The label of every partition (not a ROS name: it never collides with a topic's).
PARTITION_LABEL = "partition"


def partition(side_a: str | Iterable[str], side_b: str | Iterable[str], *,
              direction: str = "both",
              coordinator: Coordinator | None = None) -> PartitionBlock:
    """For the block, no message on any topic goes from a node of ``side_a`` to a node of
    ``side_b`` (``direction="a_to_b"``), the other way (``"b_to_a"``), or either way
    (``"both"``, the default).

    Every other edge is left alone: between nodes of one side, and to or from nodes on
    neither side, on the same topics too. A message is cut where a receiving node takes
    it, by the publisher that sent it, so the receiving side's processes must run on
    rmw_faultplane (``spawn(..., native=True)``: C, C++ or Python nodes); the sending
    side's may be anything on the graph. A publisher that appears on a side while the
    block is open (a respawned node) is cut too. Service calls are not cut. Counters:
    ``cut`` (messages cut), ``seen`` (messages the receiving nodes took while it was
    open); ``handle.edges()`` lists the topic edges it cuts on the graph now.

    Args:
        side_a, side_b: a fully-qualified node name or an iterable of them; no node on
            both sides.
        direction: ``"both"``, ``"a_to_b"`` or ``"b_to_a"``.
        coordinator: the run (default: the current coordinator).

    Raises TypeError, ValueError before anything is sent; at entry, LookupError for a node
    not on the ROS graph (or a receiving node in no agent's process), FaultInstallError
    (rolled back: nothing stays installed) for a receiving node in a process on the
    Python agent, whose takes cannot tell one publisher from another.
    """
    a_nodes = node_list("side_a", side_a)
    b_nodes = node_list("side_b", side_b)
    if not isinstance(direction, str):
        raise TypeError(f"direction must be a str, got {type(direction).__name__}")
    params: dict[str, Any] = {"side_a": a_nodes, "side_b": b_nodes, "direction": direction}
    rules.check_params("partition", params)
    return PartitionBlock(params, coordinator=coordinator)


class PartitionBlock(NodeFaultBlock):
    """A partition as a ``with`` block; its targets are the nodes it cuts into."""

    def __init__(self, params: dict[str, Any], *, coordinator: Coordinator | None) -> None:
        super().__init__("partition", PARTITION_LABEL, params,
                         rules.partition_receivers(params), coordinator=coordinator,
                         pids=None)
        self.handle = PartitionHandle(self)

    def check_target(self, coord: Coordinator) -> None:
        """Every node of both sides on the graph; the receiving ones in an agent's process."""
        senders = [n for n in (*self.spec.params["side_a"], *self.spec.params["side_b"])
                   if n not in self.spec.target_nodes]
        if senders:
            require_on_graph(coord, senders, time.monotonic() + DEFAULT_DISCOVERY_TIMEOUT_S,
                             DEFAULT_DISCOVERY_TIMEOUT_S)
        super().check_target(coord)

    def check_installed(self, coord: Coordinator, installed: Installed) -> None:
        """FaultInstallError for receiving nodes with subscriptions in a process on the
        Python agent: it acknowledges them (``nodes``) but cannot cut at them (a process
        on rmw_faultplane acknowledges ``cut_nodes``). A node there that only publishes
        needs no cut."""
        infos = {a.agent_id: a for a in coord.agents()}
        receivers = set(self.spec.target_nodes)
        refused = []
        for agent_id, ack in sorted(installed.result.acks.items()):
            info = infos.get(agent_id)
            if int(ack.get("nodes", 0)) == 0 or info is None:
                continue
            subscribing = sorted({s["node"] for s in info.subscriptions} & receivers)
            if subscribing:
                refused.append(f"{', '.join(subscribing)} (pid {info.pid})")
        if refused:
            raise FaultInstallError(
                f"partition cannot cut the edges into {'; '.join(refused)}: that process "
                f"runs the Python agent, whose takes do not see which publisher sent a "
                f"message. Run it on rmw_faultplane: coord.spawn(argv, native=True), "
                f"NodeProcess(..., native=True) or faultplane run --native")


class PartitionHandle(NodeFaultHandle):
    """What ``with partition(...) as cut:`` binds: the sides, the direction, ``cut``
    (messages cut so far, as last read), ``edges()``."""

    @property
    def side_a(self) -> list[str]:
        return list(self._block.spec.params["side_a"])

    @property
    def side_b(self) -> list[str]:
        return list(self._block.spec.params["side_b"])

    @property
    def direction(self) -> str:
        return str(self._block.spec.params["direction"])

    @property
    def cut(self) -> int:
        """Messages cut, as the last ``read_counters()`` (or the exit) returned."""
        return self.counters.cut

    def pairs(self) -> list[tuple[str, str]]:
        """(sending node, receiving node) of every pair the partition cuts, in order."""
        a_nodes, b_nodes = self.side_a, self.side_b
        pairs = []
        if self.direction in ("both", "a_to_b"):
            pairs += [(a, b) for a in a_nodes for b in b_nodes]
        if self.direction in ("both", "b_to_a"):
            pairs += [(b, a) for b in b_nodes for a in a_nodes]
        return pairs

    def edges(self) -> list[tuple[str, str, str]]:
        """(topic, publishing node, subscribing node) of every topic edge the partition
        cuts among those on the ROS graph now."""
        graph = self._block.coordinator.graph
        found = set()
        pairs = self.pairs()
        for topic in graph.topics():
            publishers = {p["node"] for p in graph.publishers(topic)}
            subscribers = {s["node"] for s in graph.subscriptions(topic)}
            found |= {(topic, sender, receiver) for sender, receiver in pairs
                      if sender in publishers and receiver in subscribers}
        return sorted(found)
