"""delay_results: an action goal's result reaches the client ``ms ± jitter_ms/2`` later.

The result is held on the action chain's line (the topic delay's ``DelayLine`` and its
one scheduler thread): at the server the result response is sent from there (the
server's executor goes on meanwhile), at a client the held result completes the result
future in the client's executor thread. At removal the held results drain as a topic
delay's do. Only the result is late: the goal's status (SUCCEEDED...) is not held.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from . import BaseActionStage, Send, register
from .delay import DelayStage, hold_on_line

if TYPE_CHECKING:
    from ..action_chain import ActionChain
    from ..registry import ActionEntry
    from ..topic_chain import InstalledFault


class DelayResultsStage(BaseActionStage, DelayStage):
    """The topic delay's line handling (install reopens it, removal drains it), on results."""

    kind: ClassVar[str] = "delay_results"
    order: ClassVar[int] = 30
    holds: ClassVar[bool] = True
    endpoint: ClassVar[str] = "action"

    def on_result(self, chain: ActionChain, faults: Sequence[InstalledFault],
                  entry: ActionEntry, result: Any, send: Send) -> Any:
        return hold_on_line(chain, faults, result, send)


register(DelayResultsStage())
