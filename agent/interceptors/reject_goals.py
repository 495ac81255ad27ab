"""reject_goals: a chosen action goal is rejected; the client sees ``accepted == False``.

The decision is drop_requests' (``SeededChoice.chooses_key`` on the goal's key, see
``faultplane_agent.action_chain``), on a stream of its own. At the server the goal is
answered rejected before the server's goal callback sees it; at a client it is never
sent and ``send_goal_async``'s future completes with a rejected goal handle.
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


class RejectGoalsStage(BaseActionStage):
    kind: ClassVar[str] = "reject_goals"
    order: ClassVar[int] = 10

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> SeededChoice:
        return choice_for(spec, stream=self.kind)

    def on_goal(self, chain: ActionChain, faults: Sequence[InstalledFault],
                entry: ActionEntry, key: RequestKey, goal: Any) -> Any:
        return drop_if_any(chain, faults, goal, lambda choice: choice.chooses_key(*key),
                           counter="rejected")


register(RejectGoalsStage())
