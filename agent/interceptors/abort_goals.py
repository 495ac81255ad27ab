"""abort_goals: every goal accepted while the fault is open ends ABORTED ``after_ms`` later.

At acceptance (the goal response sent by the server, or received by a client) a timer is
set on the fault's own ``DelayLine`` (the delay scheduler's thread); when it fires, in
the endpoint's executor thread, a goal still active is ended ABORTED:

- at the server (placement ``action_server``): the goal's state becomes ABORTED (the
  status topic says so), and its result request is answered ``STATUS_ABORTED`` with an
  empty result, now and for later result requests. The server's execute callback is not
  interrupted (Python cannot stop it): it runs on with ``goal_handle.is_active`` False
  (a callback that polls it, as for cancellation, can return early); its feedback is
  still published; its own terminal call (``succeed()``, ``abort()``) raises rclpy's
  invalid-transition error, which rclpy logs; what it returns is discarded.
- at a client (the server has no agent): the client's goal handle says ABORTED, its
  pending result request completes ``STATUS_ABORTED`` with an empty result, and what the
  server sends later for the goal (status, feedback, result) is rewritten or dropped.
  The server runs the goal to its end, unaware.

A goal that ended before its timer is left alone; timers still pending when the fault
is removed are cancelled (the goal goes on normally).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, ClassVar

from . import Abort, BaseActionStage, RequestKey, register
from .delay import DelayLine

if TYPE_CHECKING:
    from ..action_chain import ActionChain
    from ..protocol import FaultSpec
    from ..registry import ActionEntry
    from ..topic_chain import InstalledFault, TopicChain


class AbortGoalsStage(BaseActionStage):
    kind: ClassVar[str] = "abort_goals"
    order: ClassVar[int] = 20

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> DelayLine:
        return DelayLine(spec.topic)  # the fault's timers

    def on_accepted(self, chain: ActionChain, faults: Sequence[InstalledFault],
                    entry: ActionEntry, key: RequestKey, abort: Abort) -> None:
        for fault in faults:
            if chain.count(fault, "seen"):
                timers: DelayLine = fault.state
                timers.hold(float(fault.spec.params["after_ms"]), 0.0,
                            _aborts(chain, fault, abort))

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        # The fault is marked removed: each pending timer fires now and aborts nothing.
        timers: DelayLine = fault.state
        timers.close(0.0)
        return 0


def _aborts(chain: ActionChain, fault: InstalledFault, abort: Abort) -> Callable[[], None]:
    """The timer's release: the abort, counted (nothing once the fault is removed)."""
    return lambda: abort(lambda: chain.count(fault, "aborted"))


register(AbortGoalsStage())
