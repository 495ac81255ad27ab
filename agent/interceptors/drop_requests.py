"""drop_requests: a chosen service request never reaches the server's callback.

The decision is the topic drop's seeded choice (``SeededChoice.chooses_key``: nothing
cached, request keys seldom repeat), keyed on the call's key (see
``faultplane_agent.service_chain``): at a server the request is taken and forgotten, at
a client it is never sent; either way the client's future never completes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..seeded import SeededChoice, choice_for
from . import BaseServiceStage, RequestKey, register
from .drop import drop_if_any

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import ServiceEntry
    from ..service_chain import ServiceChain
    from ..topic_chain import InstalledFault


class DropRequestsStage(BaseServiceStage):
    kind: ClassVar[str] = "drop_requests"
    order: ClassVar[int] = 10

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> SeededChoice:
        return choice_for(spec)

    def on_request(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                   entry: ServiceEntry, key: RequestKey, request: Any) -> Any:
        return drop_if_any(chain, faults, request,
                           lambda choice: choice.chooses_key(*key))


register(DropRequestsStage())
