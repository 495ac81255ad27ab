"""What the seeded faults share (drop, duplicate, reorder): the seed and the salt.

Each chooses messages with a ``SeededChoice`` in the agents; here, the seed (the user's,
or a random one reported on ``handle.seed``) and the per-block salt, chosen at entry.
"""

from __future__ import annotations

import itertools
import secrets
import threading
from typing import Any

from faultplane_agent.protocol import FaultSpec

from ..names import validate_topic_name
from .arguments import finite_number, number_or_schedule, optional_int
from .block import FaultBlock, FaultHandle

# Seeded blocks of one kind on one topic enter one at a time: a salt is chosen from the
# open ones and must be registered before the next entry chooses.
_entry_locks: dict[tuple[str, str], threading.Lock] = {}
_entry_locks_guard = threading.Lock()


def _entry_lock(kind: str, topic: str) -> threading.Lock:
    with _entry_locks_guard:
        return _entry_locks.setdefault((kind, topic), threading.Lock())


class SeededBlock(FaultBlock):
    """A fault block whose salt sets it apart from the open ones of its kind and topic."""

    def __enter__(self) -> FaultHandle:
        with _entry_lock(self.kind, self.spec.topic):
            return super().__enter__()

    def check_against(self, same_topic: list[FaultSpec]) -> None:
        # Nested blocks of a kind are independent: each open one has a salt no other open
        # one of its kind on the topic has (the lowest free one), so two blocks with one
        # seed never choose the very same messages, and the same entries and exits give
        # the same salts.
        used = {int(s.params.get("salt", 0)) for s in same_topic if s.kind == self.kind}
        self.spec.params["salt"] = next(n for n in itertools.count() if n not in used)


def seeded_params(topic: str, rate: object, seed: object) -> dict[str, Any]:
    """The checked ``rate`` and ``seed`` of a seeded fault on ``topic`` (a random seed
    if None)."""
    validate_topic_name(topic)
    return rate_and_seed(rate, seed, schedulable=True)


def rate_and_seed(rate: object, seed: object, *, schedulable: bool = False) -> dict[str, Any]:
    """The checked ``rate`` (with ``schedulable``, a number or a schedule) and ``seed`` of
    a seeded fault (a random seed if None)."""
    # NaN and inf are ValueErrors too
    value = number_or_schedule("rate", rate) if schedulable else finite_number("rate", rate)
    chosen = optional_int("seed", seed)
    if chosen is None:
        chosen = secrets.randbits(63)
    return {"rate": value, "seed": chosen, "seed_given": seed is not None}
