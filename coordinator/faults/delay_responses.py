"""delay_responses: a service's responses reach their clients later."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent.rules import DEFAULT_MAX_DRAIN_MS

from ..coordinator import Coordinator
from ..names import validate_service_name
from .arguments import finite_number
from .delay import DelayBlock, delay_params
from .service_block import ServiceFaultBlock


class DelayResponsesBlock(ServiceFaultBlock, DelayBlock):
    """The drain must fit the exit barrier, as a topic delay's."""


def delay_responses(service: str, ms: int, jitter_ms: int = 0, *,
                    max_drain_ms: int = DEFAULT_MAX_DRAIN_MS,
                    nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                    coordinator: Coordinator | None = None) -> ServiceFaultBlock:
    """Hold every response of ``service`` for ``ms ± jitter_ms/2`` ms before the client sees it.

    At the servers the response is held after the callback returned and sent from the
    agent's delay thread: the server's executor goes on with its other requests (a slow
    response does not delay the server's other clients). At client placement (a server
    without an agent) the response is held on arrival and completes the client's future
    in its executor later. Nested delays add (60 s in total at most); at most 1024
    responses are held per service and process (the excess is dropped, ``overflowed``).
    At exit, held responses are sent, paced within ``max_drain_ms``.

    Raises TypeError, ValueError (as ``delay_messages``; an unknown service: LookupError;
    a topic's name), FaultLimitError (more than 8 blocks) at entry, nothing installed.
    """
    validate_service_name(service)
    finite_number("ms", ms)  # a response's delay takes no schedule
    params = delay_params("delay_responses", ms, jitter_ms, max_drain_ms)
    return DelayResponsesBlock("delay_responses", service, params, coordinator=coordinator,
                               nodes=nodes, pids=pids)
