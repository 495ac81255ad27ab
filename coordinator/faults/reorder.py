"""reorder_messages: hold a fraction of a topic's messages back behind the next ones."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from .seeded import SeededBlock, seeded_params


def reorder_messages(topic: str, rate: float, seed: int | None = None, *, hold: int = 1,
                     nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                     coordinator: Coordinator | None = None) -> SeededBlock:
    """Hold each chosen message on ``topic`` back behind the next ``hold`` messages.

    Args:
        topic: fully-qualified topic name (after remaps).
        rate: the probability that a message is chosen, 0.0 to 1.0.
        seed: as for ``drop_messages`` (a random one on ``handle.seed`` if None).
        hold: a chosen message is passed on right after the next ``hold`` messages of
            the same publisher that the fault does not hold itself; 1 to 1000.
        nodes / pids / coordinator: as for ``drop_messages``.

    Counted as ``reordered`` (messages held). At most 1024 messages are held per
    publisher: a chosen message beyond passes in place (``overflowed``). At exit, what is
    still held is passed on at once, in order (``drained``). Raises ValueError (rate out
    of [0, 1], hold out of [1, 1000], NaN, bad topic), TypeError (hold not an int),
    FaultLimitError (more than 4 reorder blocks on the topic) at entry, nothing
    installed.
    """
    params = seeded_params(topic, rate, seed)
    if isinstance(hold, bool) or not isinstance(hold, int):
        raise TypeError(f"hold must be an int, got {type(hold).__name__}")
    params["hold"] = hold
    rules.check_params("reorder", params)
    return SeededBlock("reorder", topic, params,
                       coordinator=coordinator, nodes=nodes, pids=pids)
