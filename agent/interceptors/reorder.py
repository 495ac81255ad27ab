"""reorder: hold a seeded choice of messages back behind the next ``hold`` ones.

A chosen message is held until ``hold`` further messages of the same publisher (at a
subscription: of the same subscription) have passed the fault, and is passed on right
after the one that completed the count; messages the fault holds do not count. At the
fault's removal everything still held is passed on at once, in order. The choice is a
``SeededChoice`` of its own stream; which messages follow a held one is the stream's own
order.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from ..seeded import SeededChoice, choice_for
from . import CONSUMED, BaseStage, Defer, Deliver, Several, register
from .corrupt import copy_message

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

# The most messages one fault holds per publisher (or subscription): a chosen message
# beyond it passes in place, counted as ``overflowed``.
MAX_HELD = 1024


@dataclass(eq=False)
class Held:
    """A held message and what passes it on (a publisher's or a subscription's)."""

    due: int  # passed on once this many messages of its owner have passed
    msg: Any
    seq: int = 0
    key: tuple[int, int] = (0, 0)
    publish: Callable[[Any], None] | None = None
    entry: PublisherEntry | None = None
    deliver: Deliver | None = None
    defer: Defer | None = None
    msg_type: Any = None


# What passes one fault: (message, its seq or key, its own delivery or None).
Item = tuple[Any, Any, Deliver | None]


class Reorderer:
    """One reorder fault: its choice, and the messages it holds per owner."""

    def __init__(self, choice: SeededChoice, hold: int) -> None:
        self.choice = choice
        self.hold = hold
        self._lock = threading.Lock()
        self._held: dict[object, deque[Held]] = {}
        self._passed: dict[object, int] = {}
        self._closed = False

    def admit(self, chain: TopicChain, fault: InstalledFault, owner: object, chosen: bool,
              make_held: Callable[[int], Held]) -> tuple[bool, list[Held]]:
        """Whether this message is held now; the held ones due right after it (counted)."""
        with self._lock:
            if self._closed:
                return False, []
            queue = self._held.get(owner)
            if queue is None:
                queue = self._held[owner] = deque()
            passed = self._passed.get(owner, 0)
            if chosen and len(queue) < MAX_HELD:
                if not chain.count(fault, "seen", "reordered"):
                    return False, []
                queue.append(make_held(passed + self.hold))
                return True, []
            if not chain.count(fault, *(("seen", "overflowed") if chosen else ("seen",))):
                return False, []
            passed = self._passed[owner] = passed + 1
            due = []
            while queue and queue[0].due <= passed:
                due.append(queue.popleft())
            return False, due

    def release_all(self) -> list[Held]:
        """Hold nothing more; everything held, in order per owner."""
        with self._lock:
            self._closed = True
            held = [h for queue in self._held.values() for h in queue]
            self._held.clear()
            return held


def _outcome(items: list[Item]) -> Any:
    if not items:
        return CONSUMED
    if len(items) == 1 and items[0][2] is None:
        return items[0][0]
    return Several([(msg, own) for msg, _, own in items])


class ReorderStage(BaseStage):
    """Holds chosen messages back behind the next ``hold`` of their publisher."""

    kind: ClassVar[str] = "reorder"
    order: ClassVar[int] = 26

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> Reorderer:
        return Reorderer(choice_for(spec, stream=self.kind), int(spec.params["hold"]))

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        held = fault.state.release_all()
        for h in held:
            if h.publish is not None and h.entry is not None:
                chain.pass_on(self, h.entry, h.seq, h.msg, h.publish)
            elif h.deliver is not None and h.defer is not None:
                h.defer(lambda h=h: chain.pass_on_received(self, h.key, h.msg, h.deliver,
                                                           h.defer, h.msg_type))
        fault.counters["drained"] = len(held)
        return len(held)

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        identity = entry.identity
        items: list[Item] = [(msg, seq, None)]
        for f in faults:
            state: Reorderer = f.state
            out: list[Item] = []
            for item, item_seq, _ in items:
                def make(due: int, item: Any = item, item_seq: int = item_seq) -> Held:
                    # A snapshot: publishers often reuse and change one message object.
                    data = item if isinstance(item, bytes) else copy_message(item)
                    return Held(due, data, seq=item_seq, publish=publish, entry=entry)
                chosen = bool(state.choice.chooses_published(identity, item_seq))
                held, due = state.admit(chain, f, entry, chosen, make)
                if not held:
                    out.append((item, item_seq, None))
                    out.extend((h.msg, h.seq, None) for h in due)
            items = out
        return _outcome(items)

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        items: list[Item] = [(msg, key, None)]
        for f in faults:
            state: Reorderer = f.state
            out: list[Item] = []
            for item, item_key, own in items:
                def make(due: int, item: Any = item, item_key: tuple[int, int] = item_key,
                         own: Deliver | None = own) -> Held:
                    return Held(due, item, key=item_key, deliver=own or deliver, defer=defer,
                                msg_type=msg_type)
                chosen = state.choice.chooses_received(*item_key)
                held, due = state.admit(chain, f, defer.entry, chosen, make)
                if not held:
                    out.append((item, item_key, own))
                    out.extend((h.msg, h.key, h.deliver) for h in due)
            items = out
        return _outcome(items)


register(ReorderStage())
