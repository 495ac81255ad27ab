"""delay_results: an action's goal results reach their clients later."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent.rules import DEFAULT_MAX_DRAIN_MS

from ..coordinator import Coordinator
from ..names import validate_action_name
from .action_block import ActionFaultBlock
from .arguments import finite_number
from .delay import DelayBlock, delay_params


class DelayResultsBlock(ActionFaultBlock, DelayBlock):
    """The drain must fit the exit barrier, as a topic delay's."""


def delay_results(action: str, ms: int, jitter_ms: int = 0, *,
                  max_drain_ms: int = DEFAULT_MAX_DRAIN_MS,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> ActionFaultBlock:
    """Hold every goal result of ``action`` for ``ms ± jitter_ms/2`` ms before the client
    gets it (``get_result_async``'s future completes later).

    At the servers the result response is held once the goal ended and sent from the
    agent's delay thread (the server's executor goes on); at client placement (a server
    without an agent) it is held on arrival and completes the client's future in its
    executor later. Only the result is late: the goal's status, its feedback and
    the goal response are not held. Nested delays add (60 s in total at most); at most
    1024 results are held per action and process (the excess is dropped,
    ``overflowed``). At exit, held results are sent, paced within ``max_drain_ms``.

    Counters: ``seen``, ``delayed``, ``overflowed``.

    Raises TypeError, ValueError (as ``delay_messages``; an unknown action: LookupError;
    a topic's or service's name), FaultLimitError (more than 8 blocks) at entry, nothing
    installed.
    """
    validate_action_name(action)
    finite_number("ms", ms)  # a result's delay takes no schedule
    params = delay_params("delay_results", ms, jitter_ms, max_drain_ms)
    return DelayResultsBlock("delay_results", action, params, coordinator=coordinator,
                             nodes=nodes, pids=pids)
