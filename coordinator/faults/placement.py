"""Where a topic's faults sit: at the publishers, or at the subscriptions.

If every publisher the ROS graph lists for the topic is covered by an agent (same node,
at least as many publishers on the topic), the faults sit at the publishers: one place,
every subscriber sees the same degraded stream, agent or not. Otherwise they sit at every
agent-equipped subscription and covered publishers pass through, so each message is still
faulted exactly once (drop decisions are keyed on what every subscriber sees alike).

The decision first compares counts (:func:`covered_by_count`) and asks the graph for the
topic's publishers only when they differ.

``PlacementWatch`` re-decides while faults are open (every ``PERIOD_S``, through the
fault set's ``check_placement``): a publisher without an agent that appears mid-block
moves the topic's faults to the subscriptions. The window: messages of such a publisher
published before its discovery by the coordinator's graph node plus one period pass
unfaulted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from ..control import AgentInfo

log = logging.getLogger("faultplane.placement")

PERIOD_S = 0.1
# An agent that is cut off still applies its faults until it notices (after its 1 s
# lease, later if its process is starved): its publishers count as covered this long
# after its loss, so the faults do not also move to the subscribers (faulted twice).
LOST_AGENT_GRACE_S = 3.0


def announced_publishers(topic: str, agents: Iterable[AgentInfo]) -> Counter[str]:
    """How many publishers of ``topic`` the ``agents`` announce, per node."""
    announced: Counter[str] = Counter()
    for agent in agents:
        for pub in agent.publishers:
            if pub.get("topic") == topic:
                announced[pub["node"]] += 1
    return announced


def placement_for(topic: str, graph_publishers: Iterable[Mapping[str, Any]],
                  agents: Iterable[AgentInfo]) -> str:
    """``publisher`` when every graph publisher of ``topic`` has an agent, else ``subscriber``.

    ``graph_publishers``: the ROS graph's publishers of the topic (``node`` each);
    ``agents``: those whose publishers count as covered (see :func:`covering_agents`).
    """
    return "subscriber" if uncovered_nodes(topic, graph_publishers, agents) else "publisher"


def uncovered_nodes(topic: str, graph_publishers: Iterable[Mapping[str, Any]],
                    agents: Iterable[AgentInfo]) -> set[str]:
    """The nodes with more publishers of ``topic`` in the graph than ``agents`` announce."""
    graph = Counter(p["node"] for p in graph_publishers)
    announced = announced_publishers(topic, agents)
    return {node for node, count in graph.items() if announced[node] < count}


def hosting_agents(nodes: Iterable[str], agents: Iterable[AgentInfo]) -> list[AgentInfo] | None:
    """The ``agents`` hosting ``nodes`` (each node in some agent's ``nodes``), or None if
    some node has none: a publisher of a hosted node that the agents do not announce yet
    was created a moment ago (an agent announces its publishers after its nodes)."""
    wanted = set(nodes)
    hosts = [agent for agent in agents if wanted.intersection(agent.nodes)]
    hosted = {node for agent in hosts for node in agent.nodes}
    return hosts if wanted and wanted <= hosted else None


def covered_by_count(topic: str, graph_count: int, seen: Mapping[str, int],
                     agents: Iterable[AgentInfo]) -> bool:
    """True when :func:`placement_for` is ``publisher`` without asking the graph who each
    publisher is (rclpy builds an endpoint object with its QoS for each, about 70 µs on a
    loaded machine: most of an entry at 16 agents).

    ``graph_count``: how many publishers of ``topic`` the graph counts now; ``seen``:
    how many it listed per node at its last full read. Covered when the graph counts as
    many as the agents announce and every announced one was listed (an agent's publisher
    on a host the graph does not see, or not discovered yet, is not): the graph has no
    other. Otherwise (a publisher without an agent, a count that changed) the caller
    asks the graph and keeps its answer as the new ``seen``.
    """
    announced = announced_publishers(topic, agents)
    return (graph_count == sum(announced.values())
            and all(seen.get(node, 0) >= count for node, count in announced.items()))


def service_placement_for(service: str, graph_servers: Iterable[Mapping[str, Any]],
                          agents: Iterable[AgentInfo]) -> str:
    """``server`` when every node serving ``service`` has an agent, else ``client``.

    The service analogue of :func:`placement_for`: at the servers, each request is
    faulted once whoever sends it; if a server has no agent, at every client that has.
    """
    announced = {s["node"] for agent in agents for s in agent.services
                 if s.get("service") == service and s.get("role") == "server"}
    return "server" if _all_served_by_agents(graph_servers, announced) else "client"


def action_placement_for(action: str, graph_servers: Iterable[Mapping[str, Any]],
                         agents: Iterable[AgentInfo]) -> str:
    """``action_server`` when every node serving ``action`` has an agent, else
    ``action_client`` (as :func:`service_placement_for`)."""
    announced = {a["node"] for agent in agents for a in agent.actions
                 if a.get("action") == action and a.get("role") == "server"}
    return ("action_server" if _all_served_by_agents(graph_servers, announced)
            else "action_client")


def _all_served_by_agents(graph_servers: Iterable[Mapping[str, Any]],
                          announced: set[str]) -> bool:
    # The graph's per-node reads can miss a node for a moment: an announced server
    # counts as serving, so such a miss never moves the faults to the clients.
    serving = {p["node"] for p in graph_servers} | announced
    return bool(serving) and serving <= announced


def covering_agents(connected: Iterable[AgentInfo], lost: Iterable[AgentInfo],
                    now: float | None = None) -> list[AgentInfo]:
    """The connected agents and those lost less than ``LOST_AGENT_GRACE_S`` ago."""
    now = time.monotonic() if now is None else now
    return [*connected, *(a for a in lost if now - a.lost_at < LOST_AGENT_GRACE_S)]


class PlacementWatch:
    """Calls ``check()`` every ``PERIOD_S`` until stopped (errors logged, not raised)."""

    def __init__(self, check: Callable[[], None]) -> None:
        self._check = check
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="faultplane-placement",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(PERIOD_S):
            try:
                self._check()
            except Exception:
                if not self._stop.is_set():
                    log.exception("faultplane placement check failed")
