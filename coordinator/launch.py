"""Declaring a launch graph: the processes a test needs and the nodes they host."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .coordinator import Coordinator
    from .launcher import ChildProcess


@dataclass(frozen=True)
class NodeProcess:
    """One process of a launch graph.

    ``nodes`` are the fully-qualified names it hosts: launching waits for them on Zenoh
    (through the process's agent) and on the ROS graph; with ``agent=False`` on the ROS
    graph only. ``native=True`` runs it on rmw_faultplane (any executable on rcl, see
    ``Coordinator.env``): its agent is the relay's.
    """

    argv: Sequence[str]
    name: str | None = None
    nodes: Sequence[str] = field(default_factory=tuple)
    respawn: bool = False
    respawn_delay: float = 1.0
    agent: bool = True
    native: bool = False


def launch(coordinator: Coordinator, processes: Sequence[NodeProcess],
           timeout: float = 30.0) -> list[ChildProcess]:
    """Spawn every process, then wait until all their nodes are up."""
    for spec in processes:
        if not isinstance(spec, NodeProcess):
            raise TypeError(f"expected NodeProcess, got {type(spec).__name__}")
    children = [coordinator.spawn(list(p.argv), name=p.name, respawn=p.respawn,
                                  respawn_delay=p.respawn_delay, agent=p.agent,
                                  native=p.native)
                for p in processes]
    with_agent = [n for p in processes if p.agent for n in p.nodes]
    without_agent = [n for p in processes if not p.agent for n in p.nodes]
    coordinator.wait_for(with_agent, timeout=timeout)
    if without_agent:
        coordinator.wait_for_graph(without_agent, timeout=timeout)
    return children
