"""limit_bandwidth: messages pass at most at ``bytes_per_s`` of serialized (CDR) size.

The size is computed from the message's fields (``faultplane_agent.cdr_size``: one
generated function per type), not by serializing it, which would cost about as much as
the publish (and serializing to publish the bytes costs more than the publish: 2.5 µs to
serialize a small String, 1.4 µs to publish the bytes, against 2.7 µs for the publish).

Each publisher (at a subscription: each subscription) is a link that is busy for
``size / bytes_per_s`` after a message starts through it. A message that finds the
link free passes at once; one that finds it busy waits, in order, in the stream's FIFO
of at most ``queue`` messages, beyond which it is dropped (``overflowed``). The FIFO is
a ``DelayLine`` on the process's one delay scheduler, as a delay's: a held message is
released at the instant its link frees, through the stages after this one (a delay
then holds it: a link's serialization comes before its propagation delay). At the
block's exit what is still queued goes out at once (``drained``). ``bytes_per_s`` may
be a schedule, read when a message takes the link.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from ..cdr_size import cdr_size, flat_layout
from ..fast_plan import RESERVE_LINK
from ..rules import DEFAULT_BANDWIDTH_QUEUE
from ..schedules import ScheduledValue
from . import CONSUMED, BaseStage, Defer, Deliver, FastForm, register
from .corrupt import copy_message
from .delay import DelayLine, release_safely

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain


@dataclass(eq=False)
class Link:
    """One stream's link: when it frees (monotonic s) and the messages waiting for it."""

    line: DelayLine
    free_at: float = 0.0


class BandwidthLimit:
    """The links of one limit_bandwidth fault, by stream."""

    def __init__(self, topic: str, bytes_per_s: ScheduledValue, queue: int) -> None:
        self.topic = topic
        self.bytes_per_s = bytes_per_s
        self.queue = queue
        # A constant rate, read once (None: the schedule is read per message).
        self._rate = None if bytes_per_s.scheduled else bytes_per_s.now()
        self.links: dict[Hashable, Link] = {}
        self.lock = threading.Lock()
        # Bound acquire/release rather than ``with``: a third of the cost per message.
        self._acquire, self._release = self.lock.acquire, self.lock.release

    @property
    def rate(self) -> float | None:
        """The constant ``bytes_per_s`` (None: a schedule)."""
        return self._rate

    def link(self, stream: Hashable) -> Link:
        """``stream``'s link (made on first use)."""
        link = self.links.get(stream)
        if link is None:
            with self.lock:
                link = self._link_locked(stream)
        return link

    def _link_locked(self, stream: Hashable) -> Link:
        link = self.links.get(stream)
        if link is None:
            link = self.links[stream] = Link(DelayLine(self.topic))
        return link

    def reserve(self, stream: Hashable, size: int, now: float) -> tuple[Link, float] | None:
        """Take ``stream``'s link for ``size`` bytes: the link and how long the message
        waits (0: it goes now); None if it would wait and the FIFO is full.

        Where the C plan is built, the link's free time is reserved by its C twin
        (``fast_plan.RESERVE_LINK``, as the C plan reserves it: one step with no Python
        code in it, so no lock), else under the lock here."""
        if RESERVE_LINK is not None:
            link = self.link(stream)
            busy_s = size / (self._rate or self.bytes_per_s.now())
            wait = RESERVE_LINK(link, link.line.in_flight(), busy_s, now, self.queue)
            return None if wait < 0 else (link, wait)
        self._acquire()
        try:
            link = self._link_locked(stream)
            busy_s = size / (self._rate or self.bytes_per_s.now())
            free_at = link.free_at
            waiting = link.line.in_flight()
            if free_at <= now and not waiting:
                link.free_at = now + busy_s
                return link, 0.0
            if waiting >= self.queue:
                return None
            start = free_at if free_at > now else now
            link.free_at = start + busy_s
            # Behind a message due but not released yet: the line keeps the order.
            return link, (start - now) or 1e-9
        finally:
            self._release()

    def flush(self) -> int:
        """Release every queued message now (the block's exit); how many."""
        with self.lock:
            lines = [link.line for link in self.links.values()]
        return sum(line.flush() for line in lines)


