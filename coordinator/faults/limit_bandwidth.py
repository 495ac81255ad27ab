"""limit_bandwidth: messages pass at most at a serialized byte rate; the excess queues."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules
from faultplane_agent.rules import DEFAULT_BANDWIDTH_QUEUE
from faultplane_agent.schedules import Schedule

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .arguments import number_or_schedule, optional_int
from .block import FaultBlock


def limit_bandwidth(topic: str, bytes_per_s: float | Schedule, *,
                    queue: int = DEFAULT_BANDWIDTH_QUEUE,
                    nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                    coordinator: Coordinator | None = None) -> FaultBlock:
    """Pass each publisher's messages on ``topic`` at most at ``bytes_per_s`` (CDR size).

    A message that finds its publisher's link free goes at once; the link is then busy
    for ``size / bytes_per_s``. Messages arriving meanwhile wait, in order, in a FIFO of
    ``queue`` messages per publisher (``delayed``), beyond which they are dropped
    (``overflowed``; ``queue=0``: no waiting). At exit the queued ones go out at once
    (``drained``). At a subscriber placement each subscription is a link. ``bytes_per_s``
    may be a ``faultplane.ramp`` / ``faultplane.steps`` schedule.

    Raises ValueError (``bytes_per_s`` not within (0, 1e10], NaN, ``queue`` outside
    [0, 1024], a bad schedule or topic), TypeError, FaultLimitError (a second
    limit_bandwidth block on the topic) at entry, nothing installed.
    """
    validate_topic_name(topic)
    queue_value = optional_int("queue", queue)
    params = {"bytes_per_s": number_or_schedule("bytes_per_s", bytes_per_s),
              "queue": DEFAULT_BANDWIDTH_QUEUE if queue_value is None else queue_value}
    rules.check_params("limit_bandwidth", params)
    return FaultBlock("limit_bandwidth", topic, params, coordinator=coordinator,
                      nodes=nodes, pids=pids)
