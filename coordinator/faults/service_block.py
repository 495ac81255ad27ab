"""What the faults on services share: the check that the service is on the graph.

A service fault is a ``FaultBlock`` whose ``topic`` is the service's name; its kind's
rulebook entry says ``endpoint="service"``, so the fault set places it at the servers or
the clients (``placement.service_placement_for``) and the agents build a service chain.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from ..coordinator import Coordinator
from ..graph import poll_graph
from .block import UNKNOWN_TOPIC_GRACE_S, FaultBlock, FaultHandle

# Services every rclpy node offers: left out of the list an unknown service's error shows.
_NODE_SERVICE_SUFFIXES = ("/describe_parameters", "/get_parameter_types", "/get_parameters",
                          "/list_parameters", "/set_parameters", "/set_parameters_atomically",
                          "/get_type_description")


def known_names(read: Callable[[], set[str]], name: str) -> set[str]:
    """The names ``read()`` gives, read again until ``name`` is among them (discovery may
    lag) or for ``UNKNOWN_TOPIC_GRACE_S``."""
    return poll_graph(read, lambda names: name in names,
                      time.monotonic() + UNKNOWN_TOPIC_GRACE_S)


def is_a_topic(coord: Coordinator, name: str) -> bool:
    """Whether ``name`` is a topic on the graph or in an agent."""
    return name in coord.graph.topics() or any(name in a.topics() for a in coord.agents())


def listed_names(names: set[str]) -> str:
    """The names for an error message: sorted, rclpy's per-node services left out, 20."""
    shown = sorted(n for n in names if not n.endswith(_NODE_SERVICE_SUFFIXES))
    more = f", ... ({len(shown) - 20} more)" if len(shown) > 20 else ""
    return f"{', '.join(shown[:20]) or 'none'}{more}"


class ServiceFaultBlock(FaultBlock):
    """A fault on a service: drop_requests, delay_responses, corrupt_responses."""

    def __init__(self, kind: str, service: str, params: dict[str, Any], **kwargs: Any) -> None:
        super().__init__(kind, service, params, **kwargs)
        self.handle = ServiceFaultHandle(self)

    def check_target(self, coord: Coordinator) -> None:
        """LookupError (a ValueError too) if no node serves or calls the service; a clear
        ValueError if the name is a topic's, an action's or one of an action's services."""
        service = self.spec.topic
        if "/_action/" in service:  # an action's services are rcl's, not rclpy Services
            raise self._an_action(service)

        def known_services() -> set[str]:
            return set(coord.graph.services()) | {
                s["service"] for a in coord.agents() for s in a.services}

        known = known_names(known_services, service)
        if service in known:
            return
        if service in coord.graph.actions():
            raise self._an_action(service)
        if is_a_topic(coord, service):
            raise ValueError(f"{service!r} is a topic, not a service: {self.kind} faults "
                             f"services (for a topic use drop_messages, delay_messages or "
                             f"corrupt_topic)")
        raise UnknownServiceError(f"service {service!r} is unknown: no node on the ROS graph or "
                                  f"in an agent serves or calls it (services: "
                                  f"{listed_names(known)})")


    def _an_action(self, service: str) -> ValueError:
        return ValueError(f"{service!r} is an action or part of one, not a service: "
                          f"{self.kind} faults services (for an action use reject_goals, "
                          f"abort_goals, drop_feedback or delay_results on its name)")


class UnknownServiceError(LookupError, ValueError):
    """A service fault names a service nobody serves or calls."""


class ServiceFaultHandle(FaultHandle):
    """The handle of a service fault: ``service`` is its name, ``placement`` is
    ``server`` or ``client``."""

    @property
    def service(self) -> str:
        return self.topic
