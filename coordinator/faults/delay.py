"""delay_messages: hold a topic's messages for a while, in order."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from faultplane_agent import rules
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.rules import DEFAULT_MAX_DRAIN_MS
from faultplane_agent.schedules import Schedule

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .arguments import finite_number, number_or_schedule
from .block import FaultBlock


def delay_params(kind: str, ms: object, jitter_ms: object,
                 max_drain_ms: object) -> dict[str, Any]:
    """A delay's checked parameters (``ms`` a number or a schedule), for ``kind``'s
    rulebook."""
    params = {"ms": number_or_schedule("ms", ms),
              "jitter_ms": finite_number("jitter_ms", jitter_ms),
              "max_drain_ms": finite_number("max_drain_ms", max_drain_ms)}
    rules.check_params(kind, params)
    return params


class DelayBlock(FaultBlock):
    def check_against(self, same_topic: list[FaultSpec]) -> None:
        drain_s = float(self.spec.params["max_drain_ms"]) / 1000.0
        ack_timeout = self.coordinator.ack_timeout
        if drain_s + 1.0 >= ack_timeout:
            raise ValueError(f"max_drain_ms={self.spec.params['max_drain_ms']:.0f} does not fit "
                             f"the exit barrier: the drain (plus 1 s) must end within the "
                             f"coordinator's ack_timeout of {ack_timeout} s")


def delay_messages(topic: str, ms: float | Schedule, jitter_ms: int = 0, *,
                   max_drain_ms: int = DEFAULT_MAX_DRAIN_MS,
                   nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                   coordinator: Coordinator | None = None) -> FaultBlock:
    """Hold every message on ``topic`` for ``ms ± jitter_ms/2`` ms, then release it.

    Per-topic FIFO order is kept even with jitter (a message is never released before
    its predecessor). At most 1024 messages are held per topic and process; the excess
    is dropped, counted (``overflowed``) and warned about once per block. Nested delays
    add. ``ms`` may be a ``faultplane.ramp`` / ``faultplane.steps`` schedule (``jitter_ms``
    then is within twice its smallest value, its largest counts towards the 60 s).

    At exit, messages still held drain paced, in order, at least twice as fast as they
    were published and fast enough to be done within ``max_drain_ms`` (0: all at once,
    which overruns KEEP_LAST queues shallower than the backlog); exit returns once they
    are out, and ``handle.counters.drained`` / ``.drain_s`` say how many and how long.

    Raises ValueError (``ms < 0``, ``jitter_ms < 0`` or over ``2 * ms`` (the hold would
    be negative), a total over 60 s, ``max_drain_ms`` outside [0, 5000] or not within
    the coordinator's ``ack_timeout`` less 1 s, bad topic), TypeError, FaultLimitError
    (more than 8 delay blocks) at entry, nothing installed.
    """
    validate_topic_name(topic)
    params = delay_params("delay", ms, jitter_ms, max_drain_ms)
    return DelayBlock("delay", topic, params, coordinator=coordinator, nodes=nodes,
                      pids=pids)
