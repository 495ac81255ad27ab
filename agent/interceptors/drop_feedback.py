"""drop_feedback: a chosen feedback message of an action goal never reaches the client.

The decision is drop_requests' (``SeededChoice.chooses_key``), on a stream of its own,
keyed on the goal's key and the feedback's number within the goal (see
``faultplane_agent.action_chain``): at the server it is not published, at a client it
never reaches the goal's feedback callback.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..seeded import SeededChoice, choice_for
from . import BaseActionStage, RequestKey, register
from .drop import drop_if_any

if TYPE_CHECKING:
    from ..action_chain import ActionChain
    from ..protocol import FaultSpec
    from ..registry import ActionEntry
    from ..topic_chain import InstalledFault


class DropFeedbackStage(BaseActionStage):
    kind: ClassVar[str] = "drop_feedback"
    order: ClassVar[int] = 10

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> SeededChoice:
        return choice_for(spec, stream=self.kind)

    def on_feedback(self, chain: ActionChain, faults: Sequence[InstalledFault],
                    entry: ActionEntry, key: RequestKey, feedback: Any) -> Any:
        return drop_if_any(chain, faults, feedback, lambda choice: choice.chooses_key(*key))


register(DropFeedbackStage())
