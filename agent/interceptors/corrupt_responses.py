"""corrupt_responses: the test's mutator edits a service response before the client sees it.

The mutator gets a copy of the response (a server may return an object it keeps) and
must return a response of the same type; a failure is the topic corrupt's
(``on_error``: the response is not sent, or the exception raises in the executor that
handles the call), reported as a ``mutator_error`` event.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from . import BaseServiceStage, RequestKey, Send, register
from .corrupt import Corruptor, build_corruptor, copy_message, corrupt_all

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import ServiceEntry
    from ..service_chain import ServiceChain
    from ..topic_chain import InstalledFault


class CorruptResponsesStage(BaseServiceStage):
    kind: ClassVar[str] = "corrupt_responses"
    order: ClassVar[int] = 20

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> Corruptor:
        return build_corruptor(mutator_blob)

    def on_response(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                    entry: ServiceEntry, key: RequestKey, response: Any, send: Send) -> Any:
        return corrupt_all(chain, faults, copy_message(response))


register(CorruptResponsesStage())
