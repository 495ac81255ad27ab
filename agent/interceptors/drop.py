"""drop: a per-message keep/drop decision, reproducible from a seed.

Each decision is a pure function of (seed, topic, salt, key): no RNG stream is shared
between threads or processes, so thread timing never changes the pattern. At a publisher
the key is the publisher's stable identity (node name and index) and its publish sequence
number; at a subscriber it is what every subscriber sees identically for one message (its
source timestamp and publication sequence number), so all subscribers agree.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..schedules import ScheduledValue
from . import CONSUMED, BaseStage, Defer, Deliver, register

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

_MASK = (1 << 64) - 1


def _mix64(x: int) -> int:
    # splitmix64 finaliser: cheap, well-distributed bits from consecutive integers.
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def _base(*parts: object) -> int:
    digest = hashlib.blake2b("\x1f".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


class DropDecider:
    """Keeps or drops messages at ``rate`` (0.0 keeps all, 1.0 drops all)."""

    def __init__(self, rate: float | ScheduledValue, seed: int, topic: str,
                 salt: int = 0) -> None:
        # A scheduled rate is read on every decision; the decision stays a pure function
        # of the key and the rate in force.
        self._schedule = rate if isinstance(rate, ScheduledValue) and rate.scheduled else None
        self.rate = rate.now() if isinstance(rate, ScheduledValue) else rate
        self._threshold = int(self.rate * (1 << 64))
        self._seed, self._topic, self._salt = seed, topic, salt
        self._bases: dict[str, int] = {}

    def _threshold_now(self) -> int:
        schedule = self._schedule
        return self._threshold if schedule is None else int(schedule.now() * (1 << 64))

    def _identity_base(self, identity: str) -> int:
        base = self._bases.get(identity)
        if base is None:
            base = self._bases[identity] = _base(self._seed, self._topic, self._salt, identity)
        return base

    def drops_published(self, identity: str, seq: int) -> bool:
        """Decision at a publisher: ``identity`` is ``/node#index``, ``seq`` counts from 1."""
        threshold = self._threshold if self._schedule is None else self._threshold_now()
        if threshold >= 1 << 64:
            return True
        return _mix64(self._identity_base(identity) ^ seq) < threshold

    def drops_received(self, source_timestamp_ns: int, publication_seq: int) -> bool:
        """Decision at a subscriber, from what every subscriber sees of the message."""
        threshold = self._threshold if self._schedule is None else self._threshold_now()
        if threshold >= 1 << 64:
            return True
        key = _mix64(self._identity_base("rx") ^ (source_timestamp_ns & _MASK))
        return _mix64(key ^ publication_seq) < threshold


class DropStage(BaseStage):
    """Drops a message if any applicable drop fault decides so (counted once, by it)."""

    kind: ClassVar[str] = "drop"
    order: ClassVar[int] = 10

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> DropDecider:
        params = spec.params
        return DropDecider(ScheduledValue(params, "rate"), int(params["seed"]), spec.topic,
                           int(params.get("salt", 0)))

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        for f in faults:
            if f.state.drops_published(entry.identity, seq):
                if chain.count(f, "seen", "dropped"):
                    return CONSUMED
            else:
                chain.count(f, "seen")
        return msg

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        for f in faults:
            if f.state.drops_received(*key):
                if chain.count(f, "seen", "dropped"):
                    return CONSUMED
            else:
                chain.count(f, "seen")
        return msg


register(DropStage())
