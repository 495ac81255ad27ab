"""What the faults on nodes share (reject_parameters, skew_clock, jump_clock).

A fault on nodes is a ``FaultBlock`` whose targets are nodes (``target_nodes``); its
kind's rulebook entry says ``endpoint="node"``, so the fault set places it at ``node``
(there is nothing to decide) and each agent acts on the node objects it hosts. The
spec's ``topic`` is a label: the node's name (``reject_parameters``) or ``clock``.
Entry checks that every node is on the ROS graph and hosted by a process with an agent
(a node without one, a C++ node, cannot be faulted this way).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

from ..coordinator import Coordinator
from ..graph import poll_graph
from ..names import validate_node_name
from .block import FaultBlock, FaultHandle
from .node_block import DEFAULT_DISCOVERY_TIMEOUT_S, require_on_graph


def node_list(name: str, value: object) -> list[str]:
    """One fully-qualified node name or a non-empty list of them (TypeError/ValueError)."""
    if isinstance(value, str):
        return [validate_node_name(value)]
    if not isinstance(value, Iterable):
        raise TypeError(f"{name} must be a node name or a list of node names, got "
                        f"{type(value).__name__}")
    nodes = [validate_node_name(n) for n in value]
    if not nodes:
        raise ValueError(f"{name} is empty: name at least one node")
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"{name} names a node twice: {nodes}")
    return nodes


class NodeFaultBlock(FaultBlock):
    """A fault on the node objects of ``nodes``."""

    def __init__(self, kind: str, label: str, params: dict[str, Any], nodes: list[str],
                 **kwargs: Any) -> None:
        super().__init__(kind, label, params, nodes=nodes, **kwargs)
        self.handle = NodeFaultHandle(self)

    def check_target(self, coord: Coordinator) -> None:
        """LookupError (naming the visible nodes) for a node not on the ROS graph or in no
        agent's process."""
        nodes = self.spec.target_nodes
        deadline = time.monotonic() + DEFAULT_DISCOVERY_TIMEOUT_S
        require_on_graph(coord, nodes, deadline, DEFAULT_DISCOVERY_TIMEOUT_S)

        def hosted() -> set[str]:
            return {n for agent in coord.agents() for n in agent.nodes}

        found = poll_graph(hosted, lambda names: set(nodes) <= names, deadline)
        missing = [n for n in nodes if n not in found]
        if missing:
            raise LookupError(
                f"node {', '.join(missing)} is on the ROS graph but no agent hosts it (a "
                f"process without faultplane's agent, e.g. a C++ node): {self.kind} acts "
                f"inside the node's process. Nodes with an agent: "
                f"{', '.join(sorted(found)) or 'none'}")


class NodeFaultHandle(FaultHandle):
    """The handle of a fault on nodes: ``nodes`` it targets; ``placement`` is ``node``."""

    @property
    def nodes(self) -> list[str]:
        return list(self._block.spec.target_nodes)
