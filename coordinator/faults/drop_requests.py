"""drop_requests: a chosen service request never reaches the server's callback."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from ..names import validate_service_name
from .seeded import SeededBlock, rate_and_seed
from .service_block import ServiceFaultBlock


class DropRequestsBlock(ServiceFaultBlock, SeededBlock):
    """Entered one at a time per service, with a salt of its own (as nested drops)."""


def drop_requests(service: str, rate: float, seed: int | None = None, *,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> ServiceFaultBlock:
    """Drop requests to ``service`` with probability ``rate``, per request, graph-wide.

    A dropped request never reaches the server's callback, so the client's future never
    completes: its own timeout fires (``client.call(request, timeout_sec=...)``,
    ``spin_until_future_complete(..., timeout_sec=...)``). At the servers (every server
    of the service has an agent) the request is taken and forgotten; otherwise at every
    client with an agent it is never sent.

    Args:
        service: fully-qualified service name (after remaps), e.g. ``/map_server/map``.
        rate: 0.0 (drop nothing) to 1.0 (drop everything).
        seed: the decision is a pure function of the seed, the service, the request's
            serialized bytes and its sequence number (the client's n-th call): the same
            seed and the same calls drop the same requests on a rerun. If None, a random
            seed is chosen; it is on ``handle.seed``.
        nodes / pids: narrow the fault to servers (or clients) of these nodes or processes.
        coordinator: the run (default: the current coordinator).

    Raises TypeError, ValueError (rate out of [0, 1], bad name; ``LookupError`` too for a
    service nobody serves or calls, listing the services there; a topic's name),
    FaultLimitError (more than 8 blocks on the service) at entry, with nothing installed.
    """
    validate_service_name(service)
    params = rate_and_seed(rate, seed)
    rules.check_params("drop_requests", params)
    return DropRequestsBlock("drop_requests", service, params, coordinator=coordinator,
                             nodes=nodes, pids=pids)