def serialized_size(msg: Any) -> int:
    """The CDR size of ``msg`` (a raw message's length)."""
    return len(msg) if isinstance(msg, bytes) else cdr_size(msg)


class LimitBandwidthStage(BaseStage):
    """Passes, queues (on the stream's line) or drops a message by the link's load."""

    kind: ClassVar[str] = "limit_bandwidth"
    order: ClassVar[int] = 25
    holds: ClassVar[bool] = True

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> BandwidthLimit:
        params = spec.params
        return BandwidthLimit(spec.topic, ScheduledValue(params, "bytes_per_s"),
                              int(params.get("queue", DEFAULT_BANDWIDTH_QUEUE)))

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        limit: BandwidthLimit = fault.state
        released = limit.flush()
        fault.counters["drained"] = released
        return released

    @staticmethod
    def _take_link(chain: TopicChain, fault: InstalledFault, stream: Hashable,
                   size: int) -> tuple[Link, float] | None:
        """The link and wait of one message (0: it goes now, counted as seen); None
        (counted) when it overflowed."""
        limit: BandwidthLimit = fault.state
        reserved = limit.reserve(stream, size, time.monotonic())
        if reserved is None:
            chain.count(fault, "seen", "overflowed")
        elif not reserved[1]:
            chain.count(fault, "seen")
        return reserved

    @staticmethod
    def _hold(chain: TopicChain, fault: InstalledFault, link: Link, wait: float,
              release: Callable[[], None]) -> None:
        if link.line.hold(wait * 1000.0, 0.0, release):
            chain.count(fault, "seen", "delayed")
        else:
            chain.count(fault, "seen")

    @classmethod
    def _hold_snapshot(cls, chain: TopicChain, fault: InstalledFault, link: Link, wait: float,
                       msg: Any, publish: Callable[[Any], None]) -> None:
        # A snapshot now, as a delay's: publishers often reuse one message object.
        data = msg if isinstance(msg, bytes) else copy_message(msg)
        cls._hold(chain, fault, link, wait, release_safely(publish, data, chain.topic))

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        """A constant rate: C sizes the message (a flat type's layout, else
        ``cdr_size``) and reserves the link (``RESERVE_LINK``'s step); a message that
        waits is handed to ``hold`` (this stage's snapshot and hold on the link's line)."""
        fault = faults[0]
        limit: BandwidthLimit = fault.state
        if limit.rate is None:
            return None

        def hold(chain: TopicChain, msg: Any, link: Link, wait: float,
                 publish: Callable[[Any], None]) -> None:
            self._hold_snapshot(chain, fault, link, wait, msg, publish)

        return [("limit_bandwidth", fault, limit.link(entry.identity), limit.rate, limit.queue,
                 flat_layout, serialized_size, hold)]

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        fault = faults[0]  # one per topic (rules.KINDS)
        reserved = self._take_link(chain, fault, entry.identity, serialized_size(msg))
        if reserved is None:
            return CONSUMED
        link, wait = reserved
        if not wait:
            return msg
        self._hold_snapshot(chain, fault, link, wait, msg, publish)
        return CONSUMED

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        fault = faults[0]
        # One link per subscription (``defer.entry``): its stream.
        reserved = self._take_link(chain, fault, id(defer.entry), serialized_size(msg))
        if reserved is None:
            return CONSUMED
        link, wait = reserved
        if not wait:
            return msg
        held = msg

        def release(_unused: Any) -> None:
            defer(lambda: deliver(held))

        self._hold(chain, fault, link, wait, release_safely(release, None, chain.topic))
        return CONSUMED


register(LimitBandwidthStage())
