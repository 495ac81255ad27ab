"""limit_rate: at most ``hz`` messages per second pass, evenly; the rest are dropped.

One bucket per publisher (at a subscription: per subscription), a token bucket that
holds one token: a message passes if it finds one and takes it. So that the long-run
rate is ``hz`` whatever the publisher's own period (a bucket strictly capped at one
token loses the fraction earned between two publishes: 100 Hz limited to 30 Hz would
give 25 Hz), a pass keeps up to half a token of lateness: passed messages are at least
``1 / (2 hz)`` apart, and at ``hz`` exactly on average while the publisher is at least
twice as fast. ``hz`` may be a schedule (read on every message).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..atomic import STRAIGHT_LINE_ATOMIC
from ..schedules import ScheduledValue
from . import CONSUMED, BaseStage, Defer, Deliver, FastForm, fast_forms_of, register

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

# The lateness a pass forgives, in periods (see the module docstring).
FORGIVEN_PERIODS = 0.5


class RateBucket:
    """When each stream may pass its next message (monotonic seconds)."""

    def __init__(self, hz: ScheduledValue) -> None:
        self.hz = hz
        # A constant rate's period, computed once (None: read the schedule each time).
        self._period = None if hz.scheduled else 1.0 / hz.now()
        self._due: dict[Hashable, float] = {}
        lock = threading.Lock()
        # Bound acquire/release rather than ``with``: a third of the cost per message.
        self._acquire, self._release = lock.acquire, lock.release

    def fast_form(self, stream: Hashable) -> tuple[Any, ...] | None:
        """(due times, ``stream``, period, forgiven lateness): ``admits`` for ``stream`` in
        C, on these due times; None for a schedule (read per message in Python)."""
        if self._period is None:
            return None
        return (self._due, stream, self._period, FORGIVEN_PERIODS * self._period)

    def admits(self, stream: Hashable, now: float) -> bool:
        """Whether ``stream``'s message at ``now`` passes (it then takes the token)."""
        period = self._period or 1.0 / self.hz.now()
        dues = self._due
        if STRAIGHT_LINE_ATOMIC and stream in dues:
            # From the read of the due time to its write no call and no backward jump:
            # no other thread in between (``faultplane_agent.atomic``), so no lock.
            due = dues[stream]
            if now < due:
                return False
            forgiven = now - FORGIVEN_PERIODS * period
            dues[stream] = (due if due > forgiven else forgiven) + period
            return True
        self._acquire()
        try:
            found = dues.get(stream)
            if found is None:
                dues[stream] = now + period
                return True
            if now < found:
                return False
            forgiven = now - FORGIVEN_PERIODS * period
            dues[stream] = (found if found > forgiven else forgiven) + period
            return True
        finally:
            self._release()


class LimitRateStage(BaseStage):
    """Drops what an applicable limit does not admit (counted by that limit)."""

    kind: ClassVar[str] = "limit_rate"
    order: ClassVar[int] = 15

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> RateBucket:
        return RateBucket(ScheduledValue(spec.params, "hz"))

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        now = time.monotonic()
        for f in faults:
            if f.state.admits(entry.identity, now):
                chain.count(f, "seen")
            elif chain.count(f, "seen", "dropped"):
                return CONSUMED
        return msg

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        return fast_forms_of(self.kind, faults, entry.identity)

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        # ``defer`` is the subscription's own (one per wrapped subscription): its stream.
        now = time.monotonic()
        for f in faults:
            if f.state.admits(defer, now):
                chain.count(f, "seen")
            elif chain.count(f, "seen", "dropped"):
                return CONSUMED
        return msg


register(LimitRateStage())
