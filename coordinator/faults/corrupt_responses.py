"""corrupt_responses: the test's mutator edits a service's responses."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from faultplane_agent.rules import ON_ERROR_DROP

from ..coordinator import Coordinator
from ..names import validate_service_name
from .corrupt import corrupt_params
from .service_block import ServiceFaultBlock


class CorruptResponsesBlock(ServiceFaultBlock):
    mutator_function = "corrupt_responses"


def corrupt_responses(service: str, mutator: Callable[[Any], Any], *,
                      on_error: str = ON_ERROR_DROP,
                      nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                      coordinator: Coordinator | None = None) -> ServiceFaultBlock:
    """Apply ``mutator`` to every response of ``service`` before the client sees it.

    The mutator gets a copy of the response (``srv_type.Response``) and returns a
    response of the same type; it is shipped by value like ``corrupt_topic``'s. If it
    raises (or returns another type), ``on_error="drop"`` (default) sends no response
    (the client's timeout fires), ``"raise_in_node"`` raises in the executor handling
    the call; either way the test gets ``RemoteMutatorError`` as with ``corrupt_topic``.

    Raises TypeError (not callable, not picklable), ValueError (bad name, unknown
    ``on_error``; LookupError for an unknown service; a topic's name), FaultLimitError
    (more than 4 blocks) at entry, nothing installed.
    """
    validate_service_name(service)
    params, blob = corrupt_params("corrupt_responses", mutator, on_error)
    return CorruptResponsesBlock("corrupt_responses", service, params,
                                 coordinator=coordinator, nodes=nodes, pids=pids,
                                 mutator_blob=blob)
