"""What the faults on services share: the check that the service is on the graph.

A service fault is a ``FaultBlock`` whose ``topic`` is the service's name; its kind's
rulebook entry says ``endpoint="service"``, so the fault set places it at the servers or
the clients (``placement.service_placement_for``) and the agents build a service chain.
"""

from __future__ import annotations

from typing import Any

from ..coordinator import Coordinator
from .block import FaultHandle
from .endpoint_block import ACTION_PARTS, EndpointFaultBlock, known_services


class UnknownServiceError(LookupError, ValueError):
    """A service fault names a service nobody serves or calls."""


class ServiceFaultBlock(EndpointFaultBlock):
    """A fault on a service: drop_requests, delay_responses, corrupt_responses."""

    UNKNOWN = UnknownServiceError
    ENDPOINT = "service"

    def __init__(self, kind: str, service: str, params: dict[str, Any], **kwargs: Any) -> None:
        super().__init__(kind, service, params, **kwargs)
        self.handle = ServiceFaultHandle(self)

    def known(self, coord: Coordinator) -> set[str]:
        return known_services(coord)

    def misnamed(self, coord: Coordinator, name: str, *, looked_up: bool) -> ValueError | None:
        # An action's services are rcl's, not rclpy Services: an action's name or part.
        if ACTION_PARTS in name or (looked_up and name in coord.graph.actions()):
            return self.wrong_endpoint(name, "action", described="an action or part of one")
        return None


class ServiceFaultHandle(FaultHandle):
    """The handle of a service fault: ``service`` is its name, ``placement`` is
    ``server`` or ``client``."""

    @property
    def service(self) -> str:
        return self.topic
