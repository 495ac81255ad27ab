"""drop_messages: drop a fraction of a topic's messages, reproducibly, alone or in bursts."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules
from faultplane_agent.schedules import Schedule

from ..coordinator import Coordinator
from .arguments import finite_number
from .seeded import SeededBlock, seeded_params


def drop_messages(topic: str, rate: float | Schedule, seed: int | None = None, *,
                  burst: float = 1.0,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> SeededBlock:
    """Drop messages on ``topic`` with probability ``rate``, per message, graph-wide.

    Args:
        topic: fully-qualified topic name (after remaps), e.g. ``/scan``.
        rate: 0.0 (drop nothing) to 1.0 (drop everything): the long-run fraction dropped;
            or a ``faultplane.ramp`` / ``faultplane.steps`` schedule of such rates (see
            docs/topic_faults.md; independent loss only, ``burst`` stays 1.0).
        seed: makes the pattern reproducible: the same seed and the same published
            sequence drop the same messages on a rerun, whatever the thread timing (with
            nested drops: the same blocks entered and exited in the same order). If
            None, a random seed is chosen; it is on ``handle.seed`` for the rerun.
        burst: 1.0 (default): each message is dropped independently. Above it, losses
            come in bursts (the Gilbert model): ``burst`` is the burst ratio, how much
            longer runs of consecutive drops are than independent loss at the same rate
            would give; the mean run is ``burst / (1 - rate)`` messages. Within
            [1.0, 1000].
        nodes / pids: narrow the fault to endpoints of these nodes or processes.
        coordinator: the run (default: the current coordinator).

    Nested blocks on one topic compose multiplicatively (``handle.params["salt"]``: the
    lowest salt no other open drop on the topic has). Raises ValueError (rate out of
    [0, 1], burst out of [1, 1000], NaN, bad topic), TypeError (wrong types),
    FaultLimitError (more than 8 drop blocks on the topic) at entry, with nothing
    installed.
    """
    params = seeded_params(topic, rate, seed)
    burst_value = finite_number("burst", burst)
    if burst_value != 1.0:  # independent loss has the parameters it always had
        params["burst"] = burst_value
    rules.check_params("drop", params)
    return SeededBlock("drop", topic, params,
                       coordinator=coordinator, nodes=nodes, pids=pids)
