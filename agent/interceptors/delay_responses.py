"""delay_responses: a service response reaches the client ``ms ± jitter_ms/2`` later.

The response is held on the service chain's line (the topic delay's ``DelayLine`` and
its one scheduler thread) and sent from there: the server's executor goes on with its
other requests meanwhile, and a client's held response completes its future in the
client's executor thread. At removal the held responses drain as a topic delay's do.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from . import BaseServiceStage, RequestKey, Send, register
from .corrupt import copy_message
from .delay import DelayStage, hold_on_line

if TYPE_CHECKING:
    from ..registry import ServiceEntry
    from ..service_chain import ServiceChain
    from ..topic_chain import InstalledFault


class DelayResponsesStage(BaseServiceStage, DelayStage):
    """The topic delay's line handling (install reopens it, removal drains it), on responses."""

    kind: ClassVar[str] = "delay_responses"
    order: ClassVar[int] = 30
    holds: ClassVar[bool] = True
    endpoint: ClassVar[str] = "service"

    def on_response(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                    entry: ServiceEntry, key: RequestKey, response: Any, send: Send) -> Any:
        return hold_on_line(chain, faults, copy_message(response), send)


register(DelayResponsesStage())
