"""What the faults on services and actions share: the check that the name is one of the
endpoints the kind faults (a service or an action on the graph), with one clear error for
an unknown name and one for the name of another kind of endpoint.

``ServiceFaultBlock`` and ``ActionFaultBlock`` fill in what differs: which names are
known, and which other endpoints a name could be mistaken for.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import ClassVar

from ..coordinator import Coordinator
from ..graph import poll_graph
from .block import UNKNOWN_TOPIC_GRACE_S, FaultBlock

# Services every rclpy node offers: left out of the list an unknown name's error shows.
_NODE_SERVICE_SUFFIXES = ("/describe_parameters", "/get_parameter_types", "/get_parameters",
                          "/list_parameters", "/set_parameters", "/set_parameters_atomically",
                          "/get_type_description")

# The services and topics an action is made of: ``<action>/_action/<part>``.
ACTION_PARTS = "/_action/"

# What to use instead, by the kind of endpoint a name turned out to be.
FAULTS_FOR = {
    "topic": "drop_messages, delay_messages or corrupt_topic",
    "service": "drop_requests, delay_responses or corrupt_responses",
    "action": "reject_goals, abort_goals, drop_feedback or delay_results on its name",
}


def known_names(read: Callable[[], set[str]], name: str) -> set[str]:
    """The names ``read()`` gives, read again until ``name`` is among them (discovery may
    lag) or for ``UNKNOWN_TOPIC_GRACE_S``."""
    return poll_graph(read, lambda names: name in names,
                      time.monotonic() + UNKNOWN_TOPIC_GRACE_S)


def listed_names(names: set[str]) -> str:
    """The names for an error message: sorted, rclpy's per-node services left out, 20."""
    shown = sorted(n for n in names if not n.endswith(_NODE_SERVICE_SUFFIXES))
    more = f", ... ({len(shown) - 20} more)" if len(shown) > 20 else ""
    return f"{', '.join(shown[:20]) or 'none'}{more}"


def known_services(coord: Coordinator) -> set[str]:
    """The services on the graph or in an agent."""
    return set(coord.graph.services()) | {
        s["service"] for agent in coord.agents() for s in agent.services}


def known_actions(coord: Coordinator) -> set[str]:
    """The actions on the graph or in an agent."""
    return set(coord.graph.actions()) | {
        a["action"] for agent in coord.agents() for a in agent.actions}


def is_a_topic(coord: Coordinator, name: str) -> bool:
    """Whether ``name`` is a topic on the graph or in an agent."""
    return name in coord.graph.topics() or any(name in a.topics() for a in coord.agents())


class EndpointFaultBlock(FaultBlock):
    """A fault whose ``topic`` is a service's or an action's name (``ENDPOINT``)."""

    ENDPOINT: ClassVar[str]
    UNKNOWN: ClassVar[type[LookupError]]

    def known(self, coord: Coordinator) -> set[str]:
        """The names of this kind's endpoints on the graph or in an agent."""
        raise NotImplementedError

    def misnamed(self, coord: Coordinator, name: str, *, looked_up: bool) -> ValueError | None:
        """The error for a name that is not this kind's endpoint but another's (before the
        lookup: what the name alone shows; after it: what the graph shows), or None."""
        raise NotImplementedError

    def wrong_endpoint(self, name: str, other: str, *, described: str | None = None) -> ValueError:
        """The error for ``name`` being an ``other`` endpoint (``topic``, ``service``,
        ``action``; ``described``: how the name is said to be one, if not plainly)."""
        return ValueError(f"{name!r} is {described or _an(other)}, not {_an(self.ENDPOINT)}: "
                          f"{self.kind} faults {self.ENDPOINT}s (for {_an(other)} use "
                          f"{FAULTS_FOR[other]})")

    def check_target(self, coord: Coordinator) -> None:
        """LookupError (a ValueError too) if no node serves or calls the endpoint; a clear
        ValueError if the name is another kind of endpoint's."""
        name = self.spec.topic
        if (error := self.misnamed(coord, name, looked_up=False)) is not None:
            raise error
        known = known_names(lambda: self.known(coord), name)
        if name in known:
            return
        if (error := self.misnamed(coord, name, looked_up=True)) is not None:
            raise error
        if is_a_topic(coord, name):
            raise self.wrong_endpoint(name, "topic")
        raise self.UNKNOWN(f"{self.ENDPOINT} {name!r} is unknown: no node on the ROS graph or "
                           f"in an agent serves or calls it ({self.ENDPOINT}s: "
                           f"{listed_names(known)})")


def _an(noun: str) -> str:
    return f"an {noun}" if noun[0] in "aeiou" else f"a {noun}"
