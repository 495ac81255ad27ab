"""What the faults on actions share: the check that the action is on the graph.

An action fault is a ``FaultBlock`` whose ``topic`` is the action's name; its kind's
rulebook entry says ``endpoint="action"``, so the fault set places it at the action
servers or clients (``placement.action_placement_for``) and the agents build an action
chain (``faultplane_agent.action_chain``).
"""

from __future__ import annotations

from typing import Any

from ..coordinator import Coordinator
from .block import FaultBlock, FaultHandle
from .service_block import is_a_topic, known_names, listed_names

# The services and topics an action is made of: ``<action>/_action/<part>``.
ACTION_PARTS = "/_action/"


class ActionFaultBlock(FaultBlock):
    """A fault on an action: reject_goals, abort_goals, drop_feedback, delay_results."""

    def __init__(self, kind: str, action: str, params: dict[str, Any], **kwargs: Any) -> None:
        super().__init__(kind, action, params, **kwargs)
        self.handle = ActionFaultHandle(self)

    def check_target(self, coord: Coordinator) -> None:
        """LookupError (a ValueError too) if no node serves or calls the action; a clear
        ValueError if the name is a topic's, a service's or one of an action's parts."""
        action = self.spec.topic

        def known_actions() -> set[str]:
            return set(coord.graph.actions()) | {
                a["action"] for agent in coord.agents() for a in agent.actions}

        known = known_names(known_actions, action)
        if action in known:
            return
        if ACTION_PARTS in action:
            raise ValueError(f"{action!r} is part of an action: {self.kind} takes the action's "
                             f"name ({action.split(ACTION_PARTS)[0]!r})")
        services = set(coord.graph.services()) | {
            s["service"] for agent in coord.agents() for s in agent.services}
        if action in services:
            raise ValueError(f"{action!r} is a service, not an action: {self.kind} faults "
                             f"actions (for a service use drop_requests, delay_responses or "
                             f"corrupt_responses)")
        if is_a_topic(coord, action):
            raise ValueError(f"{action!r} is a topic, not an action: {self.kind} faults "
                             f"actions (for a topic use drop_messages, delay_messages or "
                             f"corrupt_topic)")
        raise UnknownActionError(f"action {action!r} is unknown: no node on the ROS graph or "
                                 f"in an agent serves or calls it (actions: "
                                 f"{listed_names(known)})")


class UnknownActionError(LookupError, ValueError):
    """An action fault names an action nobody serves or calls."""


class ActionFaultHandle(FaultHandle):
    """The handle of an action fault: ``action`` is its name, ``placement`` is
    ``action_server`` or ``action_client``."""

    @property
    def action(self) -> str:
        return self.topic
