"""The agent's rclpy observer methods for actions (``patches.Observer``'s ``action_*``).

Each routes an action endpoint's traffic to the action's chain while one is attached
(``action_chain.ActionChain``), and returns None otherwise: rclpy's own code runs.
"""

from __future__ import annotations

from typing import Any

from . import rclpy_actions
from .action_chain import ActionChain
from .fault_table import FaultTable
from .registry import ActionEntry, Registry


def resolve_action_name(node: Any, name: str) -> str:
    """The action's fully-qualified name after the node's namespace and remaps, as the
    graph lists it (``Node.resolve_topic_name``: rcl resolves action names as topics)."""
    try:
        return str(node.resolve_topic_name(name))
    except Exception:  # a name rcl refuses was refused by ActionServer() already
        return name


class ActionRouting:
    """The ``action_*`` methods of the agent (mixed into ``runtime.Agent``)."""

    registry: Registry
    faults: FaultTable

    def action_created(self, node: Any, endpoint: Any, name: str, action_type: Any,
                       role: str) -> None:
        resolved = resolve_action_name(node, name)
        if self.registry.add_action(node, endpoint, resolved, action_type, role) is not None:
            self.faults.endpoint_added()

    def action_destroyed(self, endpoint: Any) -> None:
        self.registry.remove_action(endpoint)

    def _action_chain(self, endpoint: Any) -> tuple[ActionEntry, ActionChain] | None:
        entry = self.registry.action_entry(endpoint)
        chain = entry.interceptor if entry is not None else None
        return (entry, chain) if entry is not None and isinstance(chain, ActionChain) else None

    def action_goal_request(self, server: Any, taken: Any, original: Any) -> Any:
        found = self._action_chain(server)
        if not found:
            return None
        entry, chain = found
        return chain.goal_request(entry, server, taken, original,
                                  self.registry.node_object(entry.node))

    def action_result_response(self, server: Any, header: Any, future: Any,
                               original: Any) -> Any:
        found = self._action_chain(server)
        if not found:
            return None
        found[1].result_response(found[0], header, future, original)
        return True

    def action_feedback(self, goal_handle: Any, feedback: Any) -> Any:
        found = self._action_chain(rclpy_actions.server_of(goal_handle))
        return True if found and found[1].feedback(found[0], goal_handle, feedback) else None

    def action_send_goal(self, client: Any, goal: Any, kwargs: dict[str, Any],
                         original: Any) -> Any:
        entry = self.registry.action_entry(client)
        if entry is None:
            return None
        seq = entry.next_seq()  # every goal, faulted or not: the server numbers them so
        chain = entry.interceptor
        if not isinstance(chain, ActionChain):
            return None
        return chain.send_goal(entry, seq, client, goal, kwargs, original)

    def action_client_execute(self, client: Any, taken: Any, original: Any) -> Any:
        found = self._action_chain(client)
        if not found:
            return None
        entry, chain = found
        return chain.client_execute(entry, client, taken, original,
                                    self.registry.node_object(entry.node))
