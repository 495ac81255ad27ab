"""duplicate_messages: deliver a fraction of a topic's messages twice, reproducibly."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from .seeded import SeededBlock, seeded_params


def duplicate_messages(topic: str, rate: float, seed: int | None = None, *,
                       nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                       coordinator: Coordinator | None = None) -> SeededBlock:
    """Deliver each chosen message on ``topic`` twice to every subscriber, graph-wide.

    Args:
        topic: fully-qualified topic name (after remaps).
        rate: the probability that a message is chosen, 0.0 to 1.0.
        seed: as for ``drop_messages``: the same seed and published sequence choose the
            same messages (a random one on ``handle.seed`` if None).
        nodes / pids / coordinator: as for ``drop_messages``.

    At a publisher the message is published twice; at a subscriber (a publisher without
    an agent) the callback gets it twice. Counted as ``duplicated`` (extra copies). A
    dropped message is not duplicated; both copies carry the same corruption and are
    reordered and delayed as two messages. Nested blocks multiply (a message chosen by
    two is delivered four times); each has its own salt. Raises ValueError (rate out of
    [0, 1], NaN, bad topic), TypeError, FaultLimitError (more than 4 duplicate blocks on
    the topic) at entry, nothing installed.
    """
    params = seeded_params(topic, rate, seed)
    rules.check_params("duplicate", params)
    return SeededBlock("duplicate", topic, params,
                       coordinator=coordinator, nodes=nodes, pids=pids)
