"""duplicate: deliver a seeded choice of messages twice.

The choice is a ``SeededChoice`` (``faultplane_agent.seeded``) of its own stream, so a
drop and a duplicate with one seed do not choose the same messages. At a publisher the
chosen message is published twice (the same object: ``publish`` serializes it at once);
at a subscription the callback gets it twice, the second time a copy (the callback may
change the first). Nested duplicates multiply: a message chosen by two is delivered
four times.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..seeded import SeededChoice, choice_for
from . import BaseStage, Defer, Deliver, FastForm, Several, fast_forms_of, register
from .corrupt import copy_message

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain


def _copies(chain: TopicChain, fault: InstalledFault, chosen: bool, copies: int) -> int:
    """How many copies leave ``fault`` of the ``copies`` that reach it (counted)."""
    if chosen:
        return copies * 2 if chain.count(fault, *(("seen", "duplicated") * copies)) else copies
    chain.count(fault, *(("seen",) * copies))
    return copies


class DuplicateStage(BaseStage):
    """Passes a chosen message on twice (once more per applicable fault that chose it)."""

    kind: ClassVar[str] = "duplicate"
    order: ClassVar[int] = 23

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> SeededChoice:
        return choice_for(spec, stream=self.kind)

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        identity = entry.identity
        copies = 1
        for f in faults:
            chosen = f.state.chooses_published(identity, seq)
            if copies == 1:  # the usual case: one count, as a drop's
                if chain.count_choice(f, chosen, "duplicated"):
                    copies = 2
            else:
                copies = _copies(chain, f, chosen == 1, copies)
        return msg if copies == 1 else Several([(msg, None)] * copies)

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        return fast_forms_of(self.kind, faults, entry.identity)

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        copies = 1
        for f in faults:
            copies = _copies(chain, f, f.state.chooses_received(*key), copies)
        if copies == 1:
            return msg
        # Copies taken now, before the callback gets (and may change) the first.
        extra = [msg if isinstance(msg, bytes) else copy_message(msg) for _ in range(copies - 1)]
        return Several([(m, None) for m in [msg, *extra]])


register(DuplicateStage())
