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

from ..fast_plan import HELD_QUEUE
from ..seeded import SeededChoice, choice_for
from . import CONSUMED, BaseStage, Defer, Deliver, FastForm, Several, register
from .corrupt import copy_message

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

# The most messages one fault holds per publisher (or subscription): a chosen message
# beyond it passes in place, counted as ``overflowed``.
MAX_HELD = 1024


@dataclass(eq=False, slots=True)
class Held:
    """A held message and what passes it on (a publisher's or a subscription's)."""

    msg: Any
    seq: int = 0
    key: tuple[int, int] = (0, 0)
    publish: Callable[[Any], None] | None = None
    entry: PublisherEntry | None = None
    deliver: Deliver | None = None
    defer: Defer | None = None
    msg_type: Any = None


class HeldLine:
    """One owner's held messages, in order, each with the count of passed messages at
    which it is due (``_fastpath.HeldQueue`` is its twin in C, used where it is built)."""

    __slots__ = ("held", "passed")

    def __init__(self) -> None:
        self.held: deque[tuple[int, Held]] = deque()
        # Counted only while something is held: only differences matter.
        self.passed = 0

    def __len__(self) -> int:
        return len(self.held)

    def hold(self, held: Held, hold: int) -> None:
        self.held.append((self.passed + hold, held))

    def passing(self) -> list[Held]:
        """One message passed: the held ones due right after it, in order."""
        if not self.held:
            return []
        self.passed += 1
        due = []
        while self.held and self.held[0][0] <= self.passed:
            due.append(self.held.popleft()[1])
        return due

    def take_all(self) -> list[Held]:
        held = [h for _, h in self.held]
        self.held.clear()
        return held


# Every line of a reorder fault, on both paths (the C plan holds in it directly).
NewLine: Callable[[], Any] = HELD_QUEUE if HELD_QUEUE is not None else HeldLine


# What passes one fault: (message, its seq or key, its own delivery or None).
Item = tuple[Any, Any, Deliver | None]


class Reorderer:
    """One reorder fault: its choice, and the messages it holds per owner."""

    def __init__(self, choice: SeededChoice, hold: int) -> None:
        self.choice = choice
        self.hold = hold
        self._lock = threading.Lock()
        self._lines: dict[object, HeldLine] = {}
        self._closed = False
        # What a new line is (a test gives the Python path's its own: ``HeldLine``).
        self.new_line: Callable[[], Any] = NewLine
        # Messages held on every line (changed under the lock, read without it): while
        # 0, a message the choice passes has nothing to release behind it.
        self.held_count = 0

    def line(self, owner: object) -> Any:
        """``owner``'s line (a ``HeldLine`` or its C twin: the same methods)."""
        found = self._lines.get(owner)
        if found is None:
            with self._lock:
                found = self._lines.setdefault(owner, self.new_line())
        return found

    def hold_back(self, chain: TopicChain, fault: InstalledFault, line: Any,
                  held: Held) -> bool:
        """Hold ``held`` (counted), unless the fault is going or the line is full."""
        with self._lock:
            if self._closed or len(line) >= MAX_HELD:
                return False
            if not chain.count(fault, "seen", "reordered"):
                return False
            line.hold(held, self.hold)
            self.held_count += 1
            return True

    def passing(self, line: Any) -> list[Held]:
        """A message passed ``line``'s owner: the held ones due right after it."""
        if not line:  # nothing held (read without the lock: the usual case)
            return []
        with self._lock:
            due: list[Held] = line.passing()
            # Straight-line (``len`` first): the C plan changes it between bytecodes.
            released = len(due)
            self.held_count -= released
            return due

    def release_all(self) -> list[Held]:
        """Hold nothing more; everything held, in order per owner."""
        with self._lock:
            self._closed = True
            held = [h for line in self._lines.values() for h in line.take_all()]
            self._lines.clear()
            self.held_count = 0
            return held


def _held_at_publisher(entry: PublisherEntry, seq: int, msg: Any,
                       publish: Callable[[Any], None]) -> Held:
    """What a publisher's chosen message is held as: a snapshot (publishers often reuse
    and change one message object after publishing it)."""
    return Held(msg if isinstance(msg, bytes) else copy_message(msg), seq=seq,
                publish=publish, entry=entry)


def _pass(chain: TopicChain, fault: InstalledFault, line: Any, item: Item,
          held: Held | None) -> list[Item]:
    """What leaves ``fault`` of ``item`` (``held``: its snapshot if chosen), in order."""
    state: Reorderer = fault.state
    if held is not None:
        if state.hold_back(chain, fault, line, held):
            return []
        counted = chain.count(fault, "seen", "overflowed")
    else:
        counted = chain.count(fault, "seen")
    if not counted:  # removed since: nothing more happens here
        return [item]
    due = state.passing(line)
    return [item, *((h.msg, h.key if h.deliver else h.seq, h.deliver) for h in due)]


def _outcome(items: list[Item]) -> Any:
    if not items:
        return CONSUMED
    if len(items) == 1 and items[0][2] is None:
        return items[0][0]
    return Several([(m, own) for m, _, own in items])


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

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        """One fault: C decides, holds (in this publisher's line of the fault, a
        ``Held`` made by ``snapshot`` as ``on_publish`` makes it) and releases."""
        if len(faults) != 1:
            return None
        state: Reorderer = faults[0].state
        draws = state.choice.fast_form(entry.identity)
        if draws is None or len(draws) != 2:  # a schedule, or not independent choices
            return None
        line = state.line(entry)
        if isinstance(line, HeldLine):  # the Python path's line (no C one here)
            return None

        def snapshot(seq: int, msg: Any, publish: Callable[[Any], None]) -> Held:
            return _held_at_publisher(entry, seq, msg, publish)

        return [("reorder", faults[0], *draws, state, line, state.hold, MAX_HELD, snapshot)]

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        identity = entry.identity
        if len(faults) == 1 and not faults[0].state.choice.chooses_published(identity, seq):
            # The usual case: one fault, a message it does not choose (``_pass`` without
            # a held snapshot, straight through).
            fault = faults[0]
            state: Reorderer = fault.state
            if not chain.count(fault, "seen") or not state.held_count:
                return msg
            due = state.passing(state.line(entry))
            return Several([(msg, None), *((h.msg, None) for h in due)]) if due else msg
        items: list[Item] = [(msg, seq, None)]
        for f in faults:
            state = f.state
            line = state.line(entry)
            out: list[Item] = []
            for item in items:
                held = None
                if state.choice.chooses_published(identity, item[1]):
                    held = _held_at_publisher(entry, item[1], item[0], publish)
                out.extend(_pass(chain, f, line, item, held))
            items = out
        return _outcome(items)

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        items: list[Item] = [(msg, key, None)]
        for f in faults:
            state: Reorderer = f.state
            line = state.line(defer.entry)
            out: list[Item] = []
            for item in items:
                held = None
                if state.choice.chooses_received(*item[1]):
                    held = Held(item[0], key=item[1], deliver=item[2] or deliver, defer=defer,
                                msg_type=msg_type)
                out.extend(_pass(chain, f, line, item, held))
            items = out
        return _outcome(items)


register(ReorderStage())
