"""Where a service's or an action's faults sit: a pure function of the servers and agents."""

from __future__ import annotations

from faultplane.control import AgentInfo
from faultplane.faults.placement import action_placement_for, service_placement_for

SERVICE = "/map_server/load"


def server_agent(agent_id: str, *nodes: str, role: str = "server") -> AgentInfo:
    return AgentInfo(agent_id, pid=int(agent_id.split("-")[0]), nodes=list(nodes),
                     services=[{"node": n, "service": SERVICE, "role": role} for n in nodes],
                     has_state=True)


def test_at_the_servers_when_every_server_has_an_agent() -> None:
    graph = [{"node": "/map_server"}]
    assert service_placement_for(SERVICE, graph, [server_agent("1-a", "/map_server")]) == \
        "server"


def test_at_the_clients_when_a_server_has_no_agent() -> None:
    graph = [{"node": "/map_server"}, {"node": "/cpp_server"}]
    assert service_placement_for(SERVICE, graph, [server_agent("1-a", "/map_server")]) == \
        "client"
    # A client's announcement is not a server's.
    assert service_placement_for(SERVICE, [{"node": "/map_server"}],
                                 [server_agent("1-a", "/map_server", role="client")]) == "client"
    assert service_placement_for(SERVICE, [], []) == "client"


def test_a_server_the_graph_misses_for_a_moment_keeps_the_faults_at_the_servers() -> None:
    # The graph's per-node reads can skip a node: an announced server still counts
    # (before: the faults moved to the clients and back, and the counters restarted).
    assert service_placement_for(SERVICE, [], [server_agent("1-a", "/map_server")]) == "server"


def action_agent(agent_id: str, *nodes: str, role: str = "server") -> AgentInfo:
    return AgentInfo(agent_id, pid=int(agent_id.split("-")[0]), nodes=list(nodes),
                     actions=[{"node": n, "action": "/dock", "role": role} for n in nodes],
                     has_state=True)


def test_an_action_sits_at_its_servers_or_its_clients_as_a_service() -> None:
    graph = [{"node": "/dock_server"}]
    assert action_placement_for("/dock", graph, [action_agent("1-a", "/dock_server")]) == \
        "action_server"
    assert action_placement_for("/dock", [*graph, {"node": "/cpp_dock"}],
                                [action_agent("1-a", "/dock_server")]) == "action_client"
    assert action_placement_for("/dock", graph, [
        action_agent("1-a", "/dock_server", role="client")]) == "action_client"
    # A service of the name is not the action's server.
    assert action_placement_for("/dock", graph, [server_agent("1-a", "/dock_server")]) == \
        "action_client"
    assert action_placement_for("/dock", [], [action_agent("1-a", "/dock_server")]) == \
        "action_server"
