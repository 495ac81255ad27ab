"""What the faults on actions share: the check that the action is on the graph.

An action fault is a ``FaultBlock`` whose ``topic`` is the action's name; its kind's
rulebook entry says ``endpoint="action"``, so the fault set places it at the action
servers or clients (``placement.action_placement_for``) and the agents build an action
chain (``faultplane_agent.action_chain``).
"""

from __future__ import annotations

from typing import Any

from ..coordinator import Coordinator
from .block import FaultHandle
from .endpoint_block import ACTION_PARTS, EndpointFaultBlock, known_actions, known_services


class UnknownActionError(LookupError, ValueError):
    """An action fault names an action nobody serves or calls."""


class ActionFaultBlock(EndpointFaultBlock):
    """A fault on an action: reject_goals, abort_goals, drop_feedback, delay_results."""

    UNKNOWN = UnknownActionError
    ENDPOINT = "action"

    def __init__(self, kind: str, action: str, params: dict[str, Any], **kwargs: Any) -> None:
        super().__init__(kind, action, params, **kwargs)
        self.handle = ActionFaultHandle(self)

    def known(self, coord: Coordinator) -> set[str]:
        return known_actions(coord)

    def misnamed(self, coord: Coordinator, name: str, *, looked_up: bool) -> ValueError | None:
        if ACTION_PARTS in name:
            return ValueError(f"{name!r} is part of an action: {self.kind} takes the action's "
                              f"name ({name.split(ACTION_PARTS)[0]!r})")
        if looked_up and name in known_services(coord):
            return self.wrong_endpoint(name, "service")
        return None


class ActionFaultHandle(FaultHandle):
    """The handle of an action fault: ``action`` is its name, ``placement`` is
    ``action_server`` or ``action_client``."""

    @property
    def action(self) -> str:
        return self.topic
