"""drop: keep or drop each message, reproducibly from a seed, alone or in bursts.

The decision is the fault's ``SeededChoice`` (``faultplane_agent.seeded``): a pure
function of seed, topic, salt and the message's key, so thread timing never changes the
pattern. With ``burst`` above 1.0 it is a ``BurstChoice`` (the Gilbert model). At a
publisher the key is the publisher's stable identity (node name and index) and its
publish sequence number; at a subscriber it is what every subscriber sees identically
for one message (its source timestamp and publication sequence number; a burst chain
runs over the publication sequence numbers), so all subscribers agree.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..seeded import SeededChoice, choice_for
from . import CONSUMED, BaseStage, Defer, Deliver, FastForm, fast_forms_of, register

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..service_chain import ServiceChain
    from ..topic_chain import InstalledFault, TopicChain


class DropStage(BaseStage):
    """Drops a message if any applicable drop fault decides so (counted once, by it)."""

    kind: ClassVar[str] = "drop"
    order: ClassVar[int] = 10

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> SeededChoice:
        return choice_for(spec)

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        identity = entry.identity
        for f in faults:  # drop_if_any's loop, without a closure per message
            if chain.count_choice(f, f.state.chooses_published(identity, seq), "dropped"):
                return CONSUMED
        return msg

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        return fast_forms_of(self.kind, faults, entry.identity)

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        return drop_if_any(chain, faults, msg, lambda choice: choice.chooses_received(*key))


def drop_if_any(chain: TopicChain | ServiceChain, faults: Sequence[InstalledFault], msg: Any,
                chooses: Callable[[SeededChoice], int | bool], counter: str = "dropped") -> Any:
    """``CONSUMED`` if a fault's choice ``chooses`` the message (counted once, by it, as
    ``counter``)."""
    for f in faults:
        if chain.count_choice(f, chooses(f.state), counter):
            return CONSUMED
    return msg


register(DropStage())
