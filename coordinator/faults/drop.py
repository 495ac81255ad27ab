"""drop_messages: drop a fraction of a topic's messages, reproducibly."""

from __future__ import annotations

import secrets
from collections.abc import Iterable

from faultplane_agent.protocol import FaultSpec

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .arguments import finite_number, optional_int, targets
from .block import FaultBlock


class DropBlock(FaultBlock):
    def check_against(self, same_topic: list[FaultSpec]) -> None:
        # Nested drops compose multiplicatively: each gets its own salt, so two blocks
        # with one seed do not drop the very same messages.
        self.spec.params["salt"] = sum(1 for s in same_topic if s.kind == "drop")


def drop_messages(topic: str, rate: float, seed: int | None = None, *,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> FaultBlock:
    """Drop messages on ``topic`` with probability ``rate``, per message, graph-wide.

    Args:
        topic: fully-qualified topic name (after remaps), e.g. ``/scan``.
        rate: 0.0 (drop nothing) to 1.0 (drop everything).
        seed: makes the pattern reproducible: the same seed and the same published
            sequence drop the same messages on a rerun, whatever the thread timing. If
            None, a random seed is chosen; it is on ``handle.seed`` for the rerun.
        nodes / pids: narrow the fault to endpoints of these nodes or processes.
        coordinator: the run (default: the current coordinator).

    Nested blocks on one topic compose multiplicatively. Raises ValueError (rate out of
    [0, 1] or NaN, bad topic), TypeError (wrong types), FaultLimitError (more than 8
    drop blocks on the topic) at entry, with nothing installed.
    """
    validate_topic_name(topic)
    value = finite_number("rate", rate)  # NaN and inf are ValueErrors too
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"rate must be within [0.0, 1.0], got {rate!r}")
    chosen = optional_int("seed", seed)
    if chosen is None:
        chosen = secrets.randbits(63)
    node_list, pid_list = targets(nodes, pids)
    return DropBlock("drop", topic, {"rate": value, "seed": chosen,
                                     "seed_given": seed is not None},
                     coordinator=coordinator, nodes=node_list, pids=pid_list)
