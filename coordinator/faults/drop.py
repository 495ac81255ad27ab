"""drop_messages: drop a fraction of a topic's messages, reproducibly."""

from __future__ import annotations

import itertools
import secrets
import threading
from collections.abc import Iterable

from faultplane_agent import rules
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.schedules import Schedule

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .arguments import number_or_schedule, optional_int, targets
from .block import FaultBlock, FaultHandle

# Drop blocks of one topic enter one at a time: a salt is chosen from the open drops
# and must be registered before the next entry chooses.
_entry_locks: dict[str, threading.Lock] = {}
_entry_locks_guard = threading.Lock()


def _entry_lock(topic: str) -> threading.Lock:
    with _entry_locks_guard:
        return _entry_locks.setdefault(topic, threading.Lock())


class DropBlock(FaultBlock):
    def __enter__(self) -> FaultHandle:
        with _entry_lock(self.spec.topic):
            return super().__enter__()

    def check_against(self, same_topic: list[FaultSpec]) -> None:
        # Nested drops compose multiplicatively: each open drop has a salt no other open
        # drop on the topic has (the lowest free one), so two blocks with one seed never
        # drop the very same messages, and the same entries and exits give the same salts.
        used = {int(s.params.get("salt", 0)) for s in same_topic if s.kind == "drop"}
        self.spec.params["salt"] = next(n for n in itertools.count() if n not in used)


def drop_messages(topic: str, rate: float | Schedule, seed: int | None = None, *,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> FaultBlock:
    """Drop messages on ``topic`` with probability ``rate``, per message, graph-wide.

    Args:
        topic: fully-qualified topic name (after remaps), e.g. ``/scan``.
        rate: 0.0 (drop nothing) to 1.0 (drop everything), or a ``faultplane.ramp`` /
            ``faultplane.steps`` schedule of such rates (see docs/topic_faults.md).
        seed: makes the pattern reproducible: the same seed and the same published
            sequence drop the same messages on a rerun, whatever the thread timing (with
            nested drops: the same blocks entered and exited in the same order). If
            None, a random seed is chosen; it is on ``handle.seed`` for the rerun.
        nodes / pids: narrow the fault to endpoints of these nodes or processes.
        coordinator: the run (default: the current coordinator).

    Nested blocks on one topic compose multiplicatively (``handle.params["salt"]``: the
    lowest salt no other open drop on the topic has). Raises ValueError (rate out of
    [0, 1] or NaN, bad topic), TypeError (wrong types), FaultLimitError (more than 8
    drop blocks on the topic) at entry, with nothing installed.
    """
    validate_topic_name(topic)
    value = number_or_schedule("rate", rate)  # NaN and inf are ValueErrors too
    chosen = optional_int("seed", seed)
    if chosen is None:
        chosen = secrets.randbits(63)
    params = {"rate": value, "seed": chosen, "seed_given": seed is not None}
    rules.check_params("drop", params)
    node_list, pid_list = targets(nodes, pids)
    return DropBlock("drop", topic, params,
                     coordinator=coordinator, nodes=node_list, pids=pid_list)
