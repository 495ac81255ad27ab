"""limit_rate: at most ``hz`` messages per second per publisher pass; the rest drop."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules
from faultplane_agent.schedules import Schedule

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .arguments import number_or_schedule
from .block import FaultBlock


def limit_rate(topic: str, hz: float | Schedule, *, nodes: Iterable[str] | None = None,
               pids: Iterable[int] | None = None,
               coordinator: Coordinator | None = None) -> FaultBlock:
    """Let at most ``hz`` messages per second of each publisher on ``topic`` through.

    Evenly: a token bucket of one token per publisher (passed messages at least
    ``1 / (2 hz)`` apart, ``hz`` on average); the others are dropped and counted
    (``handle.counters.dropped``; ``seen`` counts every message the limit looked at).
    At a subscriber placement (a publisher without an agent) each subscription has its
    own bucket for all the topic's publishers together. ``hz`` may be a
    ``faultplane.ramp`` / ``faultplane.steps`` schedule (``handle.in_force["hz"]``).
    Nested limits apply in series.

    Raises ValueError (``hz`` not within (0, 100000], NaN, a bad schedule or topic),
    TypeError, FaultLimitError (more than 4 limit_rate blocks on the topic) at entry,
    nothing installed.
    """
    validate_topic_name(topic)
    params = {"hz": number_or_schedule("hz", hz)}
    rules.check_params("limit_rate", params)
    return FaultBlock("limit_rate", topic, params, coordinator=coordinator, nodes=nodes,
                      pids=pids)
