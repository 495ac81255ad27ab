"""reject_goals: a chosen action goal is rejected; the client sees it not accepted."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from ..names import validate_action_name
from .action_block import ActionFaultBlock
from .seeded import SeededBlock, rate_and_seed


class RejectGoalsBlock(ActionFaultBlock, SeededBlock):
    """Entered one at a time per action, with a salt of its own (as nested drops)."""


def reject_goals(action: str, rate: float, seed: int | None = None, *,
                 nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                 coordinator: Coordinator | None = None) -> ActionFaultBlock:
    """Reject goals sent to ``action`` with probability ``rate``, per goal, graph-wide.

    A rejected goal's ``send_goal_async`` future completes with a goal handle whose
    ``accepted`` is False, as if the server's goal callback had said REJECT. At the
    servers (every server of the action has an agent) the goal is answered rejected
    before the server's goal callback sees it; otherwise at every client with an agent
    it is never sent.

    Args:
        action: fully-qualified action name (after remaps), e.g. ``/dock``.
        rate: 0.0 (reject nothing) to 1.0 (reject every goal).
        seed: the decision is a pure function of the seed, the action, the goal
            message's fields and its sequence number (the client's n-th goal): the same
            seed and the same goals reject the same goals on a rerun. If None, a random
            seed is chosen; it is on ``handle.seed``.
        nodes / pids: narrow the fault to servers (or clients) of these nodes or processes.
        coordinator: the run (default: the current coordinator).

    Counters: ``seen`` (goals decided), ``rejected``.

    Raises TypeError, ValueError (rate out of [0, 1], bad name; ``LookupError`` too for
    an action nobody serves or calls, listing the actions there; a topic's or service's
    name), FaultLimitError (more than 8 blocks on the action) at entry, nothing installed.
    """
    validate_action_name(action)
    params = rate_and_seed(rate, seed)
    rules.check_params("reject_goals", params)
    return RejectGoalsBlock("reject_goals", action, params, coordinator=coordinator,
                            nodes=nodes, pids=pids)
